"""Verification certificates: JSON files bound to a value function and its system.

The format and its checks (this module works on dicts; the conversion to and from
:class:`~safety_filter.verification.result.VerificationResult` is in
:mod:`safety_filter.verification.result`).
A certificate holds everything a ``VerificationResult`` holds, plus

* ``schema`` / ``schema_version``: ``"hjr-verification-certificate"``, :data:`SCHEMA_VERSION`;
* ``value_function``: the value function's ``fingerprint()`` (its kind and the sha256 of its
  weights or defining data) -- a certificate is valid only for exactly that function;
* ``system``: the system spec ``{"name", "mode", "params"}``;
* ``guarantee``: the statement in words;
* ``integrity``: ``{"algorithm", "fields", "digest"}``: the sha256 of each other top-level field's
  canonical JSON (keys sorted, no spaces, floats in Python's shortest round-trip form) and the
  sha256 of that map; checked on every load, so an edited, added or removed field is refused by
  name;
* ``signature`` (optional): an Ed25519 signature of the digest (:mod:`safety_filter.trust.signing`); a
  load with ``public_key=`` requires it. The digest catches edits; only the signature catches an
  edit whose author also recomputed the digest. The functions here check the format, the seal, the
  binding and an explicit key only; what an unsigned record is worth where a filter uses it is
  the trust policy's (:mod:`safety_filter.trust.policy`: applied by ``load_certificate``,
  ``load_verified``, ``load_band`` and every filter entry point).

Non-finite floats (``delta = -inf`` when no failure was ever found) are stored as the strings
``"inf"`` / ``"-inf"``. Files are written atomically (temporary file, then ``os.replace``) and read
with ``json`` only.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hj_envs.fileio import atomic_write_text
from hj_envs.system import canonical

__all__ = ["FIELDS", "OPTIONAL_FIELDS", "SCHEMA", "SCHEMA_VERSION", "check_binding",
           "check_integrity", "check_record", "decode", "encode", "read_certificate", "seal",
           "sign_certificate", "training_state", "write_json_atomic"]

SCHEMA = "hjr-verification-certificate"
SCHEMA_VERSION = 2  # 2: sealed (integrity digest, optional signature)
INTEGRITY_ALGORITHM = "sha256/canonical-json/v1"
#: top-level keys outside the digest: the seal itself
_SEAL_KEYS = ("integrity", "signature")

FIELDS = (
    "delta", "converged", "status", "epsilon", "beta", "n_samples", "sample_method", "robust_k",
    "max_iterations", "seed", "shard_size", "rollout", "history", "confidence_bound",
    "final_failures", "fallback", "dt_check", "mode", "horizon", "elapsed_s", "executor", "extra",
    "method", "confirm", "band",
)
#: fields added after certificates were first shipped, with the value a certificate without them
#: has (issue 12: verification method, pilot method's confirming test, band certificate)
OPTIONAL_FIELDS = {"method": "paper", "confirm": None, "band": None}


def encode(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return "nan" if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    if isinstance(obj, dict):
        return {str(k): encode(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [encode(v) for v in obj]
    return obj


def _decode_float(v: Any) -> Any:
    if isinstance(v, str) and v in ("inf", "-inf", "nan"):
        return float(v)
    return v


def decode(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: decode(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [decode(v) for v in obj]
    return _decode_float(obj)


def _canonical_json(value: Any) -> str:
    return json.dumps(encode(value), sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                      allow_nan=False)


def _sha(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _integrity(record: Mapping) -> dict:
    fields = {k: _sha(_canonical_json(v)) for k, v in sorted(record.items())
              if k not in _SEAL_KEYS}
    return {"algorithm": INTEGRITY_ALGORITHM, "fields": fields,
            "digest": _sha(_canonical_json(fields))}


def seal(record: Mapping, private_key: Any = None) -> dict:
    """``record`` (JSON-encoded) with a fresh ``integrity`` block, signed when ``private_key``
    (PEM path, PEM text or key object) is given; any old seal is dropped."""
    out = {k: v for k, v in encode(dict(record)).items() if k not in _SEAL_KEYS}
    out["integrity"] = _integrity(out)
    if private_key is not None:
        from safety_filter.trust.signing import sign_digest  # noqa: PLC0415

        out["signature"] = sign_digest(out["integrity"]["digest"], private_key)
    return out


def sign_certificate(record: Mapping, private_key: Any, where: str = "certificate") -> dict:
    """A sealed ``record`` signed with ``private_key``; it is checked first (:func:`check_record`:
    schema, fields, integrity), so only an intact certificate can be signed."""
    check_record(record, where)
    return seal(record, private_key)


def check_integrity(record: Mapping, where: str = "certificate", public_key: Any = None) -> None:
    """``ValueError`` unless ``record``'s contents match its ``integrity`` digest (naming every
    edited, added or removed field) and, with ``public_key``, its signature verifies."""
    seal_ = record.get("integrity")
    if not isinstance(seal_, Mapping) or "fields" not in seal_ or "digest" not in seal_:
        raise ValueError(f"{where}: no integrity digest (unsealed; re-issue it with hjr verify)")
    if seal_.get("algorithm") != INTEGRITY_ALGORITHM:
        raise ValueError(f"{where}: unknown integrity algorithm {seal_.get('algorithm')!r}")
    stored = dict(seal_["fields"])
    if _sha(_canonical_json(stored)) != seal_["digest"]:
        raise ValueError(f"{where}: its integrity record was edited (the field digests do not "
                         "match the certificate digest)")
    now = _integrity({k: v for k, v in record.items() if k not in _SEAL_KEYS})["fields"]
    changed = sorted(k for k in stored.keys() & now.keys() if stored[k] != now[k])
    added, removed = sorted(now.keys() - stored.keys()), sorted(stored.keys() - now.keys())
    if changed or added or removed:
        parts = [f"edited field{'s' if len(changed) > 1 else ''} {', '.join(changed)}"] if changed \
            else []
        parts += [f"added {', '.join(added)}"] if added else []
        parts += [f"removed {', '.join(removed)}"] if removed else []
        raise ValueError(f"{where}: contents do not match its integrity digest ({'; '.join(parts)})"
                         ": the certificate was changed after it was issued")
    if public_key is not None:
        from safety_filter.trust.signing import verify_digest_signature  # noqa: PLC0415

        verify_digest_signature(seal_["digest"], record.get("signature"), public_key, where)


def training_state(vf) -> dict | None:
    """The training progress a learned model's metadata records: ``{"step", "total_steps",
    "complete"}`` (None for a model without one: a grid, an import, an analytic value)."""
    meta = getattr(vf, "metadata", None) or {}
    train = meta.get("train") if isinstance(meta, Mapping) else None
    if not isinstance(train, Mapping) or "step" not in train:
        return None
    step, total = int(train["step"]), train.get("total_steps")
    total = None if total is None else int(total)
    return {"step": step, "total_steps": total, "complete": total is None or step >= total}


def write_json_atomic(path: str | os.PathLike | None, obj: dict) -> str:
    """``json.dumps(obj)`` (non-finite floats as strings), written atomically when ``path``."""
    text = json.dumps(encode(obj), indent=1, sort_keys=False)
    if path is not None:
        atomic_write_text(path, text)
    return text


def check_binding(cert: dict, vf) -> None:
    """``ValueError`` unless the certificate dict was issued for ``vf`` and ``vf.system``."""
    fp = encode(dict(vf.fingerprint()))
    if canonical(cert["value_function"]) != canonical(fp):
        raise ValueError(
            "certificate does not belong to this value function: certificate fingerprint "
            f"{cert['value_function']} vs value function {fp}")
    spec = encode(vf.system.spec())
    if canonical(cert["system"]) != canonical(spec):
        raise ValueError(f"certificate is for system {cert['system']}, value function's system "
                         f"is {spec}")


def check_record(raw: Any, where: str = "certificate", vf=None, public_key: Any = None) -> dict:
    """Validate a certificate dict (schema, version, fields, integrity, signature with
    ``public_key``, binding with ``vf``); returns it. ``ValueError`` naming the problem."""
    if not isinstance(raw, Mapping) or raw.get("schema") != SCHEMA:
        raise ValueError(f"{where}: not a {SCHEMA} file")
    if raw.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"{where}: schema version {raw.get('schema_version')!r}, "
                         f"this code reads {SCHEMA_VERSION}"
                         + (" (version 1 certificates are unsealed: re-issue it with hjr verify)"
                            if raw.get("schema_version") == 1 else ""))
    check_integrity(raw, where, public_key)
    missing = [f for f in (*FIELDS, "system", "value_function")
               if f not in raw and f not in OPTIONAL_FIELDS]
    if missing:
        raise ValueError(f"{where}: certificate misses fields {missing}")
    if vf is not None:
        check_binding(raw, vf)
    return decode(dict(raw))


def read_certificate(path: str | os.PathLike, vf=None, public_key: Any = None) -> dict:
    """The checked certificate dict of the file ``path`` (see :func:`check_record`)."""
    try:
        raw = json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not a JSON certificate ({e})") from None
    return check_record(raw, str(path), vf, public_key)
