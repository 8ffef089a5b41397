"""Dubins car, 3-D: ``px' = v cos(th) + d_x``, ``py' = v sin(th) + d_y``, ``th' = u``,
``|u| <= omega_max``, with an optional bounded wind ``|d_x|, |d_y| <= wind`` (a disturbance; none
when ``wind = 0``, the paper's system)."""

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

    ``wind > 0`` adds a disturbance ``d = (d_x, d_y)`` in the box ``[-wind, wind]^2`` on the
    velocity (``E = [[1, 0], [0, 1], [0, 0]]``); it opposes the control (avoid: it minimises the
    Hamiltonian, reach: it maximises). ``wind = 0`` is the system without a disturbance input,
    with exactly the parameters (and so the spec) it had before wind existed, so models and
    certificates issued for it stay bound to it.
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
        wind: float = 0.0,
    ):
        if velocity <= 0 or omega_max <= 0 or radius <= 0 or extent <= radius:
            raise ValueError("Dubins3D: need velocity, omega_max, radius > 0 and extent > radius")
        if not (math.isfinite(wind) and wind >= 0):
            raise ValueError(f"Dubins3D: wind must be finite and >= 0, got {wind}")
        self.velocity, self.omega_max = float(velocity), float(omega_max)
        self.radius, self.extent, self.wind = float(radius), float(extent), float(wind)
        # |d/dt ||p||| <= ||p'|| <= v + ||d|| <= v + sqrt(2) wind
        self.target_rate_bound = self.velocity + math.sqrt(2.0) * self.wind
        self._setup(
            mode=mode,
            horizon=horizon,
            control_set=Box([-omega_max], [omega_max]),
            domain=((-extent, -extent, -math.pi), (extent, extent, math.pi)),
            disturbance_set=Box([-self.wind] * 2, [self.wind] * 2) if self.wind > 0 else None,
        )

    def drift(self, s, ops):
        return [self.velocity * ops.cos(s[2]), self.velocity * ops.sin(s[2]), 0.0]

    def control_matrix(self, s, ops):
        return [[0.0], [0.0], [1.0]]

    def disturbance_matrix(self, s, ops):
        return [[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]] if self.wind > 0 else None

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
        on the distance to the disk's centre, minus the radius. With wind the position after ``k``
        steps is the windless one displaced by ``dt * sum_j d_j`` (the wind enters additively and
        is held over each step, Euler or RK4 alike), at most ``sqrt(2) wind k dt`` away, so both
        bounds widen by ``sqrt(2) wind time_left``."""
        self._check(x)
        px, py, th = x.unbind(-1)
        v = self.velocity
        lower, upper = straight_line_bounds(px, py, v * torch.cos(th), v * torch.sin(th),
                                            drift_scale=v, omega=self.omega_max,
                                            time_left=time_left, dt=dt)
        spread = math.sqrt(2.0) * self.wind * max(float(time_left), 0.0)
        return lower - self.radius - spread, upper - self.radius + spread

    def params(self) -> dict:
        return {
            "mode": self.mode, "velocity": self.velocity, "omega_max": self.omega_max,
            "radius": self.radius, "horizon": self.horizon, "extent": self.extent,
            # only a windy car records its wind: the windless spec is the one shipped models bind
            **({"wind": self.wind} if self.wind > 0 else {}),
        }
