"""``hjr train`` and ``hjr import-reference``.

    hjr train dubins3d-avoid --preset cpu --out runs/dubins3d-avoid [--resume] [--points 4000 ...]
    hjr import-reference /path/to/deepreach-verification/dubins3d-avoid-poor --out models/poor

Every :class:`~training.config.TrainConfig` field is an option (``hjr train --help`` lists them
with their docs); given options override the preset.
"""

from __future__ import annotations

import argparse
import json
import sys


def _cmd_train(args: argparse.Namespace) -> int:
    from hj_envs.systems import make_system
    from training.config import config_from_args
    from training.loop import NonFiniteLossError, train

    params = json.loads(args.system_params) if args.system_params else {}
    if not isinstance(params, dict):
        raise SystemExit("hjr train: --system-params must be a JSON object")
    try:
        system = make_system(args.system, **params)
        config = config_from_args(args.system, args.preset, args)
    except ValueError as e:
        print(f"hjr train: {e}", file=sys.stderr)
        return 2
    out = args.out or f"runs/{args.system}"
    try:
        result = train(system, config, out, resume=args.resume, max_steps=args.max_steps)
    except (NonFiniteLossError, ValueError) as e:
        print(f"hjr train: {e}", file=sys.stderr)
        return 1
    print(json.dumps({"out": str(result.out_dir), "model": str(result.model_path),
                      "steps": result.steps, "wall_seconds": round(result.wall_seconds, 2),
                      "losses": result.losses, **result.value_function.fingerprint()}, indent=1))
    return 0


def _cmd_import_reference(args: argparse.Namespace) -> int:
    from training.io import save_value_function
    from training.reference import import_reference

    try:
        vf = import_reference(args.directory)
    except (ValueError, FileNotFoundError) as e:
        print(f"hjr import-reference: {e}", file=sys.stderr)
        return 1
    path = save_value_function(vf, args.out)
    print(json.dumps({"out": str(path), "system": vf.system.spec(), **vf.fingerprint(),
                      "check_points_max_error": vf.metadata.get("check_points_max_error")},
                     indent=1))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from training.config import add_config_arguments, preset_names

    p = sub.add_parser("train", help="train a DeepReach value function",
                       description="Train a SIREN value function on the HJB-VI (training.train).")
    p.add_argument("system", help="registry name, e.g. dubins3d-avoid (see `hjr list`)")
    p.add_argument("--preset", default="cpu", help=f"config preset: {preset_names()}")
    p.add_argument("--out", default=None, help="run directory (default runs/SYSTEM)")
    p.add_argument("--resume", action="store_true", help="continue the checkpoint in --out")
    p.add_argument("--max-steps", type=int, default=None,
                   help="stop after this many total steps (with a checkpoint)")
    p.add_argument("--system-params", default=None,
                   help='JSON object of system parameters, e.g. \'{"velocity": 0.8}\'')
    add_config_arguments(p)
    p.set_defaults(func=_cmd_train)

    q = sub.add_parser("import-reference",
                       help="convert a published DeepReach reference network to safetensors+JSON")
    q.add_argument("directory", help="reference dir with config.json and one .pth state dict")
    q.add_argument("--out", required=True, help="output directory (model.json + model.safetensors)")
    q.set_defaults(func=_cmd_import_reference)
