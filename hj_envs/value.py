"""The value-function contract shared by training, ground truth, verification and the filter.

A value function is any object with

* ``system``: the :class:`~hj_envs.system.ControlAffineSystem` it belongs to;
* ``value(x, tau) -> [B]`` for states ``x: [B, n]`` and time-to-go ``tau`` (a float or ``[B]``);
* ``gradient(x, tau) -> [B, n]``: the state gradient ``dV/dx``;
* ``value_and_gradient(x, tau)``: both from one pass where the implementation allows;
* ``fingerprint() -> dict``: what a certificate binds to (a kind and a sha256 of the defining data).

``V(x, 0) = l(x)`` and the BRT of horizon ``T`` is ``{x : V(x, T) <= 0}`` (see DESIGN.md).

:meth:`ValueFunction.value` is the public entry point of every value function here. It takes

* ``x``: a torch tensor ``[B, n]`` or ``[n]`` (one state), or a NumPy array (or nested list) of
  the same shapes;
* ``tau``: a float, or ``[B]`` as a tensor or NumPy array;

and returns the same kind: a tensor ``[B]`` on ``x``'s device and dtype (a 0-d tensor for one
state), or a NumPy array ``[B]`` of ``x``'s float dtype (a NumPy scalar for one state; integer
arrays are read as float64). It builds no autograd graph unless asked: ``grad=True`` always keeps
one (parameter gradients of a training loss), ``grad=None`` (the default) keeps one only when ``x``
or ``tau`` is a tensor that requires grad and grad mode is on (a gradient with respect to the
input), ``grad=False`` never does. Under ``torch.no_grad`` with a tensor ``[B, n]`` (the hot loops
of verification and the filter) it calls the implementation directly.

Subclasses implement :meth:`ValueFunction._value` (tensor ``[B, n]`` in, ``[B]`` out,
differentiable where the formula is) and inherit the conversions. A subclass that overrides
``value`` itself keeps working with tensors ``[B, n]`` (without the conversions above).
"""

from __future__ import annotations

import hashlib
import inspect
from collections.abc import Callable

import numpy as np
import torch

from hj_envs.system import ControlAffineSystem

__all__ = ["AnalyticValueFunction", "ShiftedValueFunction", "ValueFunction", "as_tau", "evaluate"]


def as_tau(tau: float | torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Time-to-go as a ``[B]`` tensor on ``x``'s device and dtype."""
    t = torch.as_tensor(tau, dtype=x.dtype, device=x.device)
    if t.ndim == 0:
        return t.expand(x.shape[0])
    if t.shape != x.shape[:1]:
        raise ValueError(f"tau must be a scalar or shape [{x.shape[0]}], got {tuple(t.shape)}")
    return t


def _float_array(a) -> np.ndarray:
    """``a`` as a writeable, native-byte-order float NumPy array (integers and bools as float64)."""
    arr = np.asarray(a)
    if arr.dtype.kind != "f":
        arr = arr.astype(np.float64)
    return np.require(arr, arr.dtype.newbyteorder("="), ["W"])


def evaluate(vf, x: torch.Tensor, tau: float | torch.Tensor) -> torch.Tensor:
    """``vf``'s implementation on a tensor ``[B, n]`` in the current grad mode: its ``_value``, or
    ``value`` for an object that only has that (any value function, subclass or not)."""
    impl = getattr(vf, "_value", None)
    return impl(x, tau) if impl is not None else vf.value(x, tau)


def _requires_grad(t) -> bool:
    return isinstance(t, torch.Tensor) and t.requires_grad


class ValueFunction:
    """Base class; subclasses implement :meth:`_value` and, if they can, :meth:`value_and_gradient`."""

    system: ControlAffineSystem

    def value(self, x: torch.Tensor | np.ndarray, tau: float | torch.Tensor | np.ndarray, *,
              grad: bool | None = None) -> torch.Tensor | np.ndarray | np.floating:
        """``V(x, tau)`` (module docstring for the accepted inputs and ``grad``).

        Args:
            x: states ``[B, n]`` or one state ``[n]``: a torch tensor or a NumPy array.
            tau: time-to-go, a float or ``[B]`` (tensor or NumPy array).
            grad: ``True``: keep the autograd graph (``x`` must be a tensor); ``False``: none;
                ``None``: a graph only if ``x`` or ``tau`` requires grad (and grad mode is on).

        Returns:
            ``[B]`` of the kind of ``x`` (tensor on ``x``'s device and dtype, or NumPy array); for
            one state a 0-d tensor or a NumPy scalar.
        """
        if isinstance(x, torch.Tensor) and x.ndim == 2 and not isinstance(tau, np.ndarray):
            if grad is None:
                grad = torch.is_grad_enabled() and (x.requires_grad or _requires_grad(tau))
            if grad == torch.is_grad_enabled():  # no mode switch needed (the hot path)
                return self._value(x, tau)
            with torch.set_grad_enabled(grad):
                return self._value(x, tau)
        return self._value_converted(x, tau, grad)

    def _value_converted(self, x, tau, grad: bool | None):
        """:meth:`value` for NumPy input, one state or a NumPy ``tau``."""
        from_numpy = not isinstance(x, torch.Tensor)
        if from_numpy:
            if grad:
                raise ValueError("value(grad=True) needs x as a torch tensor (a NumPy array holds "
                                 "no autograd graph)")
            x = torch.from_numpy(_float_array(x))
        if isinstance(tau, np.ndarray):
            tau = torch.from_numpy(_float_array(tau))
        if x.ndim != 1 and x.ndim != 2:
            raise ValueError(f"x must be one state [n] or a batch [B, n], got shape {tuple(x.shape)}")
        single = x.ndim == 1
        v = self.value(x.unsqueeze(0) if single else x, tau, grad=grad)
        if single:
            v = v.reshape(())
        if from_numpy:
            out = v.detach().cpu().numpy()
            return out[()] if single else out
        return v

    def _value(self, x: torch.Tensor, tau: float | torch.Tensor) -> torch.Tensor:
        """The implementation: ``[B, n]`` tensor, float or ``[B]`` -> ``[B]``, differentiable
        wherever the formula is (the caller chooses the grad mode)."""
        if type(self).value is not ValueFunction.value:  # a subclass that implements value itself
            return self.value(x, tau)
        raise NotImplementedError(f"{type(self).__name__} implements neither _value nor value")

    def value_and_gradient(
        self, x: torch.Tensor, tau: float | torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Default: autograd through :meth:`_value`."""
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            v = self._value(xg, tau)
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

    def _value(self, x: torch.Tensor, tau: float | torch.Tensor) -> torch.Tensor:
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

    def _value(self, x, tau):
        return evaluate(self.base, x, tau) + self.offset

    def value_and_gradient(self, x, tau):
        v, g = self.base.value_and_gradient(x, tau)
        return v + self.offset, g

    def fingerprint(self) -> dict:
        fp = dict(self.base.fingerprint())
        fp["offset"] = self.offset
        return fp
