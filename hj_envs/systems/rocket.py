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

    ``state_constraint=True`` (default): the position bounds are physical -- the ground
    ``py = 10`` beside the zone, the sides ``|px| = 150`` and the ceiling ``py = 150`` -- and the
    velocity and rate bounds only delimit where states are sampled and trained
    (:attr:`exit_dims` = ``(px, py)``). The value is the reach-avoid value: land without leaving
    the position box on the way, ``c(x) = max(|px| - 150, 10 - py, py - 150) <= 0``; the target is
    ``max(l, c)`` (equal to ``l`` inside the box). ``state_constraint=False`` is the plain reach
    value of DeepReach's rocket, with the whole box as exits (models trained before the
    constraint existed; their stored parameters lack the key and read as False).
    """

    name = "rocket-landing"
    state_names = ("px", "py", "theta", "vx", "vy", "omega")
    control_names = ("tau1", "tau2")
    periodic_dims = (2,)
    #: stored system parameters without ``state_constraint`` predate it: the plain reach value
    LEGACY_PARAMS = {"state_constraint": False}

    def __init__(
        self,
        gravity: float = 9.81,
        torque_max: float = 250.0,
        zone_half_width: float = 20.0,
        zone_height: float = 20.0,
        horizon: float = 1.0,
        state_constraint: bool = True,
    ):
        if torque_max <= 0 or zone_half_width <= 0 or zone_height <= 0:
            raise ValueError("RocketLanding: torque_max and the zone size must be positive")
        self.gravity, self.torque_max = float(gravity), float(torque_max)
        self.zone_half_width, self.zone_height = float(zone_half_width), float(zone_height)
        if not isinstance(state_constraint, bool):
            raise ValueError(f"RocketLanding: state_constraint must be a bool, got "
                             f"{state_constraint!r}")
        self.state_constrained = state_constraint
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

    @property
    def exit_dims(self) -> tuple[int, ...]:
        return (0, 1) if self.state_constrained else self.bounded_dims

    def target_columns(self, s, ops):
        lx = ops.maximum(ops.abs(s[0]) - self.zone_half_width, s[1] - self.zone_height)
        if self.state_constrained:
            lx = ops.maximum(lx, self.exit_violation_columns(s, ops))
        return lx

    def target_bounds(self, x, time_left, dt):
        """Ballistic bounds (:func:`hj_envs.bounds.ballistic_box_bounds`): the thrust
        ``R(theta) (tau1, tau2)`` has norm at most ``sqrt(2) torque_max`` whatever the heading."""
        self._check(x)
        lower, upper = ballistic_box_bounds(
            x[:, 0], x[:, 1], x[:, 3], x[:, 4], thrust=math.sqrt(2.0) * self.torque_max,
            gravity=self.gravity, half_width=self.zone_half_width, height=self.zone_height,
            time_left=time_left, dt=dt)
        # with the constraint the target is max(l, c) >= l: the lower bound on min l still bounds
        # it, the upper bound (a zone surely reached) does not (the path may leave the box first)
        return lower, (None if self.state_constrained else upper)

    def params(self) -> dict:
        """The constructor arguments; ``state_constraint`` only when True, so that the plain
        system keeps the parameters (and the spec) it had before the constraint existed."""
        out = {
            "gravity": self.gravity, "torque_max": self.torque_max,
            "zone_half_width": self.zone_half_width, "zone_height": self.zone_height,
            "horizon": self.horizon,
        }
        if self.state_constrained:
            out["state_constraint"] = True
        return out
