"""Fixed-step integrators with a zero-order hold on the inputs.

They work on columns (floats, NumPy arrays or torch tensors ``[B]``), so one code path steps a
single environment, a vector environment and a verification batch. Periodic dimensions are wrapped
after each full step.

    Euler: x+ = x + dt f(x, u)
    RK4:   x+ = x + dt/6 (k1 + 2 k2 + 2 k3 + k4)   (classic Runge-Kutta, local error O(dt^5))
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from hj_envs.ops import ops_for
from hj_envs.system import Column, ControlAffineSystem

__all__ = ["INTEGRATORS", "euler_step", "rk4_step", "step", "step_tensor"]


def euler_step(system: ControlAffineSystem, s: Sequence[Column], u: Sequence[Column], dt: float,
               ops: type, d: Sequence[Column] | None = None) -> list[Column]:
    k = system.dynamics_columns(s, u, ops, d)
    return system.wrap_columns([si + dt * ki for si, ki in zip(s, k)])


def rk4_step(system: ControlAffineSystem, s: Sequence[Column], u: Sequence[Column], dt: float,
             ops: type, d: Sequence[Column] | None = None) -> list[Column]:
    f = system.dynamics_columns
    h = 0.5 * dt
    k1 = f(s, u, ops, d)
    k2 = f([si + h * ki for si, ki in zip(s, k1)], u, ops, d)
    k3 = f([si + h * ki for si, ki in zip(s, k2)], u, ops, d)
    k4 = f([si + dt * ki for si, ki in zip(s, k3)], u, ops, d)
    c = dt / 6.0
    out = [si + c * (a + 2.0 * b + 2.0 * e + g) for si, a, b, e, g in zip(s, k1, k2, k3, k4)]
    return system.wrap_columns(out)


INTEGRATORS: dict[str, Callable] = {"euler": euler_step, "rk4": rk4_step}


def step(system: ControlAffineSystem, s: Sequence[Column], u: Sequence[Column], dt: float,
         method: str = "rk4", d: Sequence[Column] | None = None) -> list[Column]:
    """One step on columns with the integrator named ``method``."""
    try:
        integrator = INTEGRATORS[method]
    except KeyError:
        raise ValueError(f"unknown integrator {method!r}; known: {sorted(INTEGRATORS)}") from None
    return integrator(system, s, u, dt, ops_for(s), d)


def step_tensor(system: ControlAffineSystem, x: torch.Tensor, u: torch.Tensor, dt: float,
                method: str = "rk4", d: torch.Tensor | None = None) -> torch.Tensor:
    """One batched step: ``[B, n], [B, m] -> [B, n]``."""
    dc = None if d is None else d.unbind(-1)
    cols = step(system, x.unbind(-1), u.unbind(-1), dt, method, dc)
    batch = x.shape[:-1]
    return torch.stack(
        [c if isinstance(c, torch.Tensor) else torch.full(batch, float(c), dtype=x.dtype,
                                                              device=x.device) for c in cols],
        dim=-1,
    )
