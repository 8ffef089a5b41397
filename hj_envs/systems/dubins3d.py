"""Dubins car, 3-D: ``px' = v cos(th)``, ``py' = v sin(th)``, ``th' = u``, ``|u| <= omega_max``."""

from __future__ import annotations

import math

import torch

from hj_envs.bounds import inverse_or_zero, straight_line_bounds
from hj_envs.sets import Box
from hj_envs.system import ControlAffineSystem


class Dubins3D(ControlAffineSystem):
    """The paper's running example (Lin & Bansal, Sec. II).

    Target ``l(x) = sqrt(px^2 + py^2) - radius`` (a disk at the origin), unsafe in ``avoid`` mode and
    the goal in ``reach`` mode. Domain ``[-1, 1]^2 x [-pi, pi)`` with the heading periodic.
    """

    name = "dubins3d"
    state_names = ("px", "py", "theta")
    control_names = ("omega",)
    periodic_dims = (2,)

    def __init__(
        self,
        mode: str = "avoid",
        velocity: float = 0.6,
        omega_max: float = 1.1,
        radius: float = 0.25,
        horizon: float = 1.0,
        extent: float = 1.0,
    ):
        if velocity <= 0 or omega_max <= 0 or radius <= 0 or extent <= radius:
            raise ValueError("Dubins3D: need velocity, omega_max, radius > 0 and extent > radius")
        self.velocity, self.omega_max = float(velocity), float(omega_max)
        self.radius, self.extent = float(radius), float(extent)
        self.target_rate_bound = self.velocity  # |d/dt ||p||| <= v
        self._setup(
            mode=mode,
            horizon=horizon,
            control_set=Box([-omega_max], [omega_max]),
            domain=((-extent, -extent, -math.pi), (extent, extent, math.pi)),
        )

    def drift(self, s, ops):
        return [self.velocity * ops.cos(s[2]), self.velocity * ops.sin(s[2]), 0.0]

    def control_matrix(self, s, ops):
        return [[0.0], [0.0], [1.0]]

    def target_columns(self, s, ops):
        return ops.sqrt(s[0] * s[0] + s[1] * s[1]) - self.radius

    def target_and_gradient(self, x):
        """``l = ||p|| - R`` and ``dl/dx = (p / ||p||, 0)`` (0 at the centre, a subgradient)."""
        self._check(x)
        r = torch.hypot(x[:, 0], x[:, 1])
        inv = inverse_or_zero(r)
        grad = torch.zeros_like(x)
        grad[:, 0] = x[:, 0] * inv
        grad[:, 1] = x[:, 1] * inv
        return r - self.radius, grad

    def target_bounds(self, x, time_left, dt):
        """Heading-aware bounds (:func:`hj_envs.bounds.straight_line_bounds`, one car, ``c_d = v``)
        on the distance to the disk's centre, minus the radius."""
        self._check(x)
        px, py, th = x.unbind(-1)
        v = self.velocity
        lower, upper = straight_line_bounds(px, py, v * torch.cos(th), v * torch.sin(th),
                                            drift_scale=v, omega=self.omega_max,
                                            time_left=time_left, dt=dt)
        return lower - self.radius, upper - self.radius

    def params(self) -> dict:
        return {
            "mode": self.mode, "velocity": self.velocity, "omega_max": self.omega_max,
            "radius": self.radius, "horizon": self.horizon, "extent": self.extent,
        }
