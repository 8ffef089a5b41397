"""Input sets (controls, disturbances) with the support-function primitive ``extreme_point``.

Every optimal input of a control-affine system comes from one question asked of its input set:
which point ``u`` of the set maximises ``<d, u>`` for a direction ``d``? That point is
``extreme_point(d)``; minimisation is ``extreme_point(-d)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

__all__ = ["Ball", "Box", "InputSet"]


class InputSet:
    """A compact convex set in ``R^m``."""

    dim: int

    def extreme_point(self, direction: torch.Tensor) -> torch.Tensor:
        """``argmax_{u in set} <direction, u>``: ``[B, m] -> [B, m]`` (same device and dtype)."""
        raise NotImplementedError

    @property
    def bounds(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Axis-aligned bounding box ``(low, high)``, each of length ``m``."""
        raise NotImplementedError

    def project(self, u: np.ndarray) -> np.ndarray:
        """Nearest point of the set to ``u`` (NumPy, ``[..., m]``)."""
        raise NotImplementedError

    def contains(self, u: torch.Tensor, atol: float = 1e-9) -> torch.Tensor:
        """Membership test ``[B, m] -> [B]`` (bool), with tolerance ``atol``."""
        raise NotImplementedError

    def params(self) -> dict:
        raise NotImplementedError


class Box(InputSet):
    """``{u : low <= u <= high}`` (elementwise).

    The extreme point is ``high`` where the direction is positive, ``low`` where it is negative and
    the centre where it is zero (any point attains the maximum there; the centre avoids chattering
    to a bound when the gradient carries no information).
    """

    def __init__(self, low: Sequence[float], high: Sequence[float]):
        lo = tuple(float(v) for v in np.atleast_1d(low))
        hi = tuple(float(v) for v in np.atleast_1d(high))
        if len(lo) != len(hi):
            raise ValueError(f"Box: low has {len(lo)} entries, high has {len(hi)}")
        if any(not np.isfinite(a) or not np.isfinite(b) or a > b for a, b in zip(lo, hi)):
            raise ValueError(f"Box: need finite low <= high, got low={lo}, high={hi}")
        self.low, self.high, self.dim = lo, hi, len(lo)

    @property
    def bounds(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        return self.low, self.high

    def extreme_point(self, direction: torch.Tensor) -> torch.Tensor:
        lo = torch.as_tensor(self.low, dtype=direction.dtype, device=direction.device)
        hi = torch.as_tensor(self.high, dtype=direction.dtype, device=direction.device)
        mid = 0.5 * (lo + hi)
        return torch.where(direction > 0, hi, torch.where(direction < 0, lo, mid))

    def project(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, self.low, self.high)

    def contains(self, u: torch.Tensor, atol: float = 1e-9) -> torch.Tensor:
        lo = torch.as_tensor(self.low, dtype=u.dtype, device=u.device)
        hi = torch.as_tensor(self.high, dtype=u.dtype, device=u.device)
        return ((u >= lo - atol) & (u <= hi + atol)).all(dim=-1)

    def params(self) -> dict:
        return {"type": "box", "low": list(self.low), "high": list(self.high)}

    def __repr__(self) -> str:
        return f"Box(low={self.low}, high={self.high})"


class Ball(InputSet):
    """``{u : ||u - center||_2 <= radius}``; the extreme point is ``center + radius * d / ||d||``."""

    def __init__(self, center: Sequence[float], radius: float):
        c = tuple(float(v) for v in np.atleast_1d(center))
        if not (np.isfinite(radius) and radius >= 0):
            raise ValueError(f"Ball: radius must be finite and >= 0, got {radius}")
        self.center, self.radius, self.dim = c, float(radius), len(c)

    @property
    def bounds(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        return (
            tuple(v - self.radius for v in self.center),
            tuple(v + self.radius for v in self.center),
        )

    def extreme_point(self, direction: torch.Tensor) -> torch.Tensor:
        c = torch.as_tensor(self.center, dtype=direction.dtype, device=direction.device)
        norm = direction.norm(dim=-1, keepdim=True)
        # clamp with the dtype's smallest normal number (1e-300 is 0 in float32: 0/0 gradients)
        safe = norm.clamp_min(torch.finfo(direction.dtype).tiny)
        unit = torch.where(norm > 0, direction / safe, torch.zeros_like(direction))
        return c + self.radius * unit

    def project(self, u: np.ndarray) -> np.ndarray:
        c = np.asarray(self.center)
        d = u - c
        n = np.linalg.norm(d, axis=-1, keepdims=True)
        scale = np.where(n > self.radius, self.radius / np.maximum(n, 1e-300), 1.0)
        return c + d * scale

    def contains(self, u: torch.Tensor, atol: float = 1e-9) -> torch.Tensor:
        c = torch.as_tensor(self.center, dtype=u.dtype, device=u.device)
        return (u - c).norm(dim=-1) <= self.radius + atol

    def params(self) -> dict:
        return {"type": "ball", "center": list(self.center), "radius": self.radius}

    def __repr__(self) -> str:
        return f"Ball(center={self.center}, radius={self.radius})"
