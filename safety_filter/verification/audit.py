"""Re-run the verification a certificate records and compare, number for number.

A certificate stores everything that makes its run deterministic: seed, N (and how it was sized),
k, M, shard size, rollout settings, dt-check size, dtype and device. :func:`audit` rebuilds those
arguments (:func:`verify_arguments`), runs :func:`safety_filter.verification.verify.verify` again on the
model,
and compares delta-hat, the status and every iteration's level, sample count and failure count
(and the dt check's flags).

Counts (samples, failures, the status) must agree exactly. Levels and delta-hat are float32 values
of the network at the failing states: on the issuing machine's arithmetic they reproduce bit for
bit, but another CPU kernel (another CPU type, or MKL's reproducible mode, which ``hj_envs``
selects, against a certificate issued without it) rounds differently in the last digits. An audit
whose counts all agree and whose levels differ by at most ``rtol * (1 + |level|)`` therefore passes
as *reproduced up to float rounding* and says by how much; ``exact=True`` requires the bits.
"""

from __future__ import annotations

import math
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
    exact: bool = False
    max_level_difference: float = 0.0
    rounding: list[str] = field(default_factory=list)

    def summary(self) -> str:
        if self.matches and self.exact:
            return (f"audit passed: delta_hat {self.audited_delta!r} and all {self.iterations} "
                    f"iterations' levels and failure counts reproduced exactly "
                    f"({self.seconds:.1f} s)")
        if self.matches:
            return (f"audit passed up to float rounding: all {self.iterations} iterations' sample "
                    f"and failure counts reproduced exactly; levels differ by at most "
                    f"{self.max_level_difference:.3g} (delta_hat {self.recorded_delta!r} issued, "
                    f"{self.audited_delta!r} now: this machine's float32 kernels round "
                    f"differently) ({self.seconds:.1f} s)")
        return "audit FAILED: " + "; ".join(self.differences)


def verify_arguments(cert: dict) -> dict:
    """Keyword arguments of :func:`~safety_filter.verification.verify.verify` that repeat ``cert``'s run."""
    import torch

    from safety_filter.verification.rollout import RolloutConfig
    from safety_filter.verification.verify import method_arguments

    extra = cert.get("extra") or {}
    kw: dict[str, Any] = dict(
        epsilon=cert["epsilon"], beta=cert["beta"], seed=cert["seed"],
        robust_k=cert["robust_k"], max_iterations=cert["max_iterations"],
        rollout_config=RolloutConfig.from_record(cert["rollout"]), shard_size=cert["shard_size"],
        dt_check_samples=(cert["dt_check"] or {}).get("states", 0),
        dtype=getattr(torch, str(extra.get("dtype", "float32"))),
        device=extra.get("device", "cpu"))
    if cert.get("dt_check"):
        kw["dt_tolerance"] = cert["dt_check"]["tolerance"]
        kw["dt_check_on"] = cert["dt_check"].get("sampled_from", "domain")
    kw.update(method_arguments(cert))  # "paper" for certificates from before the method field
    sm = cert.get("sample_method")
    if sm == "given":
        kw["n_samples"] = cert["n_samples"]
    elif sm == "exact":
        kw["exact_n"] = True
    return kw


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and a != a and b != b:
        return True  # both NaN
    return a == b


def audit(cert: dict, vf, progress: bool = False, executor: str = "local", exact: bool = False,
          rtol: float = 1e-5) -> AuditReport:
    """Re-run ``cert``'s verification on ``vf`` (which it must be bound to) and compare (see the
    module docstring for ``exact`` and ``rtol``)."""
    from safety_filter.trust.certificate import check_binding, decode
    from safety_filter.verification.verify import verify

    cert = decode(dict(cert))
    check_binding(cert, vf)
    kw = verify_arguments(cert)
    res = verify(vf, progress=progress, executor=executor, **kw)
    diffs: list[str] = []
    rounding: list[str] = []
    worst = 0.0

    def level(name: str, a: Any, b: Any) -> None:
        nonlocal worst
        if _same(a, b):
            return
        msg = f"{name}: certificate {a!r}, audit {b!r}"
        if (not exact and isinstance(a, float) and isinstance(b, float) and math.isfinite(a)
                and math.isfinite(b) and abs(a - b) <= rtol * (1.0 + abs(a))):
            worst = max(worst, abs(a - b))
            rounding.append(msg)
        else:
            diffs.append(msg)

    level("delta", cert["delta"], res.delta)
    for name, now in (("status", res.status), ("n_samples", res.n_samples),
                      ("final_failures", res.final_failures)):
        if not _same(cert[name], now):
            diffs.append(f"{name}: certificate {cert[name]!r}, audit {now!r}")
    rec, new = cert["history"], res.history
    if len(rec) != len(new):
        diffs.append(f"iterations: certificate {len(rec)}, audit {len(new)}")
    for i, (a, b) in enumerate(zip(rec, new)):
        if "level" in a:
            level(f"iteration {i} level", a["level"], b.get("level"))
        for key in ("samples", "failures"):
            if key in a and not _same(a[key], b.get(key)):
                diffs.append(f"iteration {i} {key}: certificate {a[key]!r}, audit {b.get(key)!r}")
    if cert.get("dt_check") and res.dt_check:
        for key in ("failures_dt", "failures_half_dt", "changed"):
            if cert["dt_check"].get(key) != res.dt_check.get(key):
                diffs.append(f"dt check {key}: certificate {cert['dt_check'].get(key)}, audit "
                             f"{res.dt_check.get(key)}")
    return AuditReport(matches=not diffs, differences=diffs, recorded_delta=cert["delta"],
                       audited_delta=res.delta, iterations=len(new), seconds=res.elapsed_s,
                       exact=not diffs and not rounding, max_level_difference=worst,
                       rounding=rounding)
