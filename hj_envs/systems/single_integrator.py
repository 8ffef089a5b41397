"""n-D single integrator ``x' = u``, ``||u||_2 <= speed``, target the disk ``||x|| <= radius``.

Its value function is known in closed form, which makes it the analytic check of every stage:

* reach (tube: reaching the target once counts): ``V(x, tau) = max(||x|| - speed * tau, 0) - R``;
* avoid: moving straight away is optimal, so ``V(x, tau) = ||x|| - R = l(x)``.

Dimension ``dim`` is a parameter, so the family also measures cost against dimension.
"""

from __future__ import annotations

import torch

from hj_envs.sets import Ball
from hj_envs.system import ControlAffineSystem
from hj_envs.value import AnalyticValueFunction

__all__ = ["SingleIntegrator", "analytic_value_function"]


class SingleIntegrator(ControlAffineSystem):
    name = "single-integrator"

    def __init__(self, dim: int = 2, mode: str = "reach", speed: float = 1.0, radius: float = 0.25,
                 horizon: float = 1.0, extent: float = 1.0):
        dim = int(dim)
        if dim < 1 or speed <= 0 or radius <= 0 or extent <= 0:
            raise ValueError("SingleIntegrator: need dim >= 1 and positive speed, radius, extent")
        self.dim, self.speed, self.radius, self.extent = dim, float(speed), float(radius), float(extent)
        # per-instance names (the state dimension is a parameter)
        self.state_names = tuple(f"x{i + 1}" for i in range(dim))
        self.control_names = tuple(f"u{i + 1}" for i in range(dim))
        self.target_rate_bound = self.speed
        self._setup(mode=mode, horizon=horizon, control_set=Ball([0.0] * dim, speed),
                    domain=((-extent,) * dim, (extent,) * dim))

    def drift(self, s, ops):
        return [0.0] * self.dim

    def control_matrix(self, s, ops):
        return [[1.0 if i == j else 0.0 for j in range(self.dim)] for i in range(self.dim)]

    def target_columns(self, s, ops):
        return ops.sqrt(sum(si * si for si in s)) - self.radius

    def params(self) -> dict:
        return {"dim": self.dim, "mode": self.mode, "speed": self.speed, "radius": self.radius,
                "horizon": self.horizon, "extent": self.extent}


def analytic_value_function(system: SingleIntegrator) -> AnalyticValueFunction:
    """The exact ``V(x, tau)`` of :class:`SingleIntegrator` (see the module docstring)."""
    speed, radius = system.speed, system.radius
    if system.mode == "reach":
        def single_integrator_reach_value(x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
            return torch.clamp(x.norm(dim=-1) - speed * tau, min=0.0) - radius

        return AnalyticValueFunction(system, single_integrator_reach_value)

    def single_integrator_avoid_value(x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        return x.norm(dim=-1) - radius

    return AnalyticValueFunction(system, single_integrator_avoid_value)
