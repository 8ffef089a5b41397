"""Collocation sampling with a time curriculum.

Step ``k`` of a run with ``P`` pretraining steps (``P = 0`` for ``exact``) and ``C`` curriculum
steps draws, from one seeded ``torch.Generator`` (CPU, so every device sees the same numbers):

* pretraining (``k < P``): ``points`` states uniform over the domain, all at ``tau = 0``, for the
  boundary loss only;
* training: ``points`` states uniform over the domain with ``tau ~ U(0, tau_max)``,
  ``tau_max = T min(1, (k - P + 1) / C)`` (``T`` from the start when ``C = 0``), plus
  ``boundary_points`` states at ``tau = 0`` for ``vanilla`` / ``residual``;
* with ``adaptive_points = A``: ``A * adaptive_oversample`` more uniform ``(x, tau)`` candidates,
  of which the training loop keeps the ``A`` with the largest HJB residual under the network of
  that step (:func:`top_residual`), so a resumed run selects exactly what an unbroken one does.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from hj_envs.system import ControlAffineSystem
from training.config import TrainConfig
from training.value_function import TERMINAL_BUILT_IN

__all__ = ["Batch", "Sampler", "kink_states", "tau_max_at", "top_residual"]


@dataclass
class Batch:
    """One step's samples: ``x [B, n]``, ``tau [B]`` (None in pretraining), ``x0 [B0, n]`` at
    ``tau = 0`` (None for ``exact`` after pretraining)."""

    x: torch.Tensor | None
    tau: torch.Tensor | None
    x0: torch.Tensor | None
    pretrain: bool
    tau_max: float
    xk: torch.Tensor | None = None
    tauk: torch.Tensor | None = None
    xa: torch.Tensor | None = None
    taua: torch.Tensor | None = None


def tau_max_at(config: TrainConfig, horizon: float, step: int) -> float:
    """Largest sampled time-to-go at global step ``step`` (0 during pretraining)."""
    k = step - config.effective_pretrain_steps
    if k < 0:
        return 0.0
    if config.curriculum_steps == 0:
        return float(horizon)
    return float(horizon) * min(1.0, (k + 1) / config.curriculum_steps)


class Sampler:
    """Seeded sampler of :class:`Batch` es (module docstring); ``generator`` is checkpointed."""

    def __init__(self, system: ControlAffineSystem, config: TrainConfig):
        self.system, self.config = system, config
        # a stream separate from the initialisation's (which uses seed itself)
        self.generator = torch.Generator().manual_seed(int(config.seed) * 2654435761 % 2**63 + 1)

    def sample(self, step: int) -> Batch:
        cfg, sysm, g = self.config, self.system, self.generator
        if step < cfg.effective_pretrain_steps:
            return Batch(None, None, sysm.sample_domain(cfg.points, g), True, 0.0)
        tmax = tau_max_at(cfg, sysm.horizon, step)
        x = sysm.sample_domain(cfg.points, g)
        tau = torch.rand(cfg.points, generator=g) * tmax
        x0 = sysm.sample_domain(cfg.boundary_points, g) \
            if cfg.parameterization not in TERMINAL_BUILT_IN else None
        xk = tauk = None
        if cfg.kink_points:
            xk = kink_states(sysm, cfg.kink_points, cfg.kink_smoothing, g)
            tauk = torch.rand(cfg.kink_points, generator=g) * tmax
        xa = taua = None
        if cfg.adaptive_points:
            n = cfg.adaptive_points * cfg.adaptive_oversample
            xa = sysm.sample_domain(n, g)
            taua = torch.rand(n, generator=g) * tmax
        return Batch(x, tau, x0, False, tmax, xk, tauk, xa, taua)


def top_residual(system: ControlAffineSystem, vf, x: torch.Tensor, tau: torch.Tensor, k: int
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` candidates ``(x [k, n], tau [k])`` of ``x [C, n], tau [C]`` with the largest
    ``|max(dV/dtau - H(x, dV/dx), V - l)|`` under ``vf`` (residual-based adaptive sampling: the
    HJB-VI error concentrates where the value has sharp features, e.g. Air3D's head-on
    boundary). Scored without a graph to the parameters."""
    from training.losses import hjb_residual

    v, gx, gt = vf.value_gradient_dtau(x, tau)
    with torch.no_grad():
        r = hjb_residual(system, x, v.detach(), gx.detach(), gt.detach()).abs()
        r = torch.nan_to_num(r, nan=0.0)
        idx = torch.topk(r, min(int(k), r.shape[0])).indices
    return x[idx], tau[idx]


def kink_states(system: ControlAffineSystem, k: int, h: float, generator: torch.Generator,
                oversample: int = 64) -> torch.Tensor:
    """``k`` states nearest the kinks of ``l``: ``[k, n]``.

    Among ``oversample * k`` uniform candidates, the ``k`` with the largest
    ``||dl/dx - D_h l||`` (autograd gradient vs central difference of relative step ``h``), i.e.
    where ``l`` is not differentiable within the stencil (e.g. the apex of ``||p|| - R``).
    """
    cand = system.sample_domain(oversample * k, generator)
    _, gl = system.target_and_gradient(cand)
    cols = []
    for i in range(system.state_dim):
        step = h * (system.domain_high[i] - system.domain_low[i]) / 2
        e = torch.zeros_like(cand)
        e[:, i] = step
        cols.append((system.target(cand + e) - system.target(cand - e)) / (2 * step))
    score = (gl - torch.stack(cols, dim=-1)).norm(dim=-1)
    score = torch.nan_to_num(score, nan=0.0)
    return cand[torch.topk(score, k).indices]
