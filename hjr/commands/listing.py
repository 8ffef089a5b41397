"""``hjr list``: the registered systems, their parameters, env ids and shipped models."""

from __future__ import annotations

import argparse
import json


def _cmd_list(args: argparse.Namespace) -> int:
    from hj_envs.envs import ENV_PRESETS
    from hj_envs.systems import SYSTEMS, make_system
    from safety_filter.trust.shipped import verified_names

    env_ids = {sys_name: env_id for sys_name, _, env_id in ENV_PRESETS.values()}
    shipped = set(verified_names())
    rows = []
    for name in SYSTEMS:
        system = make_system(name)
        rows.append({"system": name, "mode": system.mode, "state_dim": system.state_dim,
                     "state": list(system.state_names), "control_dim": system.control_dim,
                     "params": system.params(), "env_id": env_ids.get(name),
                     "shipped_verified_model": name if name in shipped else None})
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    for r in rows:
        print(f"{r['system']}  ({r['mode']}, n={r['state_dim']}, m={r['control_dim']})")
        print(f"    state:  {', '.join(r['state'])}")
        print(f"    params: {', '.join(f'{k}={v}' for k, v in r['params'].items())}")
        print(f"    env:    {r['env_id']}")
        if r["shipped_verified_model"]:
            print(f"    model:  {r['shipped_verified_model']} (shipped, verified)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("list", help="list systems, their parameters, env ids and shipped models")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=_cmd_list)
