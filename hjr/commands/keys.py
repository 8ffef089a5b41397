"""``hjr keygen`` and ``hjr sign``: Ed25519 keys for certificates.

    hjr keygen --out keys/mine.pem            # writes mine.pem (0600) and mine.pub.pem
                                              # (an existing key is kept: --force replaces it)
    hjr sign CERT.json --key keys/mine.pem    # signs an intact certificate in place (or --out)
    hjr sign NAME.band.json --key keys/mine.pem   # a band file, the same way
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hjr.commands import add_command
from hjr.errors import CLIError


def _cmd_keygen(args: argparse.Namespace) -> int:
    from safety_filter.trust.signing import generate_keypair, key_id, load_public_key

    private = Path(args.out)
    public = Path(args.public_out) if args.public_out else private.with_suffix(".pub.pem")
    for p in (private, public):
        if p.is_dir():
            raise CLIError(f"{p} is a directory, not a key file")
    existing = [p for p in (private, public) if p.exists()]
    if existing and not args.force:
        raise CLIError(f"{' and '.join(map(str, existing))} already exist{'s' * (len(existing) == 1)}"
                       "; not overwriting a key (give another --out, or --force to replace the "
                       "pair: the old private key is lost)")
    for p in existing:
        p.unlink()
    private, public = generate_keypair(private, public)
    print(f"private key {private} (keep it secret), public key {public}, key id "
          f"{key_id(load_public_key(public))}")
    return 0


def _cmd_sign(args: argparse.Namespace) -> int:
    from safety_filter.trust.bands import BAND_SCHEMA, sign_band
    from safety_filter.trust.certificate import sign_certificate, write_json_atomic

    record = json.loads(Path(args.certificate).read_text())
    sign = sign_band if isinstance(record, dict) and record.get("schema") == BAND_SCHEMA \
        else sign_certificate  # a band file (<name>.band.json) is signed like a certificate
    signed = sign(record, args.key, where=args.certificate)
    out = args.out or args.certificate
    write_json_atomic(out, signed)
    print(f"{out}: signed by key {signed['signature']['key_id']}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "keygen", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True,
                   help="private key path (PEM; refused if it or the public key exists, unless "
                        "--force)")
    p.add_argument("--public-out", default=None,
                   help="public key path (default: OUT with .pub.pem)")
    p.add_argument("--force", action="store_true",
                   help="replace an existing key pair at these paths (the old private key is lost)")
    p.set_defaults(func=_cmd_keygen)

    q = add_command(sub, "sign", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    q.add_argument("certificate", help="certificate JSON (or band file, NAME.band.json)")
    q.add_argument("--key", required=True, help="Ed25519 private key (PEM)")
    q.add_argument("--out", default=None, help="write here instead of in place")
    q.set_defaults(func=_cmd_sign)
