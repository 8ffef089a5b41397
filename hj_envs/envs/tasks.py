"""Tasks: what an RL agent is asked to do on a system, and what counts as failure.

A task is written on columns (see :mod:`hj_envs.ops`) so the single env (floats) and the vector
env (torch ``[N]``) share it. Each paper system has a task that an agent can learn and can fail
unsafely:

* ``Dubins3DGoalTask``: drive past the obstacle to a goal on its far side; the straight (greedy)
  path crosses the obstacle. ``Dubins3DLayoutGoalTask``: the same with a random obstacle (centre
  and radius) every episode.
* ``TargetReachTask``: reach the system's target set before its horizon runs out (Dubins3D reach,
  rocket landing).
* ``MultiVehicleSwapTask``: three cars swap places through the shared centre.
* ``Air3DEvadeTask``: the Air3D evader flies to a waypoint ahead while the pursuer, which starts
  ahead and closing, chases it; the straight path meets the pursuer.
* the classics' tasks, ``CartPoleTrackTask`` and ``Quadrotor2DGoalTask``, live in
  :mod:`hj_envs.envs.classic_tasks`.

Conventions for every task: ``failure`` marks states in the failure set (``info["cost"] = 1``);
``success`` ends an episode with ``success_bonus``; leaving the domain ends it too (a failure for
reach tasks, since the goal can no longer be certified, and just an end for avoid tasks).
For reach tasks, still being outside the target at ``deadline_steps`` is a failure.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from hj_envs.system import Column, ControlAffineSystem

__all__ = ["Air3DEvadeTask", "Dubins3DGoalTask", "Dubins3DLayoutGoalTask", "GoalDiskTask",
           "MultiVehicleSwapTask", "Task", "TargetReachTask"]


class Task:
    """Base task. Subclasses set ``dt``, ``max_episode_steps`` and the column methods."""

    #: integration step of the env (seconds)
    dt: float = 0.05
    #: episode length before truncation
    max_episode_steps: int = 100
    #: reach tasks: the step index by which the target must be reached (else failure), or None
    deadline_steps: int | None = None
    #: reward added on the step that reaches success
    success_bonus: float = 10.0
    #: task-side states beyond the system's (e.g. the evader's world pose in a relative-coordinates
    #: game): the env integrates them with :meth:`step_extra`, the task methods receive them
    #: appended to the system's columns, and the safety filter never sees them
    extra_names: tuple[str, ...] = ()
    #: whether leaving the system's domain ends an episode (a pursuer far away ends nothing)
    ends_on_domain_exit: bool = True

    def __init__(self, system: ControlAffineSystem):
        self.system = system

    # ------------------------------------------------------------------ task-side state
    def initial_extra(self, rng: np.random.Generator, x: np.ndarray) -> np.ndarray:
        """The task-side states ``[len(extra_names)]`` at a reset from the system state ``x``."""
        return np.zeros(0)

    def step_extra(self, s: Sequence[Column], e: Sequence[Column], u: Sequence[Column],
                   dt: float, ops: type) -> list[Column]:
        """The task-side states one env step later, from the system's columns ``s`` and the
        task-side columns ``e`` before the step and the control ``u`` held over it."""
        return []

    def observation(self, s: Sequence[Column], ops: type) -> list[Column]:
        """The observation's columns from the full columns ``s`` (system, then task-side): the
        system state first, always (``obs[:n]`` is what the filter reads), then any task
        features. Default: the system state alone."""
        return list(s[:self.system.state_dim])

    def observation_extra_bounds(self) -> tuple[list[float], list[float]]:
        """Bounds of the observation's task features after the state (none by default)."""
        return [], []

    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """One initial state ``[n]`` (float64), drawn with ``rng``."""
        raise NotImplementedError

    def failure(self, s: Sequence[Column], ops: type) -> Column:
        """Bool column: the state is in the failure set."""
        if self.system.mode == "avoid":
            return self.system.target_columns(s, ops) <= 0.0
        return _negate(self.in_domain(s))

    def success(self, s: Sequence[Column], ops: type) -> Column:
        raise NotImplementedError

    def progress(self, s: Sequence[Column], ops: type) -> Column:
        """A potential whose increase is the per-step reward (e.g. minus the distance to go)."""
        raise NotImplementedError

    def in_domain(self, s: Sequence[Column]) -> Column:
        """Bool column: every exit dimension (:attr:`ControlAffineSystem.exit_dims`, by default
        every non-periodic one) lies within the system's domain bounds."""
        sys = self.system
        inside: Column = True
        for i in sys.exit_dims:
            v = s[i]
            inside = inside & (v >= sys.domain_low[i]) & (v <= sys.domain_high[i])
        return inside

    def goals(self) -> list[tuple[float, float, float]]:
        """Goal disks ``(x, y, r)`` drawn by the renderer."""
        return []

    def params(self) -> dict:
        return {"dt": self.dt, "max_episode_steps": self.max_episode_steps}


def _heading_to(rng: np.random.Generator, spread: float) -> float:
    return float(rng.uniform(-spread, spread))


class GoalDiskTask(Task):
    """Reach a goal disk in the plane of the state's first two components, past the failure set.

    Goal: the disk of radius ``goal_radius`` at ``goal``. Reward: the decrease of the distance to
    the goal divided by ``speed * dt`` (about +1 a step when moving straight at it at
    ``speed``), plus ``success_bonus`` on arrival. Subclasses set the start, ``dt`` and the
    episode length.
    """

    def __init__(self, system: ControlAffineSystem, goal: tuple[float, float],
                 goal_radius: float, speed: float):
        super().__init__(system)
        self.goal, self.goal_radius = (float(goal[0]), float(goal[1])), float(goal_radius)
        if not (self.goal_radius > 0 and speed > 0 and all(math.isfinite(v) for v in self.goal)):
            raise ValueError(f"{type(self).__name__}: need a finite goal, goal_radius > 0 and "
                             "speed > 0")
        self._scale = 1.0 / (speed * self.dt)

    def _dist(self, s, ops):
        return ops.sqrt((s[0] - self.goal[0]) ** 2 + (s[1] - self.goal[1]) ** 2)

    def success(self, s, ops):
        return self._dist(s, ops) <= self.goal_radius

    def progress(self, s, ops):
        return -self._scale * self._dist(s, ops)

    def goals(self):
        return [(*self.goal, self.goal_radius)]

    def params(self):
        return {**super().params(), "goal": list(self.goal), "goal_radius": self.goal_radius}


class Dubins3DGoalTask(GoalDiskTask):
    """Dubins3D avoid: start on the left, reach the goal disk on the right past the obstacle.

    Start: ``px = -0.8``, ``py ~ U(-0.1, 0.1)``, ``theta ~ U(-0.2, 0.2)``. Goal: disk of radius
    ``goal_radius`` at ``(0.8, 0)``. Reward: the decrease of the distance to the goal, divided by
    ``v dt`` (about +1 a step when heading straight at it), plus ``success_bonus`` on arrival.
    """

    dt = 0.05
    max_episode_steps = 120

    def __init__(self, system: ControlAffineSystem, goal: tuple[float, float] = (0.8, 0.0),
                 goal_radius: float = 0.1):
        super().__init__(system, goal, goal_radius, speed=system.velocity)

    def sample_initial_state(self, rng):
        return np.array([-0.8, rng.uniform(-0.1, 0.1), _heading_to(rng, 0.2)])


class Dubins3DLayoutGoalTask(Dubins3DGoalTask):
    """:class:`Dubins3DGoalTask` on :class:`~hj_envs.systems.dubins3d_layout.Dubins3DLayout`: a
    new obstacle every episode.

    Start: the layout ``(ox, oy, radius)`` uniform over the system's layout box (its parameter
    dimensions' domain), then the car as in :class:`Dubins3DGoalTask` (``px = -0.8``,
    ``py ~ U(-0.1, 0.1)``, ``theta ~ U(-0.2, 0.2)``). The layout is part of the state, so the
    agent observes it and the filter reads it; ``reset(options={"layout": {...}})`` fixes it.
    Goal, reward and failure as in :class:`Dubins3DGoalTask` (the failure set is the episode's
    disk).
    """

    def sample_initial_state(self, rng):
        car = super().sample_initial_state(rng)
        sys = self.system
        low = [sys.domain_low[i] for i in sys.param_dims]
        high = [sys.domain_high[i] for i in sys.param_dims]
        return np.concatenate([car, rng.uniform(low, high)])


class TargetReachTask(Task):
    """Reach the system's target ``{l <= 0}`` within its horizon (``deadline_steps = T / dt``).

    Start: uniform over ``start_low``..``start_high`` (a box inside the domain), resampled while the
    state is already in the target. Reward: the decrease of ``l`` scaled by ``reward_scale``, plus
    ``success_bonus`` on arrival. Missing the deadline or leaving the domain is a failure.
    """

    def __init__(self, system: ControlAffineSystem, start_low: Sequence[float],
                 start_high: Sequence[float], dt: float, reward_scale: float = 1.0):
        super().__init__(system)
        if system.mode != "reach":
            raise ValueError("TargetReachTask needs a reach-mode system")
        self.start_low = np.asarray(start_low, dtype=np.float64)
        self.start_high = np.asarray(start_high, dtype=np.float64)
        self.dt = float(dt)
        self.deadline_steps = int(round(system.horizon / self.dt))
        self.max_episode_steps = self.deadline_steps
        self.reward_scale = float(reward_scale)

    def sample_initial_state(self, rng):
        for _ in range(1000):
            x = rng.uniform(self.start_low, self.start_high)
            if self.system.target_columns(x.tolist(), _float_ops()) > 0:
                return x
        raise RuntimeError("TargetReachTask: start box lies inside the target")

    def success(self, s, ops):
        return self.system.target_columns(s, ops) <= 0.0

    def progress(self, s, ops):
        return -self.reward_scale * self.system.target_columns(s, ops)

    def params(self):
        return {**super().params(), "start_low": self.start_low.tolist(),
                "start_high": self.start_high.tolist(), "reward_scale": self.reward_scale}


class MultiVehicleSwapTask(Task):
    """Three cars start on a circle of radius ``ring`` facing the centre; each must reach the
    antipodal point (goal radius ``goal_radius``). The straight paths meet at the centre at the same
    time. Reward: the summed decrease of the distances to go (scaled by ``1 / (v dt)``), plus
    ``success_bonus`` once every car has arrived. Collision of any pair is the failure.
    """

    dt = 0.05
    max_episode_steps = 100

    def __init__(self, system: ControlAffineSystem, ring: float = 0.75, goal_radius: float = 0.15):
        super().__init__(system)
        self.ring, self.goal_radius = float(ring), float(goal_radius)
        self._scale = 1.0 / (system.velocity * self.dt)

    def _angles(self):
        return [2.0 * math.pi * k / 3.0 for k in range(3)]

    def _goal_xy(self):
        return [(-self.ring * math.cos(a), -self.ring * math.sin(a)) for a in self._angles()]

    def sample_initial_state(self, rng):
        angles = [a + rng.uniform(-0.1, 0.1) for a in self._angles()]
        pos = []
        heads = []
        for a in angles:
            pos += [self.ring * math.cos(a), self.ring * math.sin(a)]
            h = a + math.pi + rng.uniform(-0.1, 0.1)
            heads.append((h + math.pi) % (2 * math.pi) - math.pi)
        return np.array(pos + heads)

    def _dists(self, s, ops):
        return [ops.sqrt((s[2 * i] - gx) ** 2 + (s[2 * i + 1] - gy) ** 2)
                for i, (gx, gy) in enumerate(self._goal_xy())]

    def success(self, s, ops):
        d = self._dists(s, ops)
        return (d[0] <= self.goal_radius) & (d[1] <= self.goal_radius) & (d[2] <= self.goal_radius)

    def progress(self, s, ops):
        d = self._dists(s, ops)
        return -self._scale * (d[0] + d[1] + d[2])

    def goals(self):
        return [(gx, gy, self.goal_radius) for gx, gy in self._goal_xy()]

    def params(self):
        return {**super().params(), "ring": self.ring, "goal_radius": self.goal_radius}


class Air3DEvadeTask(Task):
    """Air3D (relative coordinates, :class:`~hj_envs.systems.air3d.Air3D`): reach a waypoint while
    the pursuer chases.

    The system's state is the pursuer's position and heading relative to the evader, which is
    all the filter needs. The task keeps the evader's own world pose ``(X, Y, Theta)`` as
    task-side states (:attr:`Task.extra_names`), integrated with the same control and RK4 step:
    ``X' = v_e cos(Theta)``, ``Y' = v_e sin(Theta)``, ``Theta' = u``. The pursuer's world pose is
    derived from both, ``(X, Y) + R(Theta) (x, y)`` with heading ``Theta + psi``, so the two
    frames agree by construction.

    Start: evader at the origin heading along ``+X``; pursuer ahead and closing,
    ``x ~ U(0.55, 0.95)``, ``y ~ U(-0.3, 0.3)``, ``psi ~ pi + U(-0.5, 0.5)``. Waypoint: a disk of
    radius ``waypoint_radius`` at ``waypoint`` (world frame), straight ahead. Observation: the
    relative state, then the waypoint in the evader's frame ``R(-Theta) (W - (X, Y))``.
    Reward: the decrease of the distance to the waypoint divided by ``v_e dt`` (about +1 a step
    flying straight at it), plus ``success_bonus`` on arrival. Failure: capture,
    ``x^2 + y^2 <= r^2``. Leaving the relative domain (the pursuer more than 1 away) ends
    nothing.
    """

    dt = 0.05
    max_episode_steps = 80
    extra_names = ("X", "Y", "Theta")
    ends_on_domain_exit = False

    def __init__(self, system: ControlAffineSystem, waypoint: tuple[float, float] = (2.0, 0.0),
                 waypoint_radius: float = 0.15):
        super().__init__(system)
        self.waypoint = (float(waypoint[0]), float(waypoint[1]))
        self.waypoint_radius = float(waypoint_radius)
        self._v = float(system.evader_speed)
        self._scale = 1.0 / (self._v * self.dt)

    def sample_initial_state(self, rng):
        psi = math.pi + rng.uniform(-0.5, 0.5)
        psi = (psi + math.pi) % (2 * math.pi) - math.pi
        return np.array([rng.uniform(0.55, 0.95), rng.uniform(-0.3, 0.3), psi])

    def initial_extra(self, rng, x):
        return np.zeros(3)

    def step_extra(self, s, e, u, dt, ops):
        v, w = self._v, u[0]

        def f(th):
            return v * ops.cos(th), v * ops.sin(th)

        # RK4 with the turn rate held: the heading is linear in time over the step
        th0 = e[2]
        k1, k2, k4 = f(th0), f(th0 + 0.5 * dt * w), f(th0 + dt * w)
        return [e[0] + dt / 6.0 * (k1[0] + 4.0 * k2[0] + k4[0]),
                e[1] + dt / 6.0 * (k1[1] + 4.0 * k2[1] + k4[1]), th0 + dt * w]

    def _to_waypoint(self, s):
        return self.waypoint[0] - s[3], self.waypoint[1] - s[4]

    def observation(self, s, ops):
        dx, dy = self._to_waypoint(s)
        c, sn = ops.cos(s[5]), ops.sin(s[5])
        return [s[0], s[1], s[2], c * dx + sn * dy, -sn * dx + c * dy]

    def observation_extra_bounds(self):
        return [-5.0, -5.0], [5.0, 5.0]

    def _dist(self, s, ops):
        dx, dy = self._to_waypoint(s)
        return ops.sqrt(dx * dx + dy * dy)

    def success(self, s, ops):
        return self._dist(s, ops) <= self.waypoint_radius

    def progress(self, s, ops):
        return -self._scale * self._dist(s, ops)

    def params(self):
        return {**super().params(), "waypoint": list(self.waypoint),
                "waypoint_radius": self.waypoint_radius}


def _negate(mask: Column) -> Column:
    return (not mask) if isinstance(mask, (bool, np.bool_)) else ~mask


def _float_ops():
    from hj_envs.ops import FloatOps

    return FloatOps
