"""The value-function contract shared by training, ground truth, verification and the filter.

A value function is any object with

* ``system``: the :class:`~hj_envs.system.ControlAffineSystem` it belongs to;
* ``value(x, tau) -> [B]`` for states ``x: [B, n]`` and time-to-go ``tau`` (a float or ``[B]``);
* ``gradient(x, tau) -> [B, n]``: the state gradient ``dV/dx``;
* ``value_and_gradient(x, tau)``: both from one pass where the implementation allows;
* ``fingerprint() -> dict``: what a certificate binds to (a kind and a sha256 of the defining data).

``V(x, 0) = l(x)`` and the BRT of horizon ``T`` is ``{x : V(x, T) <= 0}`` (see DESIGN.md).
"""

from __future__ import annotations

import hashlib
import inspect
from collections.abc import Callable

import torch

from hj_envs.system import ControlAffineSystem

__all__ = ["AnalyticValueFunction", "ShiftedValueFunction", "ValueFunction", "as_tau"]


def as_tau(tau: float | torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Time-to-go as a ``[B]`` tensor on ``x``'s device and dtype."""
    t = torch.as_tensor(tau, dtype=x.dtype, device=x.device)
    if t.ndim == 0:
        return t.expand(x.shape[0])
    if t.shape != x.shape[:1]:
        raise ValueError(f"tau must be a scalar or shape [{x.shape[0]}], got {tuple(t.shape)}")
    return t


class ValueFunction:
    """Base class; subclasses implement :meth:`value` and, if they can, :meth:`value_and_gradient`."""

    system: ControlAffineSystem

    def value(self, x: torch.Tensor, tau: float | torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def value_and_gradient(
        self, x: torch.Tensor, tau: float | torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Default: autograd through :meth:`value`."""
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            v = self.value(xg, tau)
            (g,) = torch.autograd.grad(v.sum(), xg)
        return v.detach(), g.detach()

    def gradient(self, x: torch.Tensor, tau: float | torch.Tensor) -> torch.Tensor:
        return self.value_and_gradient(x, tau)[1]

    def fingerprint(self) -> dict:
        raise NotImplementedError

    def _check_x(self, x: torch.Tensor) -> None:
        self.system._check(x)


class AnalyticValueFunction(ValueFunction):
    """A value function given by a formula ``fn(x, tau) -> [B]`` (torch), gradient by autograd.

    ``name`` identifies the formula in certificates; by default the fingerprint hashes the source
    of ``fn``.
    """

    def __init__(self, system: ControlAffineSystem, fn: Callable, name: str | None = None):
        self.system, self.fn = system, fn
        self.name = name or getattr(fn, "__name__", "analytic")

    def value(self, x: torch.Tensor, tau: float | torch.Tensor) -> torch.Tensor:
        self._check_x(x)
        return self.fn(x, as_tau(tau, x))

    def fingerprint(self) -> dict:
        try:
            src = inspect.getsource(self.fn)
        except (OSError, TypeError):
            src = self.name
        return {"kind": "analytic", "name": self.name,
                "sha256": hashlib.sha256(src.encode()).hexdigest()}


class ShiftedValueFunction(ValueFunction):
    """``V(x, tau) + offset``: the same gradient, a shifted level."""

    def __init__(self, base: ValueFunction, offset: float):
        self.base, self.offset, self.system = base, float(offset), base.system

    def value(self, x, tau):
        return self.base.value(x, tau) + self.offset

    def value_and_gradient(self, x, tau):
        v, g = self.base.value_and_gradient(x, tau)
        return v + self.offset, g

    def fingerprint(self) -> dict:
        fp = dict(self.base.fingerprint())
        fp["offset"] = self.offset
        return fp
