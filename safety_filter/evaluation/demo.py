"""The demo of ``hjr demo``: an agent with and without the safety filter.

Avoid tasks: the agent steers each car straight at its goal (pure pursuit), so on
``Dubins3DAvoid-v0`` it drives into the obstacle and on ``MultiVehicleCollision-v0`` the cars meet
in the centre. The same agent behind :class:`~safety_filter.integrations.wrapper.SafetyFilterWrapper` is
run on
the same seeds; :func:`plot_demo` draws the paths of both (the command line lives in
:mod:`hjr.commands.demo`).

Reach tasks (``RocketLanding-v0``, ``Dubins3DReach-v0``): the agent knows nothing about the goal,
a seeded :class:`RandomAgent` (uniform actions in ``[-1, 1]^m``, i.e. uniform torques for the
rocket) or :class:`ZeroAgent` (action 0: the rocket falls freely, the car drives straight).
:func:`run_reach_episodes` records per episode whether it reached the goal, missed the deadline or
left the domain, whether its start lies in the certified reach set (the only starts from which
the filter's plan promises to reach the goal in time) and how often the filter intervened;
:func:`plot_reach_demo` draws the paths.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from safety_filter.evaluation.episodes import EpisodeStats, run_episodes

__all__ = ["EpisodeStats", "RandomAgent", "ReachEpisodes", "ZeroAgent", "plot_demo",
           "plot_reach_demo", "pursuit_policy", "run_episodes", "run_reach_episodes"]


def pursuit_policy(env: gym.Env, gain: float = 3.0) -> Callable[[np.ndarray], np.ndarray]:
    """Steer every Dubins car of ``env`` at its goal: ``a = clip(gain * heading error, -1, 1)``.

    On Air3D (``hj_envs/Air3D-v0``) the evader steers at its waypoint, which the observation gives
    in the evader's frame (``obs[3:5]``), and ignores the pursuer. On a task with a greedy agent of
    its own (``task.tracking_action``: the cart-pole's LQR set-point tracker, the quadrotor's PD
    flight straight at its goal) that agent is returned."""
    base = env.unwrapped
    system = base.system
    tracker = getattr(base.task, "tracking_action", None)
    if tracker is not None:
        def track(obs: np.ndarray) -> np.ndarray:
            return np.asarray(tracker(obs), dtype=np.float32)

        return track
    if system.name == "air3d":
        def evade(obs: np.ndarray) -> np.ndarray:
            err = math.atan2(float(obs[4]), float(obs[3]))
            return np.array([max(-1.0, min(1.0, gain * err))], dtype=np.float32)

        return evade
    goals = [(gx, gy) for gx, gy, _ in base.task.goals()]
    if system.name in ("dubins3d", "dubins3d-layout"):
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
    """Save a two-panel PNG of ``raw`` and ``filtered`` episode paths (obstacle and goals drawn).

    Air3D paths are drawn in the evader's frame: the pursuer's relative position, the capture
    disk at the origin. On a randomised layout each path's own obstacle (read from its first
    state) is drawn as an outline in the path's colour."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    if system.name in CLASSIC_PLOTS:
        return _plot_classic(system, raw, filtered, goals, out)
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.5), sharey=True)
    single = system.name in ("dubins3d", "air3d", "dubins3d-layout")
    cars = [(0, 1)] if single else [(0, 1), (2, 3), (4, 5)]
    for ax, stats, title in ((axes[0], raw, "greedy agent"), (axes[1], filtered, "with safety filter")):
        if system.name in ("dubins3d", "air3d"):
            ax.add_patch(Circle((0, 0), system.radius, color="tab:red", alpha=0.4))
        for gx, gy, r in goals:
            ax.add_patch(Circle((gx, gy), r, color="tab:green", alpha=0.3))
        layout = system.name == "dubins3d-layout"
        for j, path in enumerate(stats.paths):
            if layout:  # this episode's obstacle
                ax.add_patch(Circle((path[0, 3], path[0, 4]), path[0, 5], fill=False,
                                    color=f"C{j % 10}", alpha=0.6, lw=0.8))
            for k, (ix, iy) in enumerate(cars):
                ax.plot(path[:, ix], path[:, iy], lw=0.8, color=f"C{j % 10 if layout else k}")
        ax.set_title(f"{title}: {stats.failures}/{len(stats.returns)} failures")
        if system.name == "air3d":
            ax.set_xlabel("pursuer x relative to the evader")
        ax.set_aspect("equal")
        ax.set_xlim(system.domain_low[0], system.domain_high[0])
        ax.set_ylim(system.domain_low[1], system.domain_high[1])
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


#: the classics' demo panels: system name -> (x index, y index, x label, y label)
CLASSIC_PLOTS = {"cartpole": (0, 2, "cart position x (m)", "pole angle theta (rad)"),
                 "quadrotor2d": (0, 1, "x (m)", "z (m)")}


def _plot_classic(system, raw: EpisodeStats, filtered: EpisodeStats, goals, out: str) -> None:
    """The cart-pole's paths in the ``(x, theta)`` plane with its failure box, the quadrotor's in
    the room (ground, ceiling, obstacle and goal)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    ix, iy, xlabel, ylabel = CLASSIC_PLOTS[system.name]
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.5), sharey=True)
    for ax, stats, title in ((axes[0], raw, "greedy agent"), (axes[1], filtered, "with safety filter")):
        if system.name == "cartpole":
            ax.add_patch(Rectangle((-system.x_threshold, -system.theta_threshold),
                                   2 * system.x_threshold, 2 * system.theta_threshold,
                                   fill=False, color="tab:red", lw=1.2))
        else:
            ax.add_patch(Circle(system.obstacle, system.obstacle_radius, color="tab:red", alpha=0.4))
            for z in (system.ground, system.ceiling):
                ax.axhline(z, color="tab:red", lw=1.2)
            for gx, gy, r in goals:
                ax.add_patch(Circle((gx, gy), r, color="tab:green", alpha=0.3))
        for j, path in enumerate(stats.paths):
            ax.plot(path[:, ix], path[:, iy], lw=0.8, color=f"C{j % 10}")
        ax.set_title(f"{title}: {stats.failures}/{len(stats.returns)} failures")
        ax.set_xlabel(xlabel)
        ax.set_xlim(system.domain_low[ix], system.domain_high[ix])
        ax.set_ylim(system.domain_low[iy], system.domain_high[iy])
        if system.name == "quadrotor2d":
            ax.set_aspect("equal")
    axes[0].set_ylabel(ylabel)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------- reach tasks
class RandomAgent:
    """Uniform actions in the env's action space (``[-1, 1]^m``: uniform controls in the control
    box), from a generator reseeded by :meth:`reset`, so an episode's action sequence depends on its
    seed alone (the unfiltered and filtered runs of one seed get the same sequence)."""

    name = "random"

    def __init__(self, action_space: gym.spaces.Box, seed: int = 0):
        self.low = np.asarray(action_space.low, dtype=np.float64)
        self.high = np.asarray(action_space.high, dtype=np.float64)
        self.reset(seed)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(int(seed))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.rng.uniform(self.low, self.high).astype(np.float32)


class ZeroAgent:
    """The "do nothing" agent: action 0 on every step (the middle of the control box: zero torque
    for the rocket, which then falls freely; straight ahead for the Dubins car)."""

    name = "zero"

    def __init__(self, action_space: gym.spaces.Box, seed: int = 0):
        self.action = np.zeros(action_space.shape, dtype=np.float32)

    def reset(self, seed: int) -> None:
        pass

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.action.copy()


REACH_AGENTS = {"random": RandomAgent, "zero": ZeroAgent}


@dataclass
class ReachEpisodes:
    """Per-episode records of :func:`run_reach_episodes` (lists of one entry per episode).

    ``landed``: reached the goal in time (``info["success"]``); ``left_domain``: ended off the
    domain; ``missed_deadline``: still outside the goal at the deadline; ``certified``: the start
    lies in the certified reach set; ``interventions``: steps on which the filter replaced the
    agent's action; ``paths``: the observations of each episode.
    """

    landed: list[bool] = field(default_factory=list)
    missed_deadline: list[bool] = field(default_factory=list)
    left_domain: list[bool] = field(default_factory=list)
    certified: list[bool] = field(default_factory=list)
    interventions: list[int] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    paths: list[np.ndarray] = field(default_factory=list)

    @property
    def episodes(self) -> int:
        return len(self.landed)

    def summary(self) -> dict:
        missed = [not x for x in self.landed]
        cert = self.certified
        return {
            "episodes": self.episodes, "landed": sum(self.landed), "missed": sum(missed),
            "missed_deadline": sum(self.missed_deadline), "left_domain": sum(self.left_domain),
            "certified_starts": sum(cert),
            "missed_from_certified": sum(m and c for m, c in zip(missed, cert)),
            "missed_from_other": sum(m and not c for m, c in zip(missed, cert)),
            "interventions": sum(self.interventions),
            "intervention_rate": sum(self.interventions) / max(sum(self.steps), 1)}


def run_reach_episodes(env: gym.Env, agent, episodes: int, seed: int = 0, *,
                       classify: Callable[[np.ndarray], bool],
                       starts: Sequence[np.ndarray] | None = None,
                       max_steps: int = 100_000) -> ReachEpisodes:
    """Run ``episodes`` episodes of ``agent`` in the reach env ``env`` (filtered or not).

    Episode ``k`` resets with ``seed + k`` (and ``agent.reset(seed + k)``), from ``starts[k]`` when
    ``starts`` is given, else from the task's start distribution. ``classify(state)`` says whether
    the start (the env's float64 state after the reset) lies in the certified set.
    """
    base = env.unwrapped
    if getattr(base.task, "deadline_steps", None) is None:
        raise ValueError("run_reach_episodes needs a reach task (one with a deadline)")
    rec = ReachEpisodes()
    for k in range(int(episodes)):
        options = None if starts is None else {"state": np.asarray(starts[k], dtype=np.float64)}
        obs, _ = env.reset(seed=int(seed) + k, options=options)
        agent.reset(int(seed) + k)
        rec.certified.append(bool(classify(base.state)))
        path, info, active, n = [obs], {}, 0, 0
        for _ in range(int(max_steps)):
            obs, _, term, trunc, info = env.step(agent(obs))
            path.append(obs)
            active += int(info.get("filter_active", False))
            n += 1
            if term or trunc:
                break
        else:
            raise RuntimeError(f"episode {k} did not end within max_steps={max_steps}")
        landed = bool(info.get("success", False))
        out = bool(info.get("out_of_bounds", False)) and not landed
        rec.landed.append(landed)
        rec.left_domain.append(out)
        rec.missed_deadline.append(not landed and not out)
        rec.interventions.append(active)
        rec.steps.append(n)
        rec.paths.append(np.array(path))
    return rec


def plot_reach_demo(system, raw: ReachEpisodes, filtered: ReachEpisodes, out: str,
                    labels: tuple[str, str] = ("agent", "agent + safety filter")) -> None:
    """Save a two-panel PNG of the first two state dimensions of ``raw`` and ``filtered`` paths:
    green where the episode reached the goal, red where it missed (solid from certified starts,
    thin from the others); the target set ``{l <= 0}`` (the other dimensions at 0) shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from hj_envs.ops import NumpyOps

    lo, hi = system.domain_low, system.domain_high
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 241), np.linspace(lo[1], hi[1], 241))
    cols = [gx, gy] + [np.zeros_like(gx)] * (system.state_dim - 2)
    target = np.asarray(system.target_columns(cols, NumpyOps), dtype=float)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5), sharey=True)
    names = system.state_names[:2] if hasattr(system, "state_names") else ("x0", "x1")
    for ax, stats, title in ((axes[0], raw, labels[0]), (axes[1], filtered, labels[1])):
        ax.contourf(gx, gy, target, levels=[target.min() - 1, 0.0], colors=["tab:green"],
                    alpha=0.3)
        for path, ok, cert in zip(stats.paths, stats.landed, stats.certified):
            ax.plot(path[:, 0], path[:, 1], lw=1.2 if cert else 0.6,
                    color="tab:green" if ok else "tab:red", alpha=0.9 if cert else 0.5)
            ax.plot(path[0, 0], path[0, 1], ".", ms=3, color="k")
        s = stats.summary()
        ax.set_title(f"{title}: {s['landed']}/{s['episodes']} reached")
        ax.set_aspect("equal")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_xlabel(names[0])
    axes[0].set_ylabel(names[1])
    axes[1].legend(handles=[Line2D([], [], color="tab:green", label="reached"),
                            Line2D([], [], color="tab:red", label="missed"),
                            Line2D([], [], color="gray", lw=1.2, label="certified start"),
                            Line2D([], [], color="gray", lw=0.6, label="other start")],
                   loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)

