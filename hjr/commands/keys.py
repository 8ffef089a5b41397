"""``hjr keygen`` and ``hjr sign``: Ed25519 keys for certificates.

    hjr keygen --out keys/mine.pem            # writes mine.pem (0600) and mine.pub.pem
    hjr sign CERT.json --key keys/mine.pem    # signs an intact certificate in place (or --out)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _cmd_keygen(args: argparse.Namespace) -> int:
    from safety_filter.trust.signing import generate_keypair, key_id, load_public_key

    private, public = generate_keypair(args.out, args.public_out)
    print(f"private key {private} (keep it secret), public key {public}, key id "
          f"{key_id(load_public_key(public))}")
    return 0


def _cmd_sign(args: argparse.Namespace) -> int:
    from safety_filter.trust.certificate import sign_certificate, write_json_atomic

    record = json.loads(Path(args.certificate).read_text())
    signed = sign_certificate(record, args.key, where=args.certificate)
    out = args.out or args.certificate
    write_json_atomic(out, signed)
    print(f"{out}: signed by key {signed['signature']['key_id']}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("keygen", help="make an Ed25519 key pair for signing certificates",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="private key path (PEM; refused if it exists)")
    p.add_argument("--public-out", default=None,
                   help="public key path (default: OUT with .pub.pem)")
    p.set_defaults(func=_cmd_keygen)

    q = sub.add_parser("sign", help="sign an intact certificate with an Ed25519 private key",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    q.add_argument("certificate", help="certificate JSON")
    q.add_argument("--key", required=True, help="Ed25519 private key (PEM)")
    q.add_argument("--out", default=None, help="write here instead of in place")
    q.set_defaults(func=_cmd_sign)
