"""``hjr train`` and ``hjr import-reference``.

    hjr train dubins3d-avoid --preset cpu --out runs/dubins3d-avoid [--resume] [--points 4000 ...]
    hjr train --system my_module:MySystem --param horizon=1.0 --out runs/mine
    hjr train air3d --init runs/air3d --curriculum-steps 0 --steps 3000 --lr 2e-4 --out runs/air3d-ft
    hjr import-reference PATH/deepreach-verification/dubins3d-avoid-poor --out models/poor

Every :class:`~training.config.TrainConfig` field is an option (``hjr train --help`` lists them
with their docs); given options override the preset. Ctrl-C or SIGTERM writes a checkpoint at the
current step and prints the command that resumes it.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys

from hjr.commands import add_command
from hjr.errors import CLIError
from hjr.loading import parse_params, resolve_system


def _system(args: argparse.Namespace):
    if args.system_name and args.system:
        raise CLIError("give the system once: as the positional SYSTEM or as --system")
    name = args.system_name or args.system
    if not name:
        raise CLIError("which system? give a registry name (see `hjr list`) or --system "
                       "module:Class")
    params = parse_params(args.param)
    if args.system_params:
        try:
            extra = json.loads(args.system_params)
        except json.JSONDecodeError as e:
            raise CLIError(f"--system-params is not valid JSON ({e.msg} at column {e.colno}); "
                           "prefer --param KEY=VALUE") from None
        if not isinstance(extra, dict):
            raise CLIError("--system-params must be a JSON object")
        params.update(extra)
    return name, resolve_system(name, params)


def _resume_command(argv: list[str]) -> str:
    args = [a for a in argv if a != "--resume"]
    return "hjr " + " ".join(shlex.quote(a) for a in args) + " --resume"


def _cmd_train(args: argparse.Namespace) -> int:
    from training.config import config_from_args
    from training.loop import NonFiniteLossError, TrainingInterrupted, train

    _, system = _system(args)
    config = config_from_args(system, args.preset, args)
    out = args.out or f"runs/{system.name}-{system.mode}"
    try:
        result = train(system, config, out, resume=args.resume, max_steps=args.max_steps,
                       init=args.init)
    except TrainingInterrupted as e:
        argv = getattr(args, "_argv", None) or sys.argv[1:]
        print(f"hjr train: {e.signal_name}: stopped at step {e.step} of {config.total_steps}; "
              f"checkpoint in {e.out_dir}. Resume with: {_resume_command(argv)}",
              file=sys.stderr)
        return 130 if e.signal_name == "SIGINT" else 143
    except NonFiniteLossError as e:
        print(f"hjr train: {e}", file=sys.stderr)
        return 1
    except (ValueError, FileNotFoundError) as e:
        raise CLIError(str(e)) from None
    print(json.dumps({"out": str(result.out_dir), "model": str(result.model_path),
                      "steps": result.steps, "wall_seconds": round(result.wall_seconds, 2),
                      "losses": result.losses, **result.value_function.fingerprint()}, indent=1))
    return 0


def _cmd_import_reference(args: argparse.Namespace) -> int:
    from training.io import save_value_function
    from training.reference import import_reference

    vf = import_reference(args.directory)
    path = save_value_function(vf, args.out)
    print(json.dumps({"out": str(path), "system": vf.system.spec(), **vf.fingerprint(),
                      "check_points_max_error": vf.metadata.get("check_points_max_error")},
                     indent=1))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from training.config import add_config_arguments, preset_names

    p = add_command(sub, "train", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("system_name", nargs="?", default=None, metavar="SYSTEM",
                   help="registry name, e.g. dubins3d-avoid (see `hjr list`), or module:Class")
    p.add_argument("--system", default=None, metavar="MODULE:CLASS",
                   help="a user's own system: an importable ControlAffineSystem subclass")
    p.add_argument("--param", action="append", default=None, metavar="KEY=VALUE",
                   help="system constructor argument (JSON value), repeatable")
    p.add_argument("--system-params", default=None, metavar="JSON",
                   help="the system parameters as one JSON object (same as --param)")
    p.add_argument("--preset", default="cpu", help=f"config preset: {preset_names()} (default cpu)")
    p.add_argument("--out", default=None, help="run directory (default runs/NAME-MODE)")
    p.add_argument("--resume", action="store_true",
                   help="continue the checkpoint in --out (threads, progress and logging "
                        "options may differ)")
    p.add_argument("--init", default=None, metavar="MODEL",
                   help="warm start from a saved model of the same system and network shape "
                        "(run dir or model.json), e.g. to fine-tune at the full horizon with "
                        "--curriculum-steps 0 --lr 2e-4")
    p.add_argument("--max-steps", type=int, default=None,
                   help="stop after this many total steps (with a checkpoint)")
    add_config_arguments(p)
    p.set_defaults(func=_cmd_train)

    q = add_command(sub, "import-reference")
    q.add_argument("directory", help="reference dir with config.json and one .pth state dict")
    q.add_argument("--out", required=True, help="output directory (model.json + model.safetensors)")
    q.set_defaults(func=_cmd_import_reference)
