"""Algorithm 1 of Lin & Bansal and its cheaper pilot-and-confirm form, on shards.

Both methods test a monotone sequence of levels (avoid: rising from ``-inf``; reach: falling from
``+inf``, every inequality mirrored). A *test* draws fresh i.i.d. states of the level set
``{V(x, T) > L}`` (or of its band, :func:`safety_filter.verification.sampling.set_mask`), rolls them out and
raises ``L`` to the largest learned value among the failures.

``run_paper``: the published algorithm. Every iteration draws the full ``N``; the first one with at
most ``k`` failures ends the run with ``delta_hat = L``. Each iteration could end the run, so the
union bound is over all ``M`` of them.

``run_pilot``: the same sequence of levels located with small *pilot* tests, which never end the
run and are never used as evidence (they only propose levels), then one full *confirming* test on
fresh samples (:func:`safety_filter.verification.scenario.confirm_plan`): its scenario solution ``g`` (the
level
if it saw at most ``k`` failures, else its ``(k+1)``-th largest failing value) is accepted as
``delta_hat`` when at most ``c_max`` of its samples lie between the level and ``g``. A confirming
test that is not accepted raises the level to its largest failing value and the pilots resume.
Only confirming tests can end the run, and each is counted in the union bound over ``M``.

Robust runs (``k > 0``, sampling and discarding). Raising ``L`` to the *largest* failing value
throws away the ``k`` failures the final test may keep: the run ends where a test is clean, as
with ``k = 0``. Instead a test of ``n`` samples proposes the level that leaves
``j = floor(k n / (2 N))`` of its failures above it (:func:`proposal_rank`; the ``(j + 1)``-th
most extreme failing value), so that a full test of ``N`` fresh samples there expects about
``k / 2`` failures, well inside the ``k`` it may keep (the fluctuation of a count near ``k / 2`` is
about ``sqrt(k / 2)``). A pilot with at most ``j`` failures counts as clean; focused pilots, which
look for a clean band at the top of the set, are skipped when ``j > 0``. The proposals are only
proposals: every test that can end the run draws fresh samples at a level fixed before it, so the
union bound over ``M`` is unchanged. With ``k = 0``, ``j = 0`` and both methods are as published.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

from safety_filter.verification.sampling import MIN_ACCEPTANCE, EmptyLevelSetError
from safety_filter.verification.scenario import ConfirmPlan
from safety_filter.verification.shards import shard_tasks

__all__ = ["AlgorithmOutcome", "TestContext", "proposal_rank", "run_paper", "run_pilot"]

#: spawn-key tag of the pilot method's tests (the paper method's keys are ``(iteration, shard)``)
PILOT_KEY = 100


@dataclass
class TestContext:
    """What every test of one run shares."""

    vf: object
    run_exec: object
    config: object
    seed: int
    shard_size: int
    dtype: object
    device: object
    region: object = None
    min_acceptance: float = MIN_ACCEPTANCE
    progress: bool = False
    width: float | None = None
    key_prefix: tuple[int, ...] = ()
    label: str = "verify"


@dataclass
class AlgorithmOutcome:
    level: float
    status: str
    converged: bool
    final_failures: int | None
    history: list[dict]
    last_tested: tuple[float, int, int] | None  # (level, failures, samples) of the last full test
    confirm: dict | None = None
    extra: dict = field(default_factory=dict)


def _avoid(ctx: TestContext) -> bool:
    return ctx.vf.system.mode == "avoid"


def _test(ctx: TestContext, index: int, n: int, level: float, key: tuple[int, ...], kind: str,
          extremes: int = 0, edges: int = 0, width: float | None = None):
    t0 = time.perf_counter()
    tasks = shard_tasks(n, int(ctx.shard_size), index, level, ctx.seed, ctx.dtype, ctx.device,
                        ctx.min_acceptance, key=ctx.key_prefix + key,
                        width=ctx.width if width is None else width,
                        extremes=extremes, edges=edges)
    outs = ctx.run_exec(ctx.vf, tasks, ctx.config, ctx.region, ctx.progress,
                        f"{ctx.label} {kind} {index}")
    outs = sorted(outs, key=lambda o: o.shard)
    failures = sum(o.failures for o in outs)
    cands = sum(o.candidates for o in outs)
    acc = sum(o.accepted_candidates for o in outs)
    rec = {"iteration": index, "level": level, "samples": n, "failures": failures,
           "next_delta": None, "candidates": cands,
           "acceptance_rate": acc / cands if cands else 0.0,
           "state_steps": sum(o.state_steps for o in outs),
           "seconds": time.perf_counter() - t0}
    return rec, outs


def _empty_record(index: int, level: float, t0: float) -> dict:
    return {"iteration": index, "level": level, "samples": 0, "failures": 0, "next_delta": None,
            "candidates": None, "acceptance_rate": 0.0, "state_steps": 0,
            "seconds": time.perf_counter() - t0}


def _extreme(ctx: TestContext, outs, rank: int = 0) -> float:
    """The ``(rank + 1)``-th most extreme failing value of a test (avoid: largest); the test must
    have kept at least ``rank + 1`` failing values per shard (``extremes``) when ``rank > 0``."""
    if rank == 0:
        ext = [o.extreme_failing_value for o in outs if o.extreme_failing_value is not None]
        return max(ext) if _avoid(ctx) else min(ext)
    return _merged([o.failing_values for o in outs], rank + 1, largest=_avoid(ctx))[rank]


def proposal_rank(k: int, n: int, n_final: int) -> int:
    """``j = floor(k n / (2 N))``: failures a test of ``n`` samples leaves above the level it
    proposes, so that ``N = n_final`` fresh samples there expect about ``k / 2`` (module
    docstring). 0 when ``k = 0``: the published rule, the largest failing value."""
    if k < 0 or n < 0 or n_final < 1:
        raise ValueError(f"proposal_rank: need k, n >= 0 and n_final >= 1, got {k}, {n}, {n_final}")
    return (int(k) * int(n)) // (2 * int(n_final))


def _report(ctx: TestContext, kind: str, rec: dict) -> None:
    if ctx.progress:
        from tqdm.auto import tqdm  # noqa: PLC0415

        tqdm.write(f"[{ctx.label}] {kind} {rec['iteration']}: level {rec['level']:.6g}, "
                   f"{rec['failures']} failures in {rec['samples']} samples, acceptance "
                   f"{rec['acceptance_rate']:.3f}, {rec['seconds']:.1f} s")


def start_level(mode: str) -> float:
    return -math.inf if mode == "avoid" else math.inf


def run_paper(ctx: TestContext, n: int, k: int, max_iterations: int,
              level: float | None = None) -> AlgorithmOutcome:
    """Algorithm 1 as published (module docstring); ``level`` defaults to ``-inf`` / ``+inf``."""
    level = start_level(ctx.vf.system.mode) if level is None else float(level)
    history: list[dict] = []
    status, converged, final_failures, last = "not_converged", False, None, None
    j = proposal_rank(k, n, n)
    for i in range(int(max_iterations)):
        t0 = time.perf_counter()
        try:
            rec, outs = _test(ctx, i, n, level, (i,), "iteration", extremes=j + 1 if j else 0)
        except EmptyLevelSetError:
            status = "empty"
            history.append(_empty_record(i, level, t0))
            break
        history.append(rec)
        _report(ctx, "iteration", rec)
        last = (level, rec["failures"], n)
        if rec["failures"] <= k:
            status, converged, final_failures = "converged", True, rec["failures"]
            break
        level = _extreme(ctx, outs, j)
        rec["next_delta"] = level
    return AlgorithmOutcome(level, status, converged, final_failures, history, last)


def _merged(values_lists, count: int, largest: bool) -> list[float]:
    vals = [v for vs in values_lists if vs for v in vs]
    return sorted(vals, reverse=largest)[:count]


def _focus_width(ctx: TestContext, rec: dict, outs, level: float, focus: float) -> float | None:
    """Width of the band above ``level`` holding about ``focus`` of the level set, from a clean
    uniform pilot's values (None: too thin a band to sample, or no values)."""
    rate = rec["acceptance_rate"]
    share = max(float(focus), 4.0 * ctx.min_acceptance / rate) if rate > 0 else 1.0
    if share >= 0.5:
        return None
    avoid = _avoid(ctx)
    vals = _merged([o.edge_values for o in outs], rec["samples"], largest=not avoid)
    j = int(math.ceil(share * rec["samples"]))
    if j < 1 or j >= len(vals):
        return None
    w = abs(vals[j - 1] - level) if math.isfinite(level) else None
    return w if w and math.isfinite(w) and w > 0 else None


def run_pilot(ctx: TestContext, plan: ConfirmPlan, pilot_samples: int, max_pilots: int,
              level: float | None = None, focus: float = 0.005) -> AlgorithmOutcome:
    """The pilot-and-confirm method (module docstring) with ``plan.tests`` confirming tests.

    Pilots come in two kinds, both mere proposals: *uniform* pilots on the level set, until one
    is clean, then *focused* pilots on the band just above the level that holds about ``focus``
    of the level set (where the largest failing values lie), until one is clean: ``n`` focused
    samples resolve failing values as finely as ``n / focus`` uniform ones; when a focused pilot's
    largest failing value lies in the top half of its band (the failures extend above it), the
    next band is twice as wide (at most 16 times the first). A focused pilot draws
    ``ceil(pilot_samples / 4)`` states (their trajectories start near the boundary and run
    longest). ``focus = 0``: no focused pilots.
    """
    avoid = _avoid(ctx)
    level = start_level(ctx.vf.system.mode) if level is None else float(level)
    k, c_max = plan.robust_k, plan.max_between
    n_p = int(pilot_samples)
    j_p, j_c = proposal_rank(k, n_p, plan.n), proposal_rank(k, plan.n, plan.n)
    if j_p > 0:
        focus = 0.0  # the pilots tolerate failures: no search for a clean band at the top
    history: list[dict] = []
    status, converged, final_failures, last, confirm = "not_converged", False, None, None, None
    index, confirms = 0, 0

    def pilot(kind: str, width: float | None, edges: int = 0):
        nonlocal index, level
        n = n_p if width is None else max(1, math.ceil(n_p / 4))
        rec, outs = _test(ctx, index, n, level, (PILOT_KEY, index), kind, edges=edges,
                          width=width, extremes=j_p + 1 if j_p else 0)
        rec["test"] = kind
        if width is not None:
            rec["width"] = width
        history.append(rec)
        _report(ctx, kind, rec)
        index += 1
        if rec["failures"] > j_p:
            level = _extreme(ctx, outs, j_p)
            rec["next_delta"] = level
        return rec, outs

    while confirms < plan.tests:
        t0, kind = time.perf_counter(), "pilot"
        try:
            rec, outs = None, None
            for _ in range(int(max_pilots)):  # uniform pilots: propose a level, never evidence
                t0 = time.perf_counter()
                rec, outs = pilot("pilot", None, edges=n_p if focus > 0 else 0)
                if rec["failures"] <= j_p:
                    break
            width = (_focus_width(ctx, rec, outs, level, focus)
                     if focus > 0 and rec is not None and rec["failures"] == 0 else None)
            if width is not None:
                widest = 16.0 * width
                for _ in range(int(max_pilots)):  # focused pilots on the band above the level
                    t0, kind = time.perf_counter(), "focus"
                    below = level
                    frec, _ = pilot("focus", width)
                    if frec["failures"] == 0:
                        break
                    if abs(level - below) > 0.5 * width:  # failures reach the band's top half:
                        width = min(2.0 * width, widest)  # they extend above it, widen the band
            t0, kind = time.perf_counter(), "confirm"
            rec, outs = _test(ctx, index, plan.n, level, (PILOT_KEY, index), "confirm",
                              extremes=k + 1, edges=c_max + 1)
        except EmptyLevelSetError:
            status = "empty"
            rec = _empty_record(index, level, t0)
            rec["test"] = kind
            history.append(rec)
            break
        index += 1
        confirms += 1
        f = rec["failures"]
        if f <= k:
            g, between = level, 0
        else:
            top = _merged([o.failing_values for o in outs], k + 1, largest=avoid)
            g = top[k]
            edge = _merged([o.edge_values for o in outs], c_max + 1, largest=not avoid)
            between = sum(1 for e in edge if (e <= g if avoid else e >= g))
        accepted = between <= c_max
        rec.update(test="confirm", scenario_level=g, between=between, max_between=c_max,
                   accepted=accepted)
        history.append(rec)
        _report(ctx, "confirm", rec)
        last = (level, f, plan.n)
        confirm = {"level": level, "samples": plan.n, "failures": f, "scenario_level": g,
                   "between": between, "accepted": accepted, "test": rec["iteration"]}
        if accepted:
            status, converged, final_failures, level = "converged", True, f, g
            break
        level = _extreme(ctx, outs, j_c)
        rec["next_delta"] = level
    out = AlgorithmOutcome(level, status, converged, final_failures, history, last, confirm)
    out.extra = {"confirms": confirms,
                 "pilots": sum(1 for h in history if h.get("test") in ("pilot", "focus")),
                 "focused_pilots": sum(1 for h in history if h.get("test") == "focus"),
                 "focus": float(focus)}
    return out
