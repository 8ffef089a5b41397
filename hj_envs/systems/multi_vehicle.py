"""Three Dubins cars that must not collide (9-D; Lin & Bansal, Sec. V-C)."""

from __future__ import annotations

import math

import torch

from hj_envs.bounds import inverse_or_zero, straight_line_bounds
from hj_envs.sets import Box
from hj_envs.system import ControlAffineSystem

PAIRS = ((0, 1), (0, 2), (1, 2))


class MultiVehicleCollision(ControlAffineSystem):
    """State ``(x1, y1, x2, y2, x3, y3, th1, th2, th3)``; car ``i`` moves as a Dubins car with speed
    ``velocity`` and its own steering ``u_i in [-omega_max, omega_max]``; all three controls
    cooperate (avoid mode, the control maximises).

    Target ``l(x) = min_{i<j} ||p_i - p_j|| - collision_radius``: some pair is in collision.
    Domain: positions in ``[-extent, extent]``, headings in ``[-pi, pi)`` (periodic).
    """

    name = "multi-vehicle-collision"
    state_names = ("x1", "y1", "x2", "y2", "x3", "y3", "th1", "th2", "th3")
    control_names = ("omega1", "omega2", "omega3")
    periodic_dims = (6, 7, 8)

    def __init__(
        self,
        velocity: float = 0.6,
        omega_max: float = 1.1,
        collision_radius: float = 0.25,
        horizon: float = 1.0,
        extent: float = 1.0,
    ):
        if velocity <= 0 or omega_max <= 0 or collision_radius <= 0 or extent <= 0:
            raise ValueError("MultiVehicleCollision: parameters must be positive")
        self.velocity, self.omega_max = float(velocity), float(omega_max)
        self.collision_radius, self.extent = float(collision_radius), float(extent)
        self.target_rate_bound = 2.0 * self.velocity  # a pair closes at most at 2v
        self._setup(
            mode="avoid",
            horizon=horizon,
            control_set=Box([-omega_max] * 3, [omega_max] * 3),
            domain=((-extent,) * 6 + (-math.pi,) * 3, (extent,) * 6 + (math.pi,) * 3),
        )

    def drift(self, s, ops):
        v = self.velocity
        out = []
        for i in range(3):
            out += [v * ops.cos(s[6 + i]), v * ops.sin(s[6 + i])]
        return out + [0.0, 0.0, 0.0]

    def control_matrix(self, s, ops):
        rows = [[0.0, 0.0, 0.0] for _ in range(6)]
        return rows + [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]

    def target_columns(self, s, ops):
        dists = [
            ops.sqrt((s[2 * i] - s[2 * j]) ** 2 + (s[2 * i + 1] - s[2 * j + 1]) ** 2)
            for i, j in PAIRS
        ]
        return ops.minimum(ops.minimum(dists[0], dists[1]), dists[2]) - self.collision_radius

    def target_and_gradient(self, x):
        """``l = min_{i<j} ||p_i - p_j|| - R``; its gradient is that of the closest pair's distance,
        ``+-(p_i - p_j) / ||p_i - p_j||`` on cars ``i`` and ``j`` (first pair on ties, 0 when the
        two cars coincide)."""
        self._check(x)
        pos = x[:, :6].reshape(-1, 3, 2)
        first, second = list(zip(*PAIRS))
        rel = pos[:, first] - pos[:, second]  # [B, pair, xy]
        dist = torch.hypot(rel[..., 0], rel[..., 1])  # [B, pair]
        d, k = dist.min(-1)
        rows = torch.arange(x.shape[0], device=x.device)
        r = rel[rows, k]  # [B, xy]
        unit = r * inverse_or_zero(d).unsqueeze(-1)
        grad = torch.zeros_like(x)
        i = torch.tensor(first, device=x.device)[k]
        j = torch.tensor(second, device=x.device)[k]
        for c in range(2):
            grad[rows, 2 * i + c] = unit[:, c]
            grad[rows, 2 * j + c] = -unit[:, c]
        return d - self.collision_radius, grad

    def target_bounds(self, x, time_left, dt):
        """Heading-aware bounds per pair (:func:`hj_envs.bounds.straight_line_bounds` on
        ``a = p_i - p_j`` moving along ``w = v (e(theta_i) - e(theta_j))``, both cars drifting:
        ``c_d = 2 v``), minimised over the pairs, minus the collision radius."""
        self._check(x)
        v = self.velocity
        pos = x[:, :6].reshape(-1, 3, 2)  # [B, car, xy]
        th = x[:, 6:]
        e = torch.stack([torch.cos(th), torch.sin(th)], dim=-1) * v  # [B, car, xy]
        first, second = list(zip(*PAIRS))
        a = (pos[:, first] - pos[:, second]).permute(2, 1, 0)  # [xy, pair, B]
        w = (e[:, first] - e[:, second]).permute(2, 1, 0)
        lower, upper = straight_line_bounds(a[0], a[1], w[0], w[1], drift_scale=2.0 * v,
                                            omega=self.omega_max, time_left=time_left, dt=dt)
        r = self.collision_radius
        return lower.amin(0) - r, upper.amin(0) - r

    def params(self) -> dict:
        return {
            "velocity": self.velocity, "omega_max": self.omega_max,
            "collision_radius": self.collision_radius, "horizon": self.horizon, "extent": self.extent,
        }
