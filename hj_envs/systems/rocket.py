"""Planar rocket landing (6-D; Lin & Bansal, Sec. V-D)."""

from __future__ import annotations

import math

from hj_envs.bounds import ballistic_box_bounds
from hj_envs.sets import Box
from hj_envs.system import ControlAffineSystem


class RocketLanding(ControlAffineSystem):
    """State ``(px, py, theta, vx, vy, omega)``, torques ``tau1, tau2 in [-torque_max, torque_max]``:

        px' = vx,  py' = vy,  theta' = omega,  omega' = 0.3 tau1,
        vx' = tau1 cos(theta) - tau2 sin(theta),
        vy' = tau1 sin(theta) + tau2 cos(theta) - g.

    Reach mode: the goal is the landing zone ``|px| < zone_half_width, py < zone_height``, with
    target function ``l(x) = max(|px| - zone_half_width, py - zone_height)``.
    Domain: px in [-150, 150], py in [10, 150], theta in [-pi, pi) (periodic), vx, vy in
    [-200, 200], omega in [-10, 10].
    """

    name = "rocket-landing"
    state_names = ("px", "py", "theta", "vx", "vy", "omega")
    control_names = ("tau1", "tau2")
    periodic_dims = (2,)

    def __init__(
        self,
        gravity: float = 9.81,
        torque_max: float = 250.0,
        zone_half_width: float = 20.0,
        zone_height: float = 20.0,
        horizon: float = 1.0,
    ):
        if torque_max <= 0 or zone_half_width <= 0 or zone_height <= 0:
            raise ValueError("RocketLanding: torque_max and the zone size must be positive")
        self.gravity, self.torque_max = float(gravity), float(torque_max)
        self.zone_half_width, self.zone_height = float(zone_half_width), float(zone_height)
        self._setup(
            mode="reach",
            horizon=horizon,
            control_set=Box([-torque_max] * 2, [torque_max] * 2),
            domain=((-150.0, 10.0, -math.pi, -200.0, -200.0, -10.0),
                    (150.0, 150.0, math.pi, 200.0, 200.0, 10.0)),
        )

    def drift(self, s, ops):
        return [s[3], s[4], s[5], 0.0, -self.gravity, 0.0]

    def control_matrix(self, s, ops):
        c, sn = ops.cos(s[2]), ops.sin(s[2])
        return [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [c, -sn], [sn, c], [0.3, 0.0]]

    def target_columns(self, s, ops):
        return ops.maximum(ops.abs(s[0]) - self.zone_half_width, s[1] - self.zone_height)

    def target_bounds(self, x, time_left, dt):
        """Ballistic bounds (:func:`hj_envs.bounds.ballistic_box_bounds`): the thrust
        ``R(theta) (tau1, tau2)`` has norm at most ``sqrt(2) torque_max`` whatever the heading."""
        self._check(x)
        return ballistic_box_bounds(
            x[:, 0], x[:, 1], x[:, 3], x[:, 4], thrust=math.sqrt(2.0) * self.torque_max,
            gravity=self.gravity, half_width=self.zone_half_width, height=self.zone_height,
            time_left=time_left, dt=dt)

    def params(self) -> dict:
        return {
            "gravity": self.gravity, "torque_max": self.torque_max,
            "zone_half_width": self.zone_half_width, "zone_height": self.zone_height,
            "horizon": self.horizon,
        }
