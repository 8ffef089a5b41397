"""Elementwise math namespaces so that one system definition runs on floats, NumPy and torch.

A system writes its dynamics on *columns*: each state component is a Python float (one
environment), a NumPy array or a torch tensor of shape ``[B]`` (a batch). Arithmetic (``+ - * /``,
comparisons, ``&``, ``|``) works the same on all three; the few functions that do not are taken
from one of the namespaces below, chosen by :func:`ops_for`.

Scalar Python floats are ~50x faster than tiny arrays for a single environment step, which is why
the single env runs on floats while the vector env, training and verification run on tensors.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

__all__ = ["FloatOps", "NumpyOps", "TorchOps", "ops_for", "stack_columns"]


class FloatOps:
    """Math on Python floats (one state at a time)."""

    sin = staticmethod(math.sin)
    cos = staticmethod(math.cos)
    sqrt = staticmethod(math.sqrt)
    exp = staticmethod(math.exp)
    abs = staticmethod(abs)

    @staticmethod
    def minimum(a: float, b: float) -> float:
        return a if a < b else b

    @staticmethod
    def maximum(a: float, b: float) -> float:
        return a if a > b else b

    @staticmethod
    def where(cond: bool, a: float, b: float) -> float:
        return a if cond else b

    @staticmethod
    def hypot(a: float, b: float) -> float:
        return math.hypot(a, b)


class NumpyOps:
    """Math on NumPy arrays."""

    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)
    sqrt = staticmethod(np.sqrt)
    exp = staticmethod(np.exp)
    abs = staticmethod(np.abs)
    minimum = staticmethod(np.minimum)
    maximum = staticmethod(np.maximum)
    where = staticmethod(np.where)
    hypot = staticmethod(np.hypot)


class TorchOps:
    """Math on torch tensors (any device, any floating dtype)."""

    sin = staticmethod(torch.sin)
    cos = staticmethod(torch.cos)
    sqrt = staticmethod(torch.sqrt)
    exp = staticmethod(torch.exp)
    abs = staticmethod(torch.abs)
    minimum = staticmethod(torch.minimum)
    maximum = staticmethod(torch.maximum)
    where = staticmethod(torch.where)

    @staticmethod
    def hypot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        # torch.hypot has no gradient trouble at 0 only through sqrt; keep it explicit.
        return torch.hypot(a, b)


def ops_for(value: Any) -> type:
    """Return the math namespace that fits ``value`` (a column or a sequence of columns)."""
    if isinstance(value, (list, tuple)):
        for v in value:
            if isinstance(v, torch.Tensor):
                return TorchOps
            if isinstance(v, np.ndarray):
                return NumpyOps
        return FloatOps
    if isinstance(value, torch.Tensor):
        return TorchOps
    if isinstance(value, np.ndarray):
        return NumpyOps
    return FloatOps


def stack_columns(cols, like: torch.Tensor) -> torch.Tensor:
    """Stack columns into ``[B, k]``, broadcasting scalar entries to the batch of ``like``."""
    batch = like.shape[:-1]
    out = [
        c if isinstance(c, torch.Tensor) and c.shape == batch
        else torch.as_tensor(c, dtype=like.dtype, device=like.device).expand(batch)
        for c in cols
    ]
    return torch.stack(out, dim=-1)
