"""What the package ships, and the trust checks bound to it.

A shipped verified model is a pretrained value function (``training/pretrained/<name>``) with a
certificate issued for exactly those weights (``safety_filter/certificates/<name>.json``,
:data:`CERTIFICATE_DIR`). A certificate or band record *claims to be a shipped model*
(:func:`shipped_claim`) when its ``value_function`` fingerprint is exactly the fingerprint of a
shipped verified model's weights (the sha256 of ``training/pretrained/<name>.safetensors``), or
when its file lies in :data:`CERTIFICATE_DIR`. :func:`check_trust` applies the trust policy
(:mod:`safety_filter.trust.policy`) with that claim: under the default policy such a record must
carry a signature by a trusted key.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from safety_filter.trust.policy import enforce, resolve_trust

__all__ = ["CERTIFICATE_DIR", "certificate_path", "check_trust", "shipped_claim",
           "shipped_fingerprints", "verified_names"]

CERTIFICATE_DIR = Path(__file__).parents[1] / "certificates"


def verified_names() -> list[str]:
    """Names that have both shipped weights and a shipped certificate."""
    from training.pretrained import pretrained_names

    return [n for n in pretrained_names() if certificate_path(n).is_file()]


def certificate_path(name: str) -> Path:
    return Path(CERTIFICATE_DIR) / f"{name}.json"


_weights_sha: dict[tuple[str, int, int], str] = {}  # (path, mtime_ns, size) -> sha256


def shipped_fingerprints() -> dict[str, str]:
    """``{sha256 of the weights file: name}`` of every shipped verified model (the sha256 a
    shipped model's ``fingerprint()`` records; each file is hashed once per process and change)."""
    from training.pretrained import PRETRAINED_DIR

    out = {}
    for name in verified_names():
        path = Path(PRETRAINED_DIR) / f"{name}.safetensors"
        st = path.stat()
        key = (str(path), st.st_mtime_ns, st.st_size)
        if key not in _weights_sha:
            _weights_sha[key] = hashlib.sha256(path.read_bytes()).hexdigest()
        out[_weights_sha[key]] = name
    return out


def shipped_claim(record: Mapping, path: str | os.PathLike | None = None) -> str | None:
    """The shipped model ``record`` (a certificate or band record) claims to be, or None: its
    ``value_function`` is exactly ``{"kind", "sha256"}`` with the sha256 of a shipped model's
    weights, or its file ``path`` lies in :data:`CERTIFICATE_DIR` (that file's model name)."""
    fp = record.get("value_function")
    if isinstance(fp, Mapping) and set(fp) == {"kind", "sha256"}:
        name = shipped_fingerprints().get(str(fp["sha256"]))
        if name is not None:
            return name
    if path is not None and Path(path).resolve().parent == Path(CERTIFICATE_DIR).resolve():
        return Path(path).name.split(".")[0]
    return None


def check_trust(record: Mapping, where: str, trust: Any = "default",
                path: str | os.PathLike | None = None, kind: str = "certificate") -> bool:
    """The trust policy ``trust`` on a sealed, intact ``record`` read from ``path`` (if a file):
    :func:`safety_filter.trust.policy.enforce` with :func:`shipped_claim`. Returns whether it is
    signed by a trusted key; refuses (``ValueError``) or warns once
    (:class:`~safety_filter.trust.policy.UnsignedCertificateWarning`)."""
    if resolve_trust(trust) == "none":
        return False
    return enforce(record, where, trust, shipped_claim(record, path), kind)
