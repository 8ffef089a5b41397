"""Tasks of the two classics of safe control (conventions: :mod:`hj_envs.envs.tasks`):

* ``CartPoleTrackTask``: the cart tracks a set-point that sweeps close to the track's ends, faster
  than the pole allows; a tracking controller tips the pole or runs off the track.
* ``Quadrotor2DGoalTask``: the planar quadrotor flies across the room to a goal behind the
  obstacle; the straight (greedy) path meets the obstacle.

Each has a greedy agent, ``tracking_action(obs)``, that works on one observation and on a batch.
"""

from __future__ import annotations

import math

import numpy as np

from hj_envs.envs.actions import control_to_action
from hj_envs.envs.tasks import GoalDiskTask, Task
from hj_envs.system import ControlAffineSystem
from hj_envs.systems.cartpole import LQR_GAIN

__all__ = ["CartPoleTrackTask", "Quadrotor2DGoalTask"]


class CartPoleTrackTask(Task):
    """Cart-pole (:class:`~hj_envs.systems.cartpole.CartPole`): keep the pole up while the cart
    tracks a set-point that sweeps towards the ends of the track.

    The set-point is ``x_ref = amplitude * sin(phase)`` with ``phase' = 2 pi / period``; the
    phase is a task-side state (:attr:`Task.extra_names`), and so is ``score``, the reward
    collected so far (the progress potential is ``score`` plus the current step's reward, so
    that its increase over a step is the reward of the state the step reaches). The defaults
    (``amplitude = 2.2`` m, 0.2 m from the track's end; ``period = 5`` s) ask for a peak cart
    acceleration of ``amplitude (2 pi / period)^2 = 3.5`` m/s^2, more than the ``g tan(12 deg) =
    2.1`` m/s^2 the pole sustains within its limit, so a controller that tracks greedily
    (:meth:`tracking_action`) tips the pole over at the first turn (in 100 of 100 seeded
    episodes, after about 2.2 s), while at ``amplitude = 1``, ``period = 8`` it keeps the pole
    up for whole episodes.
    Start: every state component uniform in ``[-0.05, 0.05]`` (Gymnasium's CartPole reset),
    the set-point at 0 sweeping right or left with equal probability (phase 0 or pi).
    Observation: the state ``(x, x_dot, theta, theta_dot)``, then the set-point ``x_ref`` and
    its velocity ``x_ref_dot``. Reward: ``1 - min(|x - x_ref| / tracking_scale, 1)`` per step
    (in ``[0, 1]``; 1 on the set-point), like CartPole-v1's +1 per step weighted by the
    tracking error; no success. Failure: Gymnasium's termination, ``|x| >= 2.4`` or ``|theta|
    >= 12 deg`` (the system's ``l(x) <= 0``). Episodes last Gymnasium's 500 steps of 0.02 s.
    """

    dt = 0.02
    max_episode_steps = 500
    success_bonus = 0.0
    extra_names = ("phase", "score")

    #: state feedback of :meth:`tracking_action` (N per m, m/s, rad, rad/s): the LQR gain of the
    #: default cart-pole linearised upright, ``Q = diag(10, 1, 100, 1)``, ``R = 0.1``
    #: (``scipy.linalg.solve_continuous_are``); closed-loop poles -6.40 +- 3.25i, -1.34 +- 0.99i
    TRACKING_GAIN = LQR_GAIN

    def __init__(self, system: ControlAffineSystem, amplitude: float = 2.2, period: float = 5.0,
                 tracking_scale: float = 1.0):
        super().__init__(system)
        if not (amplitude > 0 and period > 0 and tracking_scale > 0):
            raise ValueError("CartPoleTrackTask: need amplitude, period, tracking_scale > 0")
        self.amplitude, self.period = float(amplitude), float(period)
        self.tracking_scale = float(tracking_scale)
        self._omega = 2.0 * math.pi / self.period

    def sample_initial_state(self, rng):
        return rng.uniform(-0.05, 0.05, size=4)

    def initial_extra(self, rng, x):
        return np.array([math.pi if rng.random() < 0.5 else 0.0, 0.0])

    def _reward(self, s, ops):
        y = 1.0 - ops.abs(s[0] - self.amplitude * ops.sin(s[4])) / self.tracking_scale
        return 0.5 * (y + ops.abs(y))  # max(y, 0), with no constant operand (torch.maximum)

    def step_extra(self, s, e, u, dt, ops):
        return [e[0] + self._omega * dt, e[1] + self._reward(list(s) + list(e), ops)]

    def observation(self, s, ops):
        a = self.amplitude
        return [s[0], s[1], s[2], s[3], a * ops.sin(s[4]), a * self._omega * ops.cos(s[4])]

    def observation_extra_bounds(self):
        a, v = self.amplitude, self.amplitude * self._omega
        return [-a, -v], [a, v]

    def success(self, s, ops):
        return False

    def progress(self, s, ops):
        return s[5] + self._reward(s, ops)

    def tracking_action(self, obs: np.ndarray) -> np.ndarray:
        """The greedy agent: the balancing state feedback regulating to the set-point as if it
        stood still, ``F = -K (x - x_ref, x_dot, theta, theta_dot)`` (:attr:`TRACKING_GAIN`),
        as an action in ``[-1, 1]`` (the force saturates at ``force_max``). Works on one
        observation ``[6]`` (returns ``[1]``) and on a batch ``[N, 6]`` (returns ``[N, 1]``). It
        balances the pole and chases the set-point regardless of the limits (see the class
        docstring for how it fares)."""
        o = np.asarray(obs, dtype=np.float64)
        err = o[..., :4].copy()
        err[..., 0] -= o[..., 4]
        force = -(err @ np.asarray(self.TRACKING_GAIN))
        return control_to_action(self.system, force[..., None])

    def params(self):
        return {**super().params(), "amplitude": self.amplitude, "period": self.period,
                "tracking_scale": self.tracking_scale}


class Quadrotor2DGoalTask(GoalDiskTask):
    """Planar quadrotor (:class:`~hj_envs.systems.quadrotor2d.PlanarQuadrotor`): fly from the
    left of the room to a goal on the right, past the obstacle that stands on the straight line.

    Start: ``x = -1.5``, ``z ~ U(0.9, 1.1)``, and the pitch, the velocities and the pitch rate
    each uniform in ``[-0.05, 0.05]`` (near hover). Goal: the disk of radius ``goal_radius``
    (0.15 m) at ``(1.5, 1.0)`` in the ``x-z`` plane, the obstacle's centre ``(0, 1)`` between.
    Reward: the decrease of the distance to the goal divided by ``dt`` m (about +1 a step at 1
    m/s straight at it), plus ``success_bonus`` on arrival. Failure: the ground, the ceiling or
    the obstacle (the system's ``l(x) <= 0``). Episodes last safe-control-gym's 5 s at its
    60 Hz control rate (300 steps of 1/60 s); leaving the room's sides (``|x| > 2``) ends one.
    """

    dt = 1.0 / 60.0
    max_episode_steps = 300

    #: gains of :meth:`tracking_action`: position (1/s^2, 1/s) and the horizontal and vertical
    #: accelerations it asks for at most (m/s^2; the default rotors, within 10% of hover, hold
    #: the altitude up to a 0.43 rad tilt and lift at 0.98 m/s^2); the attitude loop is the
    #: system's (:meth:`~hj_envs.systems.quadrotor2d.PlanarQuadrotor.cascade_thrusts`)
    POSITION_GAINS = (2.0, 2.5)
    MAX_ACCEL = (2.0, 0.8)

    def __init__(self, system: ControlAffineSystem, goal: tuple[float, float] = (1.5, 1.0),
                 goal_radius: float = 0.15):
        super().__init__(system, goal, goal_radius, speed=1.0)

    def sample_initial_state(self, rng):
        return np.array([-1.5, rng.uniform(0.9, 1.1), *rng.uniform(-0.05, 0.05, size=4)])

    def tracking_action(self, obs: np.ndarray) -> np.ndarray:
        """The greedy agent: a cascaded PD controller that flies straight at the goal, blind to
        the obstacle. The outer loop asks for the acceleration ``a = k_p (goal - p) - k_d v``
        (each component clipped to :attr:`MAX_ACCEL`); the thrust vector ``m (a + g e_z)`` sets the collective
        thrust and the pitch ``theta_d = atan2(F_x, F_z)``; the inner loop asks for
        ``theta'' = k_theta (theta_d - theta) - k_omega omega``, which the thrust difference
        delivers (``theta'' = k (T2 - T1)``). Thrusts are clipped to ``[T_min, T_max]`` and
        returned as an action in ``[-1, 1]``. One observation ``[6]`` gives ``[2]``, a batch ``[N, 6]``
        gives ``[N, 2]``."""
        sys = self.system
        o = np.asarray(obs, dtype=np.float64)
        kp, kd = self.POSITION_GAINS
        ax_max, az_max = self.MAX_ACCEL
        ax = np.clip(kp * (self.goal[0] - o[..., 0]) - kd * o[..., 3], -ax_max, ax_max)
        az = np.clip(kp * (self.goal[1] - o[..., 1]) - kd * o[..., 4], -az_max, az_max)
        thrusts = sys.cascade_thrusts(ax, az, o[..., 2], o[..., 5], np)
        return control_to_action(sys, thrusts)
