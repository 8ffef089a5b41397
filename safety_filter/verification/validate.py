"""Validation of a verified level on fresh samples (the paper's "1M validation samples").

Two independent estimates, each from its own derived seed:

* inside the recovered set ``S = {V(x, T) > delta}`` (reach: ``<``): ``n_samples`` i.i.d. uniform
  states of ``S`` (rejection sampling), rolled out; the empirical failure rate ``f / n`` and its
  one-sided Clopper-Pearson upper bound at confidence ``1 - alpha`` (``P[Bin(n, p) <= f] = alpha``);
* over the whole domain: ``domain_samples`` uniform states give the fractions of the domain that are
  learned-safe (avoid: ``V(x, T) > 0``; reach: in the learned reach set ``V(x, T) <= 0``),
  recovered (``S``) and safe under the policy (the rollout does not fail).

:func:`validate_refined` does the first for the refined (binned) correction's recovered set
``union_b {x in X_b : V(x, T) > delta_b}`` and splits the failures by bin.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import torch

from hj_envs.cpu import with_threads
from safety_filter.verification.result import VerificationResult
from safety_filter.verification.rollout import RolloutConfig, rollout
from safety_filter.verification.sampling import (
    _values,
    check_value_function,
    derive_seed,
    level_mask,
    sample_level_set,
)
from safety_filter.verification.scenario import clopper_pearson_upper

__all__ = ["RefinedValidationReport", "ValidationReport", "validate", "validate_refined"]


@dataclass
class ValidationReport:
    """Figures of :func:`validate` (all fractions in [0, 1])."""

    delta: float
    mode: str
    samples: int
    failures: int
    failure_rate: float
    failure_rate_upper: float
    alpha: float
    domain_samples: int
    learned_fraction: float
    recovered_fraction: float
    policy_safe_fraction: float
    recovered_failure_fraction_domain: float
    seconds: float

    def to_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        what = "safe" if self.mode == "avoid" else "reach"
        return (f"validation: {self.failures} failures in {self.samples} samples of the recovered "
                f"{what} set: rate {self.failure_rate:.3g} (upper {self.failure_rate_upper:.3g} at "
                f"{1 - self.alpha:.0%}); domain fractions: learned {what} "
                f"{self.learned_fraction:.4f}, recovered {self.recovered_fraction:.4f}, "
                f"{'safe' if self.mode == 'avoid' else 'reaching'} under the policy "
                f"{self.policy_safe_fraction:.4f}")


@with_threads
def validate(vf, delta: float | VerificationResult, n_samples: int = 1_000_000, seed: int = 0, *,
             rollout_config: RolloutConfig | None = None, domain_samples: int = 100_000,
             alpha: float = 0.05, chunk: int = 100_000, device: torch.device | str = "cpu",
             dtype: torch.dtype = torch.float32, progress: bool = True,
             threads: int | None = None, journal: str | None = None) -> ValidationReport:
    """Estimate the failure rate inside the recovered set and the domain fractions.

    ``delta`` is a number or a :class:`VerificationResult` (its level and rollout settings are
    used; an uncertified result is refused). Sampling runs in chunks of ``chunk`` states.
    ``journal``: path of a checkpoint written after every chunk
    (:mod:`safety_filter.verification.validation_journal`); an interrupted run resumes from it
    with the same call and gives exactly the uninterrupted figures.
    ``threads``: torch CPU threads, chosen as the CLI does (``None`` or ``0``: the cores idle now;
    :func:`hj_envs.cpu.use_threads`); the caller's count is restored afterwards.
    """
    from tqdm.auto import tqdm  # noqa: PLC0415

    t0 = time.perf_counter()
    check_value_function(vf)
    if isinstance(delta, VerificationResult):
        if not delta.certified:
            raise ValueError("validate: the verification result is not certified (no level)")
        if rollout_config is None:
            rollout_config = RolloutConfig.from_record(delta.rollout)
        delta = delta.delta
    delta = float(delta)
    if math.isnan(delta):
        raise ValueError("validate: delta is NaN")
    for name, v in (("n_samples", n_samples), ("domain_samples", domain_samples)):
        if isinstance(v, bool) or int(v) != v or v < 0:
            raise ValueError(f"validate: {name} must be an integer >= 0, got {v!r}")
    config = rollout_config or RolloutConfig()
    system = vf.system
    mode, T = system.mode, system.horizon
    gen = torch.Generator(device=device)
    gen.manual_seed(derive_seed(seed, 2_000_000))
    # the run's whole progress: what a checkpoint saves and a resumed run starts from
    c = {"phase": "set", "done": 0, "failures": 0, "learned": 0, "recovered": 0, "safe": 0,
         "rec_fail": 0, "seconds": 0.0}
    book = None
    if journal is not None:
        from safety_filter.trust.certificate import encode  # noqa: PLC0415
        from safety_filter.verification.validation_journal import ValidationJournal  # noqa: PLC0415

        book = ValidationJournal(journal, {
            "value_function": encode(dict(vf.fingerprint())), "system": system.spec(),
            "delta": repr(delta), "n_samples": int(n_samples),
            "domain_samples": int(domain_samples), "seed": int(seed), "chunk": int(chunk),
            "rollout": config.to_dict(), "dtype": str(dtype), "device": str(device)})
        c.update(book.restore(gen) or {})
    spent = c["seconds"]

    def checkpoint() -> None:
        if book is not None:
            book.save(gen, {**c, "seconds": spent + time.perf_counter() - t0})

    bar = tqdm(total=int(n_samples), initial=c["done"] if c["phase"] == "set" else int(n_samples),
               desc="validate (recovered set)", disable=not progress, leave=False)
    while c["phase"] == "set" and c["done"] < n_samples:
        m = min(chunk, n_samples - c["done"])
        x, _, _, _ = sample_level_set(vf, m, delta, gen, dtype, device)
        c["failures"] += int(rollout(vf, x, config).failed.sum())
        c["done"] += m
        bar.update(m)
        checkpoint()
    bar.close()
    if c["phase"] == "set":
        c["phase"], c["done"] = "domain", 0
        gen.manual_seed(derive_seed(seed, 2_000_001))
    bar = tqdm(total=int(domain_samples), initial=c["done"], desc="validate (domain)",
               disable=not progress, leave=False)
    while c["done"] < domain_samples:
        m = min(chunk, domain_samples - c["done"])
        x = system.sample_domain(m, generator=gen, dtype=dtype, device=device)
        v = _values(vf, x, T)
        c["learned"] += int((v > 0).sum() if mode == "avoid" else (v <= 0).sum())
        rmask = level_mask(v, delta, mode)
        c["recovered"] += int(rmask.sum())
        failed = rollout(vf, x, config).failed
        c["safe"] += int((~failed).sum())
        c["rec_fail"] += int((failed & rmask).sum())
        c["done"] += m
        bar.update(m)
        checkpoint()
    bar.close()
    n, nd, failures = int(n_samples), int(domain_samples), c["failures"]
    return ValidationReport(
        delta=delta, mode=mode, samples=n, failures=failures,
        failure_rate=failures / n if n else math.nan,
        failure_rate_upper=clopper_pearson_upper(failures, n, alpha) if n else math.nan,
        alpha=alpha, domain_samples=nd,
        learned_fraction=c["learned"] / nd if nd else math.nan,
        recovered_fraction=c["recovered"] / nd if nd else math.nan,
        policy_safe_fraction=c["safe"] / nd if nd else math.nan,
        recovered_failure_fraction_domain=c["rec_fail"] / max(c["recovered"], 1) if nd
        else math.nan,
        seconds=spent + time.perf_counter() - t0,
    )


@dataclass
class RefinedValidationReport:
    """Figures of :func:`validate_refined`: the failure rate inside the refined recovered set."""

    samples: int
    failures: int
    failure_rate: float
    failure_rate_upper: float
    alpha: float
    bin_samples: list[int]
    bin_failures: list[int]
    acceptance: float
    seconds: float

    def to_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        return (f"refined validation: {self.failures} failures in {self.samples} samples of the "
                f"refined recovered set: rate {self.failure_rate:.3g} (upper "
                f"{self.failure_rate_upper:.3g} at {1 - self.alpha:.0%}); failures by bin "
                f"{self.bin_failures}")


def validate_refined(vf, refined, n_samples: int = 1_000_000, seed: int = 0, *,
                     rollout_config: RolloutConfig | None = None, alpha: float = 0.05,
                     chunk: int = 100_000, device: torch.device | str = "cpu",
                     dtype: torch.dtype = torch.float32,
                     progress: bool = True) -> RefinedValidationReport:
    """Failure rate of the policy on ``n_samples`` fresh uniform states of the refined recovered set.

    ``refined`` is a :class:`safety_filter.verification.refined.RefinedResult` for ``vf``; states are drawn by
    rejection from the domain (membership by ``refined.recovered_mask``), rolled out with the
    uniform run's rollout settings unless ``rollout_config`` is given, and counted per bin. The
    Clopper-Pearson upper bound is at confidence ``1 - alpha``.
    """
    from tqdm.auto import tqdm  # noqa: PLC0415

    t0 = time.perf_counter()
    check_value_function(vf)
    if isinstance(n_samples, bool) or int(n_samples) != n_samples or n_samples < 1:
        raise ValueError(f"validate_refined: n_samples must be an integer >= 1, got {n_samples!r}")
    if not any(r.certified for r in refined.bins):
        raise ValueError("validate_refined: no bin converged; the refined recovered set is empty")
    config = rollout_config or RolloutConfig.from_record(refined.uniform.rollout)
    system = vf.system
    region = refined.bin_region()
    nb = len(refined.bins)
    gen = torch.Generator(device=device)
    gen.manual_seed(derive_seed(seed, 2_000_002))
    unbounded = -math.inf if system.mode == "avoid" else math.inf
    bin_samples, bin_failures = [0] * nb, [0] * nb
    done, drawn, accepted = 0, 0, 0
    bar = tqdm(total=int(n_samples), desc="validate (refined set)", disable=not progress,
               leave=False)
    while done < n_samples:
        m = min(chunk, n_samples - done)
        x, _, d, a = sample_level_set(vf, m, unbounded, gen, dtype, device,
                                      region=lambda c: refined.recovered_mask(vf, c))
        drawn, accepted = drawn + d, accepted + a
        failed = rollout(vf, x, config).failed
        b = region.bin_of(x)
        for j in range(nb):
            in_bin = b == j
            bin_samples[j] += int(in_bin.sum())
            bin_failures[j] += int((failed & in_bin).sum())
        done += m
        bar.update(m)
    bar.close()
    n, f = int(n_samples), sum(bin_failures)
    return RefinedValidationReport(
        samples=n, failures=f, failure_rate=f / n,
        failure_rate_upper=clopper_pearson_upper(f, n, alpha), alpha=alpha,
        bin_samples=bin_samples, bin_failures=bin_failures, acceptance=accepted / max(drawn, 1),
        seconds=time.perf_counter() - t0)
