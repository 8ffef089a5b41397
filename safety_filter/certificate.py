"""Verification certificates: JSON files bound to a value function and its system.

A certificate holds everything :class:`~safety_filter.verify.VerificationResult` holds, plus

* ``schema`` / ``schema_version``: ``"hjr-verification-certificate"``, :data:`SCHEMA_VERSION`;
* ``value_function``: the value function's ``fingerprint()`` (its kind and the sha256 of its
  weights or defining data) -- a certificate is valid only for exactly that function;
* ``system``: the system spec ``{"name", "mode", "params"}``;
* ``guarantee``: the statement in words (informational; recomputed on load).

Non-finite floats (``delta = -inf`` when no failure was ever found) are stored as the strings
``"inf"`` / ``"-inf"``. Files are written atomically (temporary file, then ``os.replace``) and read
with ``json`` only.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from hj_envs.fileio import atomic_write_text
from hj_envs.system import canonical

__all__ = ["SCHEMA", "SCHEMA_VERSION", "check_binding", "load_certificate", "result_to_dict",
           "write_certificate"]

SCHEMA = "hjr-verification-certificate"
SCHEMA_VERSION = 1

_FIELDS = (
    "delta", "converged", "status", "epsilon", "beta", "n_samples", "sample_method", "robust_k",
    "max_iterations", "seed", "shard_size", "rollout", "history", "confidence_bound",
    "final_failures", "fallback", "dt_check", "mode", "horizon", "elapsed_s", "executor", "extra",
)


def _enc(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return "nan" if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    if isinstance(obj, dict):
        return {str(k): _enc(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_enc(v) for v in obj]
    return obj


def _dec_float(v: Any) -> Any:
    if isinstance(v, str) and v in ("inf", "-inf", "nan"):
        return float(v)
    return v


def _dec(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _dec(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_dec(v) for v in obj]
    return _dec_float(obj)


def result_to_dict(result) -> dict:
    """The JSON-ready certificate dict of a :class:`VerificationResult`."""
    d = {"schema": SCHEMA, "schema_version": SCHEMA_VERSION,
         "system": result.system_spec, "value_function": result.value_fingerprint,
         "certified": result.certified, "guarantee": result.guarantee}
    for f in _FIELDS:
        d[f] = getattr(result, f)
    return _enc(d)


def write_certificate(result, path: str | os.PathLike | None = None) -> str:
    """Serialise ``result``; write atomically to ``path`` if given. Returns the JSON text."""
    return write_json_atomic(path, result_to_dict(result))


def write_json_atomic(path: str | os.PathLike | None, obj: dict) -> str:
    """``json.dumps(obj)`` (non-finite floats as strings), written atomically when ``path``."""
    text = json.dumps(_enc(obj), indent=1, sort_keys=False)
    if path is not None:
        atomic_write_text(path, text)
    return text


def check_binding(cert: dict, vf) -> None:
    """``ValueError`` unless the certificate dict was issued for ``vf`` and ``vf.system``."""
    fp = _enc(dict(vf.fingerprint()))
    if canonical(cert["value_function"]) != canonical(fp):
        raise ValueError(
            "certificate does not belong to this value function: certificate fingerprint "
            f"{cert['value_function']} vs value function {fp}")
    spec = _enc(vf.system.spec())
    if canonical(cert["system"]) != canonical(spec):
        raise ValueError(f"certificate is for system {cert['system']}, value function's system "
                         f"is {spec}")


def load_certificate(path: str | os.PathLike, vf=None):
    """Read a certificate; with ``vf``, check that it is bound to ``vf`` and its system.

    Returns a :class:`~safety_filter.verify.VerificationResult`. Raises ``ValueError`` for a file
    that is not a certificate, has another schema version or misses fields, or (with ``vf``) a
    fingerprint or system mismatch.
    """
    from safety_filter.verify import VerificationResult  # noqa: PLC0415

    try:
        raw = json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not a JSON certificate ({e})") from None
    if not isinstance(raw, dict) or raw.get("schema") != SCHEMA:
        raise ValueError(f"{path}: not a {SCHEMA} file")
    if raw.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"{path}: schema version {raw.get('schema_version')!r}, "
                         f"this code reads {SCHEMA_VERSION}")
    missing = [f for f in (*_FIELDS, "system", "value_function") if f not in raw]
    if missing:
        raise ValueError(f"{path}: certificate misses fields {missing}")
    if vf is not None:
        check_binding(raw, vf)
    d = _dec(raw)
    kwargs = {f: d[f] for f in _FIELDS}
    kwargs["system_spec"] = d["system"]
    kwargs["value_fingerprint"] = raw["value_function"]
    result = VerificationResult(**kwargs)
    if bool(raw.get("certified")) != result.certified:
        raise ValueError(f"{path}: 'certified' flag disagrees with status/converged")
    return result
