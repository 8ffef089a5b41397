"""Sharded verification on Ray (extra ``distributed``: ``pip install 'hj-envs[distributed]'``).

:func:`safety_filter.verification.verify.verify` splits each iteration into shards whose seeds derive from the
run seed (``SeedSequence(seed, spawn_key=(iteration, shard))``); this executor runs those shards as
Ray tasks. Each task receives the value function (from the object store), its
:class:`~safety_filter.verification.verify.ShardTask` and the rollout settings, and returns a
:class:`~safety_filter.verification.verify.ShardOutcome`. The reduction (failure count, extreme failing value)
is the same as the local executor's, so a run gives the same ``delta_hat`` locally and on Ray:

    verify(vf, 1e-3, 1e-16, seed=0, executor="ray")               # connects or starts local Ray
    verify(vf, 1e-3, 1e-16, seed=0, executor=RayExecutor(address="auto"))

Ray is imported only when an executor is created.
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["RayExecutor", "RayUnavailableError"]

INSTALL_HINT = "pip install 'hj-envs[distributed]'"


class RayUnavailableError(ImportError):
    """Ray is not installed."""


def _import_ray():
    try:
        import ray  # noqa: PLC0415
    except ImportError as e:
        raise RayUnavailableError(f"the Ray executor needs ray ({e}); install it with: "
                                  f"{INSTALL_HINT}") from e
    return ray


def _shard_entry(vf, task, config, region, threads):
    import torch  # noqa: PLC0415

    from safety_filter.verification.shards import run_shard  # noqa: PLC0415

    if threads:
        torch.set_num_threads(int(threads))
    return run_shard(vf, task, config, region)


class RayExecutor:
    """Run verification shards as Ray tasks.

    Args:
        address: passed to ``ray.init`` when Ray is not yet initialised (None starts a local
            instance; ``"auto"`` joins a running cluster).
        num_cpus: CPUs of a locally started instance (None: all).
        cpus_per_task: Ray CPU request of each shard task.
        threads_per_task: ``torch.set_num_threads`` inside a task (None: leave as is).
        init_kwargs: further ``ray.init`` arguments.
    """

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None,
                 cpus_per_task: float = 1.0, threads_per_task: int | None = 1,
                 **init_kwargs):
        self.ray = _import_ray()
        self.address, self.num_cpus = address, num_cpus
        self.cpus_per_task, self.threads_per_task = cpus_per_task, threads_per_task
        self.init_kwargs = init_kwargs
        self._remote = None

    def _ensure(self):
        ray = self.ray
        if not ray.is_initialized():
            kw = {"include_dashboard": False, "log_to_driver": False, **self.init_kwargs}
            if self.address is not None:
                kw["address"] = self.address
            if self.num_cpus is not None and self.address is None:
                kw["num_cpus"] = self.num_cpus
            ray.init(**kw)
        if self._remote is None:
            self._remote = ray.remote(num_cpus=self.cpus_per_task)(_shard_entry)
        return ray

    def __call__(self, vf, tasks: Sequence, config, region=None, progress: bool = True,
                 desc: str = "") -> list:
        from tqdm.auto import tqdm  # noqa: PLC0415

        ray = self._ensure()
        vf_ref = ray.put(vf)
        region_ref = ray.put(region)
        pending = [self._remote.remote(vf_ref, t, config, region_ref, self.threads_per_task)
                   for t in tasks]
        out = []
        with tqdm(total=len(pending), desc=desc, disable=not progress, leave=False) as bar:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                out.extend(ray.get(done))
                bar.update(len(done))
        return sorted(out, key=lambda o: o.shard)
