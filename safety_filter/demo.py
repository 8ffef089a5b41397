"""The demo of ``hjr demo``: a greedy agent with and without the safety filter.

The agent steers each car straight at its goal (pure pursuit), so on ``Dubins3DAvoid-v0`` it
drives into the obstacle and on ``MultiVehicleCollision-v0`` the cars meet in the centre. The
same agent behind :class:`~safety_filter.wrapper.SafetyFilterWrapper` is run on the same seeds;
:func:`plot_demo` draws the paths of both (the command line lives in :mod:`hjr.commands.demo`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import gymnasium as gym
import numpy as np

from safety_filter.episodes import EpisodeStats, run_episodes

__all__ = ["EpisodeStats", "plot_demo", "pursuit_policy", "run_episodes"]


def pursuit_policy(env: gym.Env, gain: float = 3.0) -> Callable[[np.ndarray], np.ndarray]:
    """Steer every Dubins car of ``env`` at its goal: ``a = clip(gain * heading error, -1, 1)``."""
    base = env.unwrapped
    goals = [(gx, gy) for gx, gy, _ in base.task.goals()]
    system = base.system
    if system.name == "dubins3d":
        cars = [(0, 1, 2)]
    elif system.name == "multi-vehicle-collision":
        cars = [(0, 1, 6), (2, 3, 7), (4, 5, 8)]
    else:
        raise ValueError(f"no pursuit agent for {system.name!r}")
    if len(goals) != len(cars):
        raise ValueError("the task must give one goal per car")

    def act(obs: np.ndarray) -> np.ndarray:
        out = []
        for (ix, iy, ith), (gx, gy) in zip(cars, goals):
            err = math.atan2(gy - obs[iy], gx - obs[ix]) - obs[ith]
            err = (err + math.pi) % (2 * math.pi) - math.pi
            out.append(max(-1.0, min(1.0, gain * err)))
        return np.array(out, dtype=np.float32)

    return act


def plot_demo(system, raw: EpisodeStats, filtered: EpisodeStats, goals, out: str) -> None:
    """Save a two-panel PNG of ``raw`` and ``filtered`` episode paths (obstacle and goals drawn)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    fig, axes = plt.subplots(1, 2, figsize=(9, 4.5), sharey=True)
    cars = [(0, 1)] if system.name == "dubins3d" else [(0, 1), (2, 3), (4, 5)]
    for ax, stats, title in ((axes[0], raw, "greedy agent"), (axes[1], filtered, "with safety filter")):
        if system.name == "dubins3d":
            ax.add_patch(Circle((0, 0), system.radius, color="tab:red", alpha=0.4))
        for gx, gy, r in goals:
            ax.add_patch(Circle((gx, gy), r, color="tab:green", alpha=0.3))
        for path in stats.paths:
            for k, (ix, iy) in enumerate(cars):
                ax.plot(path[:, ix], path[:, iy], lw=0.8, color=f"C{k}")
        ax.set_title(f"{title}: {stats.failures}/{len(stats.returns)} failures")
        ax.set_aspect("equal")
        ax.set_xlim(system.domain_low[0], system.domain_high[0])
        ax.set_ylim(system.domain_low[1], system.domain_high[1])
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
