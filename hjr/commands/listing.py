"""``hjr list``: the registered systems, their parameters, env ids and shipped models.

The shipped models are :func:`hjr.loading.shipped_models`, the list ``hjr verify`` names: a
*verified* one ships with its certificate, the others with weights only.
"""

from __future__ import annotations

import argparse
import json

from hjr.commands import add_command


def _cmd_list(args: argparse.Namespace) -> int:
    from hj_envs.envs import ENV_PRESETS
    from hj_envs.systems import SYSTEMS, make_system
    from hjr.loading import describe_shipped, shipped_models

    env_ids = {sys_name: env_id for sys_name, _, env_id in ENV_PRESETS.values()}
    shipped = shipped_models()  # the list `hjr verify` names too
    rows = []
    for name in SYSTEMS:
        system = make_system(name)
        rows.append({"system": name, "mode": system.mode, "state_dim": system.state_dim,
                     "state": list(system.state_names), "control_dim": system.control_dim,
                     "layout": list(system.param_names),
                     "params": system.params(), "env_id": env_ids.get(name),
                     "shipped_model": name if name in shipped else None,
                     "shipped_model_verified": bool(shipped.get(name)),
                     "shipped_verified_model": name if shipped.get(name) else None})
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    for r in rows:
        print(f"{r['system']}  ({r['mode']}, n={r['state_dim']}, m={r['control_dim']})")
        print(f"    state:  {', '.join(r['state'])}")
        if r["layout"]:
            print(f"    layout: {', '.join(r['layout'])} (parameter dimensions: drawn per "
                  "episode, fixed with --fix NAME=VALUE)")
        print(f"    params: {', '.join(f'{k}={v}' for k, v in r['params'].items())}")
        print(f"    env:    {r['env_id'] or 'none (no Gymnasium env is registered for it)'}")
        if r["shipped_model_verified"]:
            print(f"    model:  {r['shipped_model']} (shipped, verified: its certificate ships too)")
        elif r["shipped_model"]:
            print(f"    model:  {r['shipped_model']} (shipped weights, no certificate: "
                  f"hjr verify {r['shipped_model']} can issue one)")
        else:
            print("    model:  none shipped")
    print(f"shipped models: {describe_shipped(shipped)}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "list")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=_cmd_list)
