"""``hjr train`` and ``hjr import-reference``."""

from __future__ import annotations

import argparse
import json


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
    p = sub.add_parser("import-reference",
                       help="convert a published DeepReach reference network to safetensors+JSON")
    p.add_argument("directory", help="reference dir with config.json and one .pth state dict")
    p.add_argument("--out", required=True, help="output directory (model.json + model.safetensors)")
    p.set_defaults(func=_cmd_import_reference)
