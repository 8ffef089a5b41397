"""Rows the refinement loop keeps between rounds (:mod:`training.retraining`): rollout rows
``(x, tau, J)`` (shapes ``[B, n]``, ``[B]``, ``[B]``) in a capped pool, newest first, and the
jitter that turns failing or band states into collocation points."""

from __future__ import annotations

from pathlib import Path

import safetensors.torch
import torch

from hj_envs.fileio import atomic_write_bytes

__all__ = ["Pool", "jitter", "succeeded"]


def succeeded(mode: str, cost: torch.Tensor) -> torch.Tensor:
    """Which rows' rollouts succeeded: avoid ``J > 0``, reach ``J <= 0``."""
    return cost > 0 if mode == "avoid" else cost <= 0


def jitter(states: torch.Tensor, n: int, scale: float, system, g: torch.Generator
            ) -> torch.Tensor:
    """``n`` states: rows of ``states`` drawn with replacement plus normal noise of standard
    deviation ``scale`` times each domain width, clamped into the domain (periodic dims wrapped)."""
    lo, hi = (t.to(states.dtype) for t in system.domain)
    idx = torch.randint(states.shape[0], (n,), generator=g)
    noise = torch.randn(n, states.shape[1], generator=g, dtype=states.dtype)
    x = states[idx] + noise * scale * (hi - lo)
    x = system.wrap(x)
    return torch.maximum(torch.minimum(x, hi), lo)


class Pool:
    """Rollout rows kept across rounds, newest first, at most ``cap`` rows (the sound rows;
    with ``failure_pool`` a second pool holds the failed ones)."""

    def __init__(self, n: int, cap: int):
        self.cap = cap
        self.x = torch.zeros(0, n)
        self.tau = torch.zeros(0)
        self.cost = torch.zeros(0)

    def add(self, x: torch.Tensor, tau: torch.Tensor, cost: torch.Tensor) -> None:
        self.x = torch.cat([x.float(), self.x])[: self.cap]
        self.tau = torch.cat([tau.float(), self.tau])[: self.cap]
        self.cost = torch.cat([cost.float(), self.cost])[: self.cap]

    def save(self, path: Path) -> None:
        atomic_write_bytes(path, safetensors.torch.save({"x": self.x.contiguous(),
                                                         "tau": self.tau.contiguous(),
                                                         "cost": self.cost.contiguous()}))

    def load(self, path: Path) -> None:
        d = safetensors.torch.load_file(str(path))
        self.x, self.tau, self.cost = d["x"], d["tau"], d["cost"]
