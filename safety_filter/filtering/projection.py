"""Exact batched Euclidean projection onto a half-space intersected with a box.

For each row ``i`` (``B`` rows, ``m``-D actions), with the box ``[-1, 1]^m``::

    a*_i = argmin_{a in [-1, 1]^m, w_i . a >= b_i}  ||a - a0_i||^2

Method (breakpoint search, no iterations, no QP package):

1. Let ``a0 <- clip(a0, -1, 1)`` (the box projection; the agent's action as the env applies it)
   and ``phi(lam) = w . clip(a0 + lam w, -1, 1)`` for ``lam >= 0``.
2. ``phi`` is continuous, piecewise linear and nondecreasing: each term
   ``w_j clip(a0_j + lam w_j, -1, 1)`` rises with slope ``w_j^2`` until coordinate ``j`` reaches the
   bound ``sign(w_j)`` at the breakpoint ``t_j = (sign(w_j) - a0_j) / w_j >= 0`` and is constant
   after it (``t_j = inf`` where ``w_j = 0``). ``phi(0) = w . a0`` and
   ``sup phi = phi(max_j t_j) = sum_j |w_j| = max_{a in box} w . a``.
3. If ``phi(0) >= b``: ``a0`` is feasible, ``lam = 0``. If ``sum_j |w_j| < b``: the set is empty
   (``feasible = False``; the returned action is the box's maximiser of ``w . a``, ``sign(w_j)``
   where ``w_j != 0``). Otherwise sort the breakpoints ``t_(1) <= ... <= t_(m)``, evaluate ``phi``
   at ``t_(0) = 0`` and at each ``t_(k)``, take the first ``k`` with ``phi(t_(k)) >= b``; on
   ``[t_(k-1), t_(k)]`` ``phi`` is linear and ``phi(t_(k-1)) < b``, so
   ``lam = t_(k-1) + (b - phi(t_(k-1))) (t_(k) - t_(k-1)) / (phi(t_(k)) - phi(t_(k-1)))`` solves
   ``phi(lam) = b`` exactly (up to rounding).
4. ``a* = clip(a0 + lam w, -1, 1)``.

Why this is the projection (KKT): the problem is a convex quadratic with linear constraints, so
KKT conditions are necessary and sufficient. With multiplier ``lam >= 0`` on ``w . a >= b``, the
Lagrangian ``||a - a0||^2 / 2 - lam (w . a - b)`` separates over coordinates and its minimiser
over the box is ``clip(a0_j + lam w_j, -1, 1)`` (a 1-D convex quadratic minimised on an interval:
the unconstrained minimiser clipped). Feasibility ``phi(lam) >= b`` and complementary slackness
``lam (phi(lam) - b) = 0`` hold by construction (``lam = 0`` with ``phi(0) >= b``, or
``phi(lam) = b``), so ``a*`` is the unique minimiser. Cost: ``O(m log m)`` per row, batched.
"""

from __future__ import annotations

import torch

__all__ = ["project_halfspace_box"]


def project_halfspace_box(a0: torch.Tensor, w: torch.Tensor, b: torch.Tensor
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Project ``a0 [B, m]`` onto ``{a in [-1, 1]^m : w . a >= b}`` (module docstring).

    Args: ``a0 [B, m]``, ``w [B, m]``, ``b [B]``, floating point (the work is in float64).
    Returns ``(a* [B, m] float64, lam [B] float64, feasible [B] bool)``; where ``feasible`` is
    False, ``a*`` is the box point maximising ``w . a`` (coordinate ``a0_j`` kept where
    ``w_j = 0``) and ``lam`` is ``inf``.
    """
    if a0.ndim != 2 or w.shape != a0.shape or b.shape != a0.shape[:1]:
        raise ValueError(f"need a0 [B, m], w [B, m], b [B]; got {tuple(a0.shape)}, "
                         f"{tuple(w.shape)}, {tuple(b.shape)}")
    a0 = a0.to(torch.float64).clamp(-1.0, 1.0)
    w = w.to(torch.float64)
    b = b.to(torch.float64)
    if not (torch.isfinite(w).all() and torch.isfinite(b).all()):
        raise ValueError("w and b must be finite")
    sgn = torch.sign(w)
    nz = w != 0
    t = torch.where(nz, (sgn - a0) / torch.where(nz, w, torch.ones_like(w)),
                    torch.full_like(w, float("inf"))).clamp(min=0.0)
    t_sorted, _ = torch.sort(t, dim=-1)
    # phi at 0 and at every finite breakpoint: [B, m + 1]
    knots = torch.cat([torch.zeros_like(b)[:, None], t_sorted], -1)
    finite_knots = torch.where(torch.isinf(knots), torch.zeros_like(knots), knots)
    pts = (a0[:, None, :] + finite_knots[:, :, None] * w[:, None, :]).clamp(-1.0, 1.0)
    phi = (pts * w[:, None, :]).sum(-1)
    # an infinite knot (w_j = 0) adds nothing beyond the last finite one: carry that phi forward
    sup = w.abs().sum(-1)
    phi = torch.where(torch.isinf(knots), sup[:, None], phi)
    phi0 = phi[:, 0]
    feasible = sup >= b
    ok0 = phi0 >= b
    reach = phi >= b[:, None]  # [B, m + 1], monotone in k
    k = torch.argmax(reach.to(torch.int8), dim=-1).clamp(min=1)  # first knot with phi >= b
    t_hi = finite_knots.gather(1, k[:, None])[:, 0]
    t_lo = finite_knots.gather(1, (k - 1)[:, None])[:, 0]
    p_hi = phi.gather(1, k[:, None])[:, 0]
    p_lo = phi.gather(1, (k - 1)[:, None])[:, 0]
    gap = torch.where(p_hi > p_lo, p_hi - p_lo, torch.ones_like(p_hi))
    lam = t_lo + (b - p_lo).clamp(min=0.0) * (t_hi - t_lo) / gap
    lam = torch.where(ok0, torch.zeros_like(lam), lam)
    out = (a0 + lam[:, None] * w).clamp(-1.0, 1.0)
    best = torch.where(nz, sgn, a0)
    out = torch.where(feasible[:, None], out, best)
    lam = torch.where(feasible, lam, torch.full_like(lam, float("inf")))
    return out, lam, feasible
