"""Re-run the verification a certificate records and compare, number for number.

A certificate stores everything that makes its run deterministic: seed, N (and how it was sized),
k, M, shard size, rollout settings, dt-check size, dtype and device. :func:`audit` rebuilds those
arguments (:func:`verify_arguments`), runs :func:`safety_filter.verify.verify` again on the model,
and compares delta-hat, the status and every iteration's level, sample count and failure count
(and the dt check's flags). Floats are compared exactly: the same seed on the same device gives
the same numbers (DESIGN.md, randomness).
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field
from typing import Any

__all__ = ["AuditReport", "audit", "verify_arguments"]


@dataclass
class AuditReport:
    """``matches``: every compared quantity agrees; ``differences``: what does not, in words."""

    matches: bool
    differences: list[str] = field(default_factory=list)
    recorded_delta: float = float("nan")
    audited_delta: float = float("nan")
    iterations: int = 0
    seconds: float = 0.0

    def summary(self) -> str:
        if self.matches:
            return (f"audit passed: delta_hat {self.audited_delta!r} and all {self.iterations} "
                    f"iterations' levels and failure counts reproduced exactly "
                    f"({self.seconds:.1f} s)")
        return "audit FAILED: " + "; ".join(self.differences)


def verify_arguments(cert: dict) -> dict:
    """Keyword arguments of :func:`~safety_filter.verify.verify` that repeat ``cert``'s run."""
    import torch

    from safety_filter.rollout import RolloutConfig
    from safety_filter.verify import verify

    extra = cert.get("extra") or {}
    kw: dict[str, Any] = dict(
        epsilon=cert["epsilon"], beta=cert["beta"], seed=cert["seed"],
        robust_k=cert["robust_k"], max_iterations=cert["max_iterations"],
        rollout_config=RolloutConfig(**cert["rollout"]), shard_size=cert["shard_size"],
        dt_check_samples=(cert["dt_check"] or {}).get("states", 0),
        dtype=getattr(torch, str(extra.get("dtype", "float32"))),
        device=extra.get("device", "cpu"))
    if cert.get("dt_check"):
        kw["dt_tolerance"] = cert["dt_check"]["tolerance"]
        kw["dt_check_on"] = cert["dt_check"].get("sampled_from", "domain")
    params = inspect.signature(verify).parameters
    if "method" in params:  # certificates from before the method field used the paper's
        kw["method"] = cert.get("method") or "paper"
    sm = cert.get("sample_method")
    if sm == "given":
        kw["n_samples"] = cert["n_samples"]
    elif sm == "exact" and "exact_n" in params:
        kw["exact_n"] = True
    return kw


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and a != a and b != b:
        return True  # both NaN
    return a == b


def audit(cert: dict, vf, progress: bool = False, executor: str = "local") -> AuditReport:
    """Re-run ``cert``'s verification on ``vf`` (which it must be bound to) and compare."""
    from safety_filter.certificate import _dec, check_binding
    from safety_filter.verify import verify

    cert = _dec(dict(cert))
    check_binding(cert, vf)
    kw = verify_arguments(cert)
    res = verify(vf, progress=progress, executor=executor, **kw)
    diffs: list[str] = []
    for name, now in (("delta", res.delta), ("status", res.status),
                      ("n_samples", res.n_samples), ("final_failures", res.final_failures)):
        if not _same(cert[name], now):
            diffs.append(f"{name}: certificate {cert[name]!r}, audit {now!r}")
    rec, new = cert["history"], res.history
    if len(rec) != len(new):
        diffs.append(f"iterations: certificate {len(rec)}, audit {len(new)}")
    for i, (a, b) in enumerate(zip(rec, new)):
        for key in ("level", "samples", "failures"):
            if key in a and not _same(a[key], b.get(key)):
                diffs.append(f"iteration {i} {key}: certificate {a[key]!r}, audit {b.get(key)!r}")
    if cert.get("dt_check") and res.dt_check:
        for key in ("failures_dt", "failures_half_dt", "changed"):
            if cert["dt_check"].get(key) != res.dt_check.get(key):
                diffs.append(f"dt check {key}: certificate {cert['dt_check'].get(key)}, audit "
                             f"{res.dt_check.get(key)}")
    return AuditReport(matches=not diffs, differences=diffs, recorded_delta=cert["delta"],
                       audited_delta=res.delta, iterations=len(new), seconds=res.elapsed_s)
