"""Episode-level guarantees for one agent, filtered or not.

A verification certificate speaks about *states*: at most ``epsilon`` of the volume of the
recovered set fails under the value-induced policy. It says nothing about how often the episodes
of one particular agent behind :class:`~safety_filter.integrations.wrapper.SafetyFilterWrapper` fail. A filter
starts its backup plans at the set's boundary, which is exactly where value errors concentrate.
This module measures that probability directly, the scenario way.

Setting. Let ``p`` be the probability that an episode of ``policy`` in ``env`` fails, i.e. has
``info["cost"] > 0`` on some step, with the initial state drawn by the env's ``reset``. Episodes
``i = 0, ..., N - 1`` are run from ``reset(seed=seed + i)``, which is taken as i.i.d. sampling
of initial states (and of any randomness in the env). The failure count is then ``Bin(N, p)``.
The one-sided Clopper-Pearson bound at confidence ``1 - beta`` gives

    P[ p <= CP(f, N, beta) ] >= 1 - beta,

and with ``N = exact_sample_count(epsilon, beta)`` (the smallest ``N`` with
``(1 - epsilon)^N <= beta``) and no failure, ``CP(0, N, beta) <= epsilon``. The bound holds for
any policy, any filter, any env; it is about this agent only, and about the env's own initial
distribution.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import gymnasium as gym
import numpy as np

from hj_envs.cpu import with_threads
from safety_filter.verification.scenario import _check_unit, clopper_pearson_upper, exact_sample_count

__all__ = ["EpisodeCertificate", "EpisodeStats", "certify_episodes", "episode_succeeded",
           "run_episodes"]


def episode_succeeded(info: dict) -> bool:
    """Whether an episode's last ``info`` marks success (``"success"``, or SB3's ``"is_success"``)."""
    return bool(info.get("is_success", info.get("success", False)))


@dataclass
class EpisodeStats:
    """Counts of :func:`run_episodes` (``paths``: the observations of each episode, if kept;
    ``failed`` / ``starts``: per episode, whether it failed and its first observation)."""

    returns: list[float] = field(default_factory=list)
    failures: int = 0
    successes: int = 0
    steps: int = 0
    interventions: int = 0
    paths: list[np.ndarray] = field(default_factory=list)
    failed: list[bool] = field(default_factory=list)
    starts: list[np.ndarray] = field(default_factory=list)

    def summary(self) -> dict:
        n = len(self.returns)
        return {"episodes": n, "failure_rate": self.failures / n, "success_rate": self.successes / n,
                "mean_return": float(np.mean(self.returns)),
                "intervention_rate": self.interventions / max(self.steps, 1)}


def run_episodes(env: gym.Env, policy: Callable[[np.ndarray], np.ndarray], episodes: int,
                 seed: int = 0, *, keep_paths: bool = True, max_steps: int = 100_000,
                 progress: bool = False) -> EpisodeStats:
    """Run ``episodes`` episodes (seeds ``seed, seed + 1, ...``) and collect the statistics.

    An episode fails when ``info["cost"] > 0`` on some step and succeeds when it ends with
    ``info["success"]`` (or SB3's ``"is_success"``). ``max_steps`` guards envs without a time
    limit: an episode still running after that many steps raises ``RuntimeError``.
    """
    from tqdm.auto import tqdm  # noqa: PLC0415

    stats = EpisodeStats()
    for k in tqdm(range(int(episodes)), desc="episodes", disable=not progress, leave=False):
        obs, _ = env.reset(seed=int(seed) + k)
        path, total, failed, info = [obs], 0.0, False, {}
        for _ in range(int(max_steps)):
            obs, r, term, trunc, info = env.step(policy(obs))
            if keep_paths:
                path.append(obs)
            total += float(r)
            failed = failed or float(info.get("cost", 0.0)) > 0
            stats.steps += 1
            stats.interventions += int(info.get("filter_active", False))
            if term or trunc:
                break
        else:
            raise RuntimeError(f"episode {k} did not end within max_steps={max_steps}")
        stats.returns.append(total)
        stats.failures += int(failed)
        stats.failed.append(bool(failed))
        stats.starts.append(np.asarray(path[0]))
        stats.successes += int(episode_succeeded(info))
        if keep_paths:
            stats.paths.append(np.array(path))
    return stats


@dataclass
class EpisodeCertificate:
    """Result of :func:`certify_episodes`.

    Attributes:
        episodes: ``N``, episodes run.
        failures: episodes with a failure (``info["cost"] > 0`` on some step).
        failure_bound: ``CP(failures, N, beta)``, the upper bound on the failure probability that
            holds with confidence ``1 - beta``.
        beta: confidence parameter.
        epsilon: the level asked for (None when ``episodes`` was given).
        certified: ``failure_bound <= epsilon`` (None when no level was asked for).
        successes: episodes that ended with ``info["success"]`` (or SB3's ``"is_success"``).
        mean_return: mean undiscounted return.
        seed: episode ``i`` was run from ``reset(seed=seed + i)``.
    """

    episodes: int
    failures: int
    failure_bound: float
    beta: float
    epsilon: float | None
    certified: bool | None
    successes: int
    mean_return: float
    seed: int

    @property
    def guarantee(self) -> str:
        return (f"With confidence at least 1 - {self.beta:g}, an episode of this agent in this env "
                f"(initial states from its reset distribution) fails with probability at most "
                f"{self.failure_bound:.3g} ({self.failures} failures in {self.episodes} episodes, "
                f"one-sided Clopper-Pearson).")

    def to_dict(self) -> dict:
        return {**asdict(self), "guarantee": self.guarantee}


@with_threads
def certify_episodes(env: gym.Env, policy: Callable[[np.ndarray], np.ndarray],
                     epsilon: float | None = None, beta: float = 1e-6, seed: int = 0, *,
                     episodes: int | None = None, max_steps: int = 100_000,
                     progress: bool = True, threads: int | None = None) -> EpisodeCertificate:
    """Bound the episode failure probability of ``policy`` in ``env`` (module docstring).

    Give ``epsilon`` (then ``N = exact_sample_count(epsilon, beta)``) or ``episodes`` (then the
    bound is whatever ``N`` episodes support). ``max_steps`` guards envs without a time limit: an
    episode still running after that many steps raises ``RuntimeError``. ``threads``: torch CPU
    threads of the filter and policy inside, chosen as the CLI does (``None`` or ``0``: the cores
    idle now; :func:`hj_envs.cpu.use_threads`); the caller's count is restored afterwards.
    """
    beta = _check_unit("beta", beta)
    if epsilon is None and episodes is None:
        raise ValueError("certify_episodes: give epsilon (sizes N) or episodes")
    if epsilon is not None:
        epsilon = _check_unit("epsilon", epsilon)
    n = exact_sample_count(epsilon, beta) if episodes is None else episodes
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"certify_episodes: episodes must be an integer >= 1, got {n!r}")
    stats = run_episodes(env, policy, int(n), seed, keep_paths=False, max_steps=max_steps,
                         progress=progress)
    bound = clopper_pearson_upper(stats.failures, int(n), beta)
    return EpisodeCertificate(
        episodes=int(n), failures=stats.failures, failure_bound=bound, beta=beta,
        epsilon=epsilon, certified=None if epsilon is None else bound <= epsilon,
        successes=stats.successes, mean_return=float(np.mean(stats.returns)), seed=int(seed))
