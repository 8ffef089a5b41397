"""Re-run the verification a certificate records and compare, number for number.

A certificate stores everything that makes its run deterministic: seed, N (and how it was sized),
k, M, shard size, rollout settings, dt-check size, dtype and device. :func:`audit` rebuilds those
arguments (:func:`verify_arguments`), runs :func:`safety_filter.verification.verify.verify` again on
the model, and compares delta-hat, the status and every iteration's level, sample count and
failure count (and the dt check's flags).

What the default audit checks, on any machine:

* the decisions, exactly: the status, ``N``, the number of iterations, every iteration's sample and
  failure count, the final failure count and the dt check's three flag counts. A count is a sum of
  yes/no outcomes of seeded rollouts, so on any CPU it is the same unless the run itself differs
  (another model, seed, setting or code).
* the levels (every iteration's level and delta-hat), up to float32 rounding:
  ``|a - b| <= rtol * (1 + |a|)`` with ``rtol = LEVEL_RTOL = 1e-5``. A level is a float32 network
  value ``V(x, T) = l(x) + T a N(x)`` at a sampled state. No BLAS promises the same bits across
  CPU types, MKL code paths (``MKL_CBWR``; ``hj_envs`` selects ``AUTO,STRICT``) or batch sizes, and
  another kernel rounds the terms ``l`` and ``a N`` in their last bits; those terms can be an
  order of magnitude larger than the level (the rocket: ``|l|`` up to ~130 against levels near
  -9), so a few of their ulps are up to ~3e-6 relative to ``1 + |level|``; ``1e-5`` (84 ulps of
  1) leaves room above that (another model is refused before the re-run: the certificate binds
  the weights' sha256). Such an audit passes as *reproduced up to float rounding* and reports
  the largest difference. Measured on an AMD EPYC (AVX2) against the shipped certificates: at
  most 3.0e-8 (both Dubins3D models), 6.0e-8 (the 9-D model) and 3.05e-5 (the rocket, levels
  near -9: 3.0e-6 relative to ``1 + |level|``), every count exact.

``exact=True`` (``hjr audit --exact``) also demands every level and delta-hat bit for bit: what
the same kernels give, i.e. the issuing machine (or one of the same CPU family, MKL version and
code path). Thread counts do not matter where MKL's strict mode holds (:mod:`hj_envs.cpu`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

__all__ = ["LEVEL_RTOL", "AuditReport", "audit", "verify_arguments"]

#: levels and delta-hat may differ by ``LEVEL_RTOL * (1 + |level|)`` (module docstring)
LEVEL_RTOL = 1e-5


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
          rtol: float = LEVEL_RTOL, *, threads: int | None = None) -> AuditReport:
    """Re-run ``cert``'s verification on ``vf`` (which it must be bound to) and compare (see the
    module docstring for ``exact`` and ``rtol``); ``threads``: as in
    :func:`~safety_filter.verification.verify.verify`."""
    from safety_filter.trust.certificate import check_binding, decode
    from safety_filter.verification.verify import verify

    cert = decode(dict(cert))
    check_binding(cert, vf)
    kw = verify_arguments(cert)
    res = verify(vf, progress=progress, executor=executor, threads=threads, **kw)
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
