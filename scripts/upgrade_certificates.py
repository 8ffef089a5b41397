"""Upgrade schema-1 certificates (unsealed) to schema 2: the same contents plus an integrity digest
and, with ``--key``, the project's signature. Each file is checked first as schema 1 was: schema,
fields, the ``certified`` flag and, with ``--model``, the binding to that model.

    python scripts/upgrade_certificates.py safety_filter/certificates/dubins3d-avoid.json \
        --model dubins3d-avoid --key .keys/hjr-project.pem

Only for files whose contents are known to be what ``hjr verify`` wrote: sealing an edited
schema-1 file would seal the edit.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hjr.loading import load_model
from safety_filter.trust.certificate import (
    SCHEMA,
    SCHEMA_VERSION,
    check_binding,
    record_to_result,
    seal,
    write_json_atomic,
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("certificates", nargs="+")
    ap.add_argument("--model", action="append", default=None,
                    help="model each certificate is bound to (one per certificate, in order)")
    ap.add_argument("--key", default=None, help="Ed25519 private key (PEM) to sign with")
    args = ap.parse_args()
    models = args.model or [None] * len(args.certificates)
    if len(models) != len(args.certificates):
        raise SystemExit("give one --model per certificate, or none")
    for path, model in zip(args.certificates, models):
        raw = json.loads(Path(path).read_text())
        if raw.get("schema") != SCHEMA or raw.get("schema_version") not in (1, SCHEMA_VERSION):
            raise SystemExit(f"{path}: not a schema-1/2 {SCHEMA} file")
        raw["schema_version"] = SCHEMA_VERSION
        record_to_result(raw, path)  # fields and the certified flag
        if model:
            check_binding(raw, load_model(model))
        write_json_atomic(path, seal(raw, args.key))
        print(f"{path}: sealed{' and signed' if args.key else ''}")


if __name__ == "__main__":
    main()
