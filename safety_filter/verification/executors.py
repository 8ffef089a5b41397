"""Executors: who runs a test's shards. ``(vf, tasks, config, region, progress, desc) -> outcomes``.

The local executor runs them one after the other in this process; the Ray executor
(:mod:`safety_filter.verification.distributed`) runs them as Ray tasks. Any callable with that signature fits.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from safety_filter.verification.rollout import RolloutConfig
from safety_filter.verification.shards import ShardOutcome, ShardTask, run_shard

__all__ = ["Executor", "local_executor", "resolve_executor"]

Executor = Callable[..., list]


def local_executor(vf, tasks: Sequence[ShardTask], config: RolloutConfig, region=None,
                   progress: bool = True, desc: str = "") -> list[ShardOutcome]:
    """Run shards one after the other in this process (with a tqdm bar)."""
    from tqdm.auto import tqdm  # noqa: PLC0415

    return [run_shard(vf, t, config, region)
            for t in tqdm(tasks, desc=desc, disable=not progress, leave=False)]


def resolve_executor(executor) -> tuple[Executor, str]:
    """``"local"`` / None, ``"ray"`` or a callable -> ``(callable, name)``."""
    if executor is None or executor == "local":
        return local_executor, "local"
    if executor == "ray":
        from safety_filter.verification.distributed import RayExecutor  # noqa: PLC0415

        return RayExecutor(), "ray"
    if callable(executor):
        return executor, getattr(executor, "name", type(executor).__name__)
    raise ValueError(f"executor must be 'local', 'ray' or a callable, got {executor!r}")
