"""Shards: the unit of work of verification, deterministic in their own seeds.

A test of Algorithm 1 (an iteration, a pilot or a confirming test) draws ``N`` states; they are
split into fixed shards of ``shard_size`` states. Shard ``j`` of test ``i`` draws its own states
with a generator seeded from ``SeedSequence(seed, spawn_key=key(i, j))``, rejection-samples, rolls
out and reports its failure count, its most extreme failing values and (for confirming tests)
the values nearest the tested level. Results depend only on the seed, the sizes and the levels,
never on where or in which order the shards run.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch

from safety_filter.verification.rollout import RolloutConfig, rollout
from safety_filter.verification.sampling import MIN_ACCEPTANCE, derive_seed, sample_level_set

__all__ = ["ShardOutcome", "ShardTask", "run_shard", "shard_tasks"]


@dataclass(frozen=True)
class ShardTask:
    """One shard of one test: draw ``n`` states from the level set (or its band of ``width``)
    and roll them out. ``extremes`` and ``edges`` ask for the ``extremes`` most extreme failing
    values and the ``edges`` values nearest the level (0: not needed)."""

    iteration: int
    shard: int
    n: int
    level: float
    seed: int
    dtype: str = "float32"
    device: str = "cpu"
    min_acceptance: float = MIN_ACCEPTANCE
    width: float | None = None
    extremes: int = 0
    edges: int = 0


@dataclass
class ShardOutcome:
    """What a shard reports: counts and the extreme learned value among its failures.

    ``failing_values``: the most extreme failing values (avoid: largest first; reach: smallest
    first), at most ``task.extremes`` of them; ``edge_values``: the ``task.edges`` values nearest
    the tested level (avoid: smallest first; reach: largest first). Both None when not asked for.
    """

    iteration: int
    shard: int
    n: int
    failures: int
    extreme_failing_value: float | None
    candidates: int
    accepted_candidates: int
    state_steps: int
    seconds: float
    failing_values: list[float] | None = None
    edge_values: list[float] | None = None


def _top(values: torch.Tensor, count: int, largest: bool) -> list[float]:
    if count <= 0 or values.numel() == 0:
        return []
    k = min(int(count), values.numel())
    return [float(v) for v in torch.topk(values.double(), k, largest=largest).values]


def run_shard(vf, task: ShardTask, config: RolloutConfig,
              region: Callable[[torch.Tensor], torch.Tensor] | None = None) -> ShardOutcome:
    """Execute one :class:`ShardTask` (deterministic in ``task.seed``)."""
    t0 = time.perf_counter()
    dtype = getattr(torch, task.dtype)
    gen = torch.Generator(device=task.device)
    gen.manual_seed(task.seed)
    x, v, drawn, acc = sample_level_set(vf, task.n, task.level, gen, dtype, task.device, region,
                                        min_acceptance=task.min_acceptance, width=task.width)
    res = rollout(vf, x, config)
    fv = v[res.failed]
    avoid = vf.system.mode == "avoid"
    if fv.numel() == 0:
        extreme = None
    else:
        extreme = float(fv.max()) if avoid else float(fv.min())
    return ShardOutcome(
        iteration=task.iteration, shard=task.shard, n=task.n, failures=int(res.failed.sum()),
        extreme_failing_value=extreme, candidates=drawn, accepted_candidates=acc,
        state_steps=res.state_steps, seconds=time.perf_counter() - t0,
        failing_values=_top(fv, task.extremes, largest=avoid) if task.extremes else None,
        edge_values=_top(v, task.edges, largest=not avoid) if task.edges else None)


def shard_tasks(n: int, shard_size: int, iteration: int, level: float, seed: int,
                dtype: torch.dtype, device, min_acceptance: float = MIN_ACCEPTANCE, *,
                key: tuple[int, ...] | None = None, width: float | None = None,
                extremes: int = 0, edges: int = 0) -> list[ShardTask]:
    """Split ``n`` samples into shards of ``shard_size`` (the last one smaller).

    Shard ``j`` is seeded from ``(seed, *key, j)``; ``key`` defaults to ``(iteration,)``, the
    paper method's seeds.
    """
    sizes = [shard_size] * (n // shard_size) + ([n % shard_size] if n % shard_size else [])
    dname = str(dtype).replace("torch.", "")
    key = (int(iteration),) if key is None else tuple(int(k) for k in key)
    w = None if width is None else float(width)
    if w is not None and not (math.isfinite(w) and w > 0):
        raise ValueError(f"band width must be finite and > 0, got {width!r}")
    return [ShardTask(iteration, j, s, float(level), derive_seed(seed, *key, j), dname,
                      str(device), float(min_acceptance), w, int(extremes), int(edges))
            for j, s in enumerate(sizes)]
