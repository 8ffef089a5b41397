"""Dubins car among randomised layouts, 6-D: the car ``(px, py, theta)`` and its obstacle
``(ox, oy, radius)`` as parameter dimensions.

A parameter dimension is a state with zero dynamics (DeepReach's parameterised systems): it
never changes along a trajectory, the env draws it per episode, the agent observes it and the
filter reads it with the rest of the state, and training and verification sample it like any
other state. The dynamics are the paper's car,

    px' = v cos(theta),   py' = v sin(theta),   theta' = u,   |u| <= omega_max,
    ox' = oy' = radius' = 0,

and the target is the obstacle of the layout, ``l(x) = sqrt((px - ox)^2 + (py - oy)^2) - radius``
(avoid mode: the disk is the failure set). For one layout ``(ox, oy, r)`` the value is the
fixed-obstacle car's: ``V(x; ox, oy, r) = V_r(px - ox, py - oy, theta)``, with ``V_r`` the value
of :class:`~hj_envs.systems.dubins3d.Dubins3D` with ``radius = r`` (a translation; the domain's
edges are the only difference, far from the obstacle where nothing fails within the horizon).

Layout box (defaults): centre ``ox in [-0.1, 0.3]``, ``oy in [-0.2, 0.2]``, radius
``r in [0.15, 0.3]``. It keeps :class:`~hj_envs.envs.tasks.Dubins3DGoalTask`'s task feasible
from every start: the goal at ``(0.8, 0)`` lies outside every disk (``ox + r <= 0.6 < 0.7``),
and from the task's starts (``px = -0.8``) the nearest disk's centre is ``0.7`` ahead, where a
car heading straight at it still clears a radius-0.3 disk within the horizon by turning at full
rate (turning radius ``v / omega_max = 0.545``: its closest approach is
``sqrt(0.7^2 + 0.545^2) - 0.545 = 0.342``; a radius 0.35 there would not clear). The straight
path to the goal is blocked whenever ``|oy| < r`` (most layouts).

Domain: ``[-1, 1]^2 x [-pi, pi)`` for the car, the layout box for the parameters.
"""

from __future__ import annotations

import math

import torch

from hj_envs.bounds import inverse_or_zero, straight_line_bounds
from hj_envs.sets import Box
from hj_envs.system import ControlAffineSystem

__all__ = ["Dubins3DLayout"]


class Dubins3DLayout(ControlAffineSystem):
    """The Dubins car (avoid) with the obstacle's centre and radius as parameter dimensions
    (module docstring: dynamics, target, layout box and why it keeps the task feasible)."""

    name = "dubins3d-layout"
    state_names = ("px", "py", "theta", "ox", "oy", "radius")
    control_names = ("omega",)
    periodic_dims = (2,)
    param_dims = (3, 4, 5)

    def __init__(
        self,
        velocity: float = 0.6,
        omega_max: float = 1.1,
        horizon: float = 1.0,
        extent: float = 1.0,
        centre_low: tuple[float, float] = (-0.1, -0.2),
        centre_high: tuple[float, float] = (0.3, 0.2),
        radius_range: tuple[float, float] = (0.15, 0.3),
    ):
        vals = (velocity, omega_max, extent, *centre_low, *centre_high, *radius_range)
        if not all(math.isfinite(float(v)) for v in vals):
            raise ValueError("Dubins3DLayout: parameters must be finite")
        if velocity <= 0 or omega_max <= 0 or extent <= 0:
            raise ValueError("Dubins3DLayout: need velocity, omega_max, extent > 0")
        if len(centre_low) != 2 or len(centre_high) != 2 or len(radius_range) != 2:
            raise ValueError("Dubins3DLayout: centre_low/centre_high are (ox, oy), radius_range "
                             "is (low, high)")
        r_lo, r_hi = (float(v) for v in radius_range)
        if not 0 < r_lo < r_hi:
            raise ValueError(f"Dubins3DLayout: need 0 < radius low < high, got {radius_range}")
        c_lo, c_hi = [float(v) for v in centre_low], [float(v) for v in centre_high]
        if any(a >= b for a, b in zip(c_lo, c_hi)):
            raise ValueError(f"Dubins3DLayout: need centre_low < centre_high, got {centre_low}, "
                             f"{centre_high}")
        if any(abs(c) + r_hi >= extent for c in (*c_lo, *c_hi)):
            raise ValueError("Dubins3DLayout: every disk must lie inside the domain "
                             "(|centre| + radius < extent)")
        self.velocity, self.omega_max = float(velocity), float(omega_max)
        self.extent = float(extent)
        self.centre_low, self.centre_high = tuple(c_lo), tuple(c_hi)
        self.radius_range = (r_lo, r_hi)
        # |d/dt ||p - o||| <= ||p'|| = v (the obstacle does not move)
        self.target_rate_bound = self.velocity
        e = self.extent
        self._setup(
            mode="avoid",
            horizon=horizon,
            control_set=Box([-self.omega_max], [self.omega_max]),
            domain=((-e, -e, -math.pi, c_lo[0], c_lo[1], r_lo),
                    (e, e, math.pi, c_hi[0], c_hi[1], r_hi)),
        )

    def drift(self, s, ops):
        return [self.velocity * ops.cos(s[2]), self.velocity * ops.sin(s[2]), 0.0, 0.0, 0.0, 0.0]

    def control_matrix(self, s, ops):
        return [[0.0], [0.0], [1.0], [0.0], [0.0], [0.0]]

    def target_columns(self, s, ops):
        dx, dy = s[0] - s[3], s[1] - s[4]
        return ops.sqrt(dx * dx + dy * dy) - s[5]

    def target_and_gradient(self, x):
        """``l = ||p - o|| - r`` and ``dl/dx = (a, 0, -a, -1)`` with ``a = (p - o) / ||p - o||``
        (0 at the centre, a subgradient)."""
        self._check(x)
        dx, dy = x[:, 0] - x[:, 3], x[:, 1] - x[:, 4]
        d = torch.hypot(dx, dy)
        inv = inverse_or_zero(d)
        grad = torch.zeros_like(x)
        grad[:, 0], grad[:, 1] = dx * inv, dy * inv
        grad[:, 3], grad[:, 4] = -dx * inv, -dy * inv
        grad[:, 5] = -1.0
        return d - x[:, 5], grad

    def target_bounds(self, x, time_left, dt):
        """Heading-aware bounds (:func:`hj_envs.bounds.straight_line_bounds`, one car,
        ``c_d = v``) on the distance to the layout's centre, minus its radius (both constant)."""
        self._check(x)
        px, py, th, ox, oy, r = x.unbind(-1)
        v = self.velocity
        lower, upper = straight_line_bounds(px - ox, py - oy, v * torch.cos(th),
                                            v * torch.sin(th), drift_scale=v,
                                            omega=self.omega_max, time_left=time_left, dt=dt)
        return lower - r, upper - r

    def params(self) -> dict:
        return {
            "velocity": self.velocity, "omega_max": self.omega_max, "horizon": self.horizon,
            "extent": self.extent, "centre_low": list(self.centre_low),
            "centre_high": list(self.centre_high), "radius_range": list(self.radius_range),
        }
