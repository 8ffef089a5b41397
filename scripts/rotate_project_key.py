"""Rotate the project's signing key: every shipped record is re-signed by a new key, after its
signature by the current project key has been verified.

    python scripts/rotate_project_key.py --new-key .keys/hjr-project.pem

Why: the project's private key lives outside the repository (``.keys/``, gitignored) and can be
lost with a machine. A lost key cannot sign the next shipped model, and no new key can sign
for the old one. A rotation keeps the chain of trust: each certificate and band file in
``safety_filter/certificates/`` must verify under the current public key
(``safety_filter/keys/hjr-project.pub.pem``) before it is re-signed (the signature covers only
the record's integrity digest, so contents and digests stay as they were and every band file's
``certificate_digest`` still names its certificate). Then the new public key replaces the
current one, and the old one is kept in ``safety_filter/keys/retired/<key id>.pub.pem`` as a
record (it is not trusted: the trust policy trusts the current project key only).

Nothing is written unless every record verifies. ``--new-key`` is created (0600) when it does
not exist; an existing key is used as it is (a resumed rotation).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from safety_filter.trust.bands import BAND_SCHEMA, sign_band
from safety_filter.trust.certificate import check_integrity, sign_certificate, write_json_atomic
from safety_filter.trust.signing import (
    PROJECT_PUBLIC_KEY,
    generate_keypair,
    key_id,
    load_private_key,
    load_public_key,
    verify_digest_signature,
)

ROOT = Path(__file__).resolve().parents[1]
RECORDS = ROOT / "safety_filter" / "certificates"


def rotate(new_key: Path, records_dir: Path = RECORDS, public_key: Path = PROJECT_PUBLIC_KEY,
           dry_run: bool = False) -> list[str]:
    """Re-sign every ``*.json`` record of ``records_dir`` by ``new_key`` (PEM private key, made if
    absent) after verifying it under ``public_key``; then install the new public key at
    ``public_key`` and retire the old one beside it. Returns the lines it reports."""
    old = load_public_key(public_key)
    old_id = key_id(old)
    verified: list[tuple[Path, str, dict]] = []
    for path in sorted(records_dir.glob("*.json")):  # every record first: a failure writes nothing
        raw = json.loads(path.read_text())
        where = f"{records_dir.name}/{path.name}"
        check_integrity(raw, where)  # contents match the digest
        verify_digest_signature(raw["integrity"]["digest"], raw.get("signature"), old, where)
        verified.append((path, where, raw))
    lines = [f"{len(verified)} records verified under the current key {old_id}"]
    if dry_run:
        return lines + ["dry run: nothing written"]
    if not new_key.exists():
        generate_keypair(new_key, new_key.with_suffix(".pub.pem"))
    new_priv = load_private_key(new_key)
    new_id = key_id(new_priv.public_key())
    if new_id == old_id:
        raise SystemExit(f"{new_key} is the current project key {old_id}: nothing to rotate")
    signed: list[tuple[Path, dict]] = []
    for path, where, raw in verified:
        sign = sign_band if raw.get("schema") == BAND_SCHEMA else sign_certificate
        out = sign(raw, new_priv, where=where)
        if out["integrity"]["digest"] != raw["integrity"]["digest"]:
            raise SystemExit(f"{where}: re-signing changed its digest; nothing written")
        verify_digest_signature(out["integrity"]["digest"], out["signature"],
                                new_priv.public_key(), where)
        signed.append((path, out))
    for path, out in signed:
        write_json_atomic(path, out)
    retired = public_key.parent / "retired" / f"{old_id}.pub.pem"
    retired.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(public_key, retired)
    from cryptography.hazmat.primitives import serialization  # noqa: PLC0415

    public_key.write_bytes(new_priv.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    return lines + [f"re-signed {len(signed)} records by {new_id}; {public_key.name} is now "
                    f"{new_id}, the old key is {retired.relative_to(public_key.parent)}"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--new-key", required=True, type=Path,
                   help="the new private key (PEM; created with mode 0600 when absent)")
    p.add_argument("--dry-run", action="store_true", help="verify only; write nothing")
    args = p.parse_args(argv)
    for line in rotate(args.new_key, dry_run=args.dry_run):
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
