"""Ed25519 signatures over a certificate's integrity digest.

A sealed certificate (:mod:`safety_filter.trust.certificate`) carries ``integrity.digest``, a sha256 over
its canonical contents. Anyone can recompute that digest after an edit; a signature cannot be
recomputed without the private key. The signed message is ``b"hjr-certificate-v1:" + digest``;
the certificate's ``signature`` block is ``{"algorithm": "ed25519", "key_id", "value"}`` with
``key_id`` the first 16 hex digits of the sha256 of the raw public key and ``value`` base64.

The project's public key ships with the package (:data:`PROJECT_PUBLIC_KEY`) and verifies the
shipped certificates and band files; its private key is never in the repository (``hjr keygen``
makes a pair, ``hjr verify --sign KEY`` and ``hjr sign CERT --key KEY`` use one; band files are
signed the same way, ``hjr sign NAME.band.json --key KEY``). Which keys are trusted, and what an
unsigned record is worth, is the trust policy's (:mod:`safety_filter.trust.policy`). Keys are PEM
files (PKCS#8 private, SubjectPublicKeyInfo public). Needs the ``cryptography`` package.
"""

from __future__ import annotations

import base64
import hashlib
import os
from pathlib import Path
from typing import Any

__all__ = ["PROJECT_PUBLIC_KEY", "generate_keypair", "key_id", "load_private_key",
           "load_public_key", "sign_digest", "verify_digest_signature"]

#: the project's Ed25519 public key (PEM): shipped certificates are signed with its private key
PROJECT_PUBLIC_KEY = Path(__file__).parents[1] / "keys" / "hjr-project.pub.pem"

_CONTEXT = b"hjr-certificate-v1:"


def _crypto():
    try:
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ed25519
    except ImportError as e:  # pragma: no cover - cryptography is a core dependency
        raise ImportError("certificate signatures need the 'cryptography' package: "
                          "pip install cryptography") from e
    return serialization, ed25519


def _read_pem(source: Any, what: str) -> bytes:
    if isinstance(source, bytes):
        return source
    if isinstance(source, str) and source.lstrip().startswith("-----BEGIN"):
        return source.encode()
    path = Path(source)
    if not path.is_file():
        raise FileNotFoundError(f"no such {what} file: {path}")
    return path.read_bytes()


def load_private_key(source: Any):
    """An Ed25519 private key from a PEM path, PEM text/bytes, or a key object."""
    serialization, ed25519 = _crypto()
    if isinstance(source, ed25519.Ed25519PrivateKey):
        return source
    try:
        key = serialization.load_pem_private_key(_read_pem(source, "private key"), password=None)
    except (ValueError, TypeError) as e:
        raise ValueError(f"not an unencrypted PEM private key: {source} ({e})") from None
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise ValueError(f"{source}: not an Ed25519 private key")
    return key


def load_public_key(source: Any = None):
    """An Ed25519 public key from a PEM path, PEM text/bytes, a key object, a private key (its
    public half), or None / ``"project"`` for :data:`PROJECT_PUBLIC_KEY`."""
    serialization, ed25519 = _crypto()
    if source is None or (isinstance(source, str) and source == "project"):
        source = PROJECT_PUBLIC_KEY
    if isinstance(source, ed25519.Ed25519PublicKey):
        return source
    if isinstance(source, ed25519.Ed25519PrivateKey):
        return source.public_key()
    try:
        key = serialization.load_pem_public_key(_read_pem(source, "public key"))
    except (ValueError, TypeError) as e:
        raise ValueError(f"not a PEM public key: {source} ({e})") from None
    if not isinstance(key, ed25519.Ed25519PublicKey):
        raise ValueError(f"{source}: not an Ed25519 public key")
    return key


def key_id(public_key) -> str:
    """First 16 hex digits of the sha256 of the raw 32-byte public key."""
    serialization, _ = _crypto()
    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:16]


def generate_keypair(private_path: str | os.PathLike, public_path: str | os.PathLike | None = None
                     ) -> tuple[Path, Path]:
    """Write a new Ed25519 key pair as PEM (the private file with mode 0600); refuses to
    overwrite an existing private key. Returns ``(private_path, public_path)``."""
    serialization, ed25519 = _crypto()
    private_path = Path(private_path)
    public_path = Path(public_path) if public_path else private_path.with_suffix(".pub.pem")
    if private_path.exists():
        raise FileExistsError(f"{private_path} exists; not overwriting a private key")
    key = ed25519.Ed25519PrivateKey.generate()
    private_path.parent.mkdir(parents=True, exist_ok=True)
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    fd = os.open(private_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)
    public_path.write_bytes(key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    return private_path, public_path


def sign_digest(digest: str, private_key: Any) -> dict:
    """The ``signature`` block for a certificate whose ``integrity.digest`` is ``digest``."""
    key = load_private_key(private_key)
    sig = key.sign(_CONTEXT + digest.encode("ascii"))
    return {"algorithm": "ed25519", "key_id": key_id(key.public_key()),
            "value": base64.b64encode(sig).decode("ascii")}


def verify_digest_signature(digest: str, signature: dict | None, public_key: Any = None,
                            where: str = "certificate") -> None:
    """``ValueError`` unless ``signature`` is a valid Ed25519 signature of ``digest`` by
    ``public_key`` (default: the project's key)."""
    from cryptography.exceptions import InvalidSignature

    key = load_public_key(public_key)
    if not signature:
        raise ValueError(f"{where}: not signed (a public key was given, so a signature is "
                         "required)")
    if signature.get("algorithm") != "ed25519":
        raise ValueError(f"{where}: signature algorithm {signature.get('algorithm')!r}, "
                         "expected ed25519")
    kid = key_id(key)
    if signature.get("key_id") != kid:
        raise ValueError(f"{where}: signed by key {signature.get('key_id')}, not by the given "
                         f"key {kid}")
    try:
        key.verify(base64.b64decode(signature.get("value", "")), _CONTEXT + digest.encode("ascii"))
    except (InvalidSignature, ValueError, TypeError):
        raise ValueError(f"{where}: invalid signature for key {kid} (the certificate or its "
                         "signature was changed)") from None
