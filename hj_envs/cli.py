"""``hjr``: the project's command line.

Subcommands come from modules that expose ``register(subparsers)``; each is imported only when the
CLI starts, so ``hj_envs`` keeps no import-time dependency on ``training`` or ``safety_filter``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys

#: modules that add subcommands (missing optional ones are skipped)
COMMAND_MODULES = (
    "hj_envs.cli",
    "hj_envs.ground_truth.cli",
    "training.cli",
    "safety_filter.cli",
    "safety_filter.demo",
    "safety_filter.rl",
)


def _cmd_list(args: argparse.Namespace) -> int:
    from hj_envs.envs import ENV_PRESETS
    from hj_envs.systems import SYSTEMS, make_system

    env_ids = {sys_name: env_id for sys_name, _, env_id in ENV_PRESETS.values()}
    rows = []
    for name in SYSTEMS:
        system = make_system(name)
        rows.append({"system": name, "mode": system.mode, "state_dim": system.state_dim,
                     "state": list(system.state_names), "control_dim": system.control_dim,
                     "params": system.params(), "env_id": env_ids.get(name)})
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    for r in rows:
        print(f"{r['system']}  ({r['mode']}, n={r['state_dim']}, m={r['control_dim']})")
        print(f"    state:  {', '.join(r['state'])}")
        print(f"    params: {', '.join(f'{k}={v}' for k, v in r['params'].items())}")
        print(f"    env:    {r['env_id']}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("list", help="list systems, their parameters and env ids")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=_cmd_list)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hjr", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name and name.startswith(e.name):
                continue  # that command module does not exist (yet)
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
