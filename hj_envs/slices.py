"""A system with some state dimensions held fixed: one layout of a parameterised system.

For a system with parameter dimensions (:attr:`ControlAffineSystem.param_dims`, states with zero
dynamics), fixing them gives an ordinary system over the remaining states: with ``k`` the kept
dimensions and ``c`` the fixed values,

    f_slice(x_k) = f(x_k, c)[k],   G_slice(x_k) = G(x_k, c)[k],   l_slice(x_k) = l(x_k, c).

When the fixed dimensions have zero dynamics (parameters), the slice's value is the parameterised
value at those parameters, ``V_slice(x_k, tau) = V((x_k, c), tau)``: the fixed states never move,
so every trajectory of the full system from ``(x_k, c)`` is one of the slice's. That is what a
grid ground truth per layout solves (a 3-D grid for one obstacle of ``dubins3d-layout``), and
what a plot of one layout draws. Fixing a state that moves is refused.
"""

from __future__ import annotations

from typing import Any

import torch

from hj_envs.system import ControlAffineSystem
from hj_envs.value import ValueFunction, evaluate

__all__ = ["ParameterSlice", "SlicedValueFunction", "lift", "random_layouts"]


class ParameterSlice(ControlAffineSystem):
    """``base`` with the dimensions named in ``fixed`` held at their values (module docstring).

    Args:
        base: a system whose fixed dimensions are parameter dimensions (zero dynamics).
        fixed: ``{state name: value}``; values inside the base domain.
    """

    def __init__(self, base: ControlAffineSystem, fixed: dict[str, float]):
        dims = base.check_fixed(fixed)
        if not dims:
            raise ValueError("ParameterSlice: fix at least one dimension")
        moving = [base.state_names[i] for i in dims if i not in base.param_dims]
        if moving:
            raise ValueError(f"ParameterSlice: {', '.join(moving)} of {base.name} are not "
                             f"parameter dimensions (they move), so they cannot be fixed")
        self.base, self.fixed = base, {base.state_names[i]: v for i, v in sorted(dims.items())}
        self._fixed_dims = dims
        self.keep = tuple(i for i in range(base.state_dim) if i not in dims)
        self.name = f"{base.name}/slice"
        self.state_names = tuple(base.state_names[i] for i in self.keep)
        self.control_names = base.control_names
        self.periodic_dims = tuple(j for j, i in enumerate(self.keep) if i in base.periodic_dims)
        self.param_dims = tuple(j for j, i in enumerate(self.keep) if i in base.param_dims)
        self.target_rate_bound = base.target_rate_bound
        self.state_constrained = base.state_constrained
        self.mode, self.horizon = base.mode, base.horizon
        self.control_set, self.disturbance_set = base.control_set, base.disturbance_set
        self.domain_low = tuple(base.domain_low[i] for i in self.keep)
        self.domain_high = tuple(base.domain_high[i] for i in self.keep)

    def _full(self, s):
        out: list[Any] = [None] * self.base.state_dim
        for j, i in enumerate(self.keep):
            out[i] = s[j]
        for i, v in self._fixed_dims.items():
            out[i] = v
        return out

    def drift(self, s, ops):
        f = self.base.drift(self._full(s), ops)
        return [f[i] for i in self.keep]

    def control_matrix(self, s, ops):
        G = self.base.control_matrix(self._full(s), ops)
        return [G[i] for i in self.keep]

    def disturbance_matrix(self, s, ops):
        E = self.base.disturbance_matrix(self._full(s), ops)
        return None if E is None else [E[i] for i in self.keep]

    def target_columns(self, s, ops):
        return self.base.target_columns(self._full(s), ops)

    @property
    def exit_dims(self) -> tuple[int, ...]:
        return tuple(j for j, i in enumerate(self.keep) if i in self.base.exit_dims)

    def target_bounds(self, x, time_left, dt):
        return self.base.target_bounds(lift(self, x), time_left, dt)

    def params(self) -> dict:
        return {"base": self.base.spec(), "fixed": dict(self.fixed)}


def lift(slice_system: ParameterSlice, x: torch.Tensor) -> torch.Tensor:
    """Slice states ``[B, k]`` as base states ``[B, n]`` (the fixed values filled in)."""
    slice_system._check(x)
    full = torch.empty(*x.shape[:-1], slice_system.base.state_dim, dtype=x.dtype, device=x.device)
    full[..., list(slice_system.keep)] = x
    for i, v in slice_system._fixed_dims.items():
        full[..., i] = v
    return full


class SlicedValueFunction(ValueFunction):
    """A value function of ``base`` read on one slice: ``V_slice(x_k, tau) = V(lift(x_k), tau)``,
    ``[B, k] -> [B]``; the gradient is the kept columns of the base gradient."""

    def __init__(self, base: ValueFunction, fixed: dict[str, float]):
        self.base = base
        self.system = ParameterSlice(base.system, fixed)

    def _value(self, x, tau):
        self._check_x(x)
        return evaluate(self.base, lift(self.system, x), tau)

    def value_and_gradient(self, x, tau):
        self._check_x(x)
        v, g = self.base.value_and_gradient(lift(self.system, x), tau)
        return v, g[..., list(self.system.keep)]

    def fingerprint(self) -> dict:
        return {**self.base.fingerprint(), "fixed": dict(self.system.fixed)}


def random_layouts(system: ControlAffineSystem, count: int, seed: int = 0
                   ) -> list[dict[str, float]]:
    """``count`` layouts ``{name: value}`` of ``system``'s parameter dimensions, each uniform
    over its domain (the distribution the env draws from), from ``numpy.random.default_rng(seed)``
    (the same seed gives the same layouts)."""
    import numpy as np

    if not system.param_dims:
        raise ValueError(f"{system.name} has no parameter dimensions")
    if int(count) < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    rng = np.random.default_rng(int(seed))
    low = [system.domain_low[i] for i in system.param_dims]
    high = [system.domain_high[i] for i in system.param_dims]
    return [{n: round(float(v), 6) for n, v in zip(system.param_names, rng.uniform(low, high))}
            for _ in range(int(count))]
