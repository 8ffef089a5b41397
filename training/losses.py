"""DeepReach losses as pure functions (no state, no module); shapes in each docstring.

With time-to-go ``tau`` and ``V(x, 0) = l(x)``, the value of both the avoid and the reach tube
solves the Hamilton-Jacobi-Bellman variational inequality

    max( dV/dtau - H(x, dV/dx),  V - l(x) ) = 0,

where ``H(x, p) = max_u <p, f(x, u)>`` for avoid and ``min_u`` for reach (the system's
:meth:`~hj_envs.system.ControlAffineSystem.hamiltonian` chooses by mode). Derivation: in forward
time ``t = -tau`` the tube satisfies ``min(dV/dt + H, l - V) = 0``; substituting
``dV/dt = -dV/dtau`` and negating gives the form above. Check on the 2-D single integrator (reach,
``||u|| <= 1``): outside the tube ``V = ||x|| - tau - R`` has ``dV/dtau = -1`` and
``H = -||dV/dx|| = -1``, so the first term is 0 and ``V - l = -tau <= 0``
(``tests/test_training_losses.py`` asserts this numerically, and that ``+H`` does not vanish).

Non-uniqueness at kinks. The VI holds almost everywhere for functions other than the (viscosity)
value too. On the single integrator, ``V = ||x|| - tau - R`` (no clamp at ``-R``) has
``dV/dtau - H = 0`` and ``V - l = -tau <= 0`` at every ``x != 0``: a zero residual everywhere but
at the cone's apex, where it violates the viscosity condition (the subgradient ``p = 0`` gives
``dV/dtau - H(x, 0) = -1``). With the ``exact`` form this wrong function is ``N = const``, the
easiest thing a network can output, and training finds it. The loop therefore can add
``kink_points`` collocation points near the kinks of ``l`` (``training.sampling.kink_states``) at
which ``dV/dx`` is taken by central differences (about the minimal-norm subgradient at an apex),
so the residual there sees the viscosity condition.

State constraint (reach-avoid). A state-constrained reach system
(:attr:`~hj_envs.system.ControlAffineSystem.state_constrained`, e.g. the rocket, which must land
without leaving its position box) has the value
``V(x, tau) = min_u min_{s <= tau} max(l(x(s)), max_{r <= s} c(x(r)))`` with ``c <= 0`` allowed
(:meth:`~hj_envs.system.ControlAffineSystem.constraint`) and target ``max(l, c)``. It is ``>= c``
everywhere, and where ``V > c`` the constraint is inactive and the VI above holds; so

    min( max(dV/dtau - H, V - l),  V - c ) = 0

(``V = c`` where the constraint binds, and there the first term is ``>= 0``: waiting does not
help). Outside the constraint's reach the residual is the plain one.
"""

from __future__ import annotations

import torch

from hj_envs.system import ControlAffineSystem
from training.ordered import ordered_mean

__all__ = ["boundary_loss", "failure_ceiling_loss", "hjb_residual", "pde_loss", "reduce",
           "rollout_bound_loss"]


def hjb_residual(
    system: ControlAffineSystem,
    x: torch.Tensor,
    value: torch.Tensor,
    grad_x: torch.Tensor,
    dv_dtau: torch.Tensor,
    target: torch.Tensor | None = None,
) -> torch.Tensor:
    """Pointwise HJB-VI residual ``max(dV/dtau - H(x, dV/dx), V - l(x))``; for a
    state-constrained system ``min(that, V - c(x))`` (module docstring).

    Args:
        system: supplies ``H`` (mode-dependent) and ``l``.
        x: states ``[B, n]``. value: ``V(x, tau)`` ``[B]``. grad_x: ``dV/dx`` ``[B, n]``.
        dv_dtau: ``dV/dtau`` ``[B]``. target: ``l(x)`` ``[B]`` (computed when None).

    Returns:
        ``[B]``: zero where ``V`` solves the VI.
    """
    if value.shape != x.shape[:1] or dv_dtau.shape != x.shape[:1] or grad_x.shape != x.shape:
        raise ValueError(f"hjb_residual: shapes x {tuple(x.shape)}, value {tuple(value.shape)}, "
                         f"grad {tuple(grad_x.shape)}, dv_dtau {tuple(dv_dtau.shape)} disagree")
    lx = system.target(x) if target is None else target
    ham = system.hamiltonian(x, grad_x)
    r = torch.maximum(dv_dtau - ham, value - lx)
    cx = system.constraint(x)
    return r if cx is None else torch.minimum(r, value - cx.to(value.dtype))


def reduce(r: torch.Tensor, norm: str = "l1") -> torch.Tensor:
    """``mean |r|`` (``"l1"``, DeepReach's choice) or ``mean r^2`` (``"l2"``): ``[B] -> []``
    (:func:`ordered_mean`, so the loss does not depend on the thread count)."""
    if norm == "l1":
        return ordered_mean(r.abs())
    if norm == "l2":
        return ordered_mean(r * r)
    raise ValueError(f"unknown loss norm {norm!r}; known: 'l1', 'l2'")


def pde_loss(system: ControlAffineSystem, x: torch.Tensor, value: torch.Tensor,
             grad_x: torch.Tensor, dv_dtau: torch.Tensor, norm: str = "l1",
             target: torch.Tensor | None = None) -> torch.Tensor:
    """``reduce(hjb_residual(...))``: scalar ``[]``."""
    return reduce(hjb_residual(system, x, value, grad_x, dv_dtau, target), norm)


def boundary_loss(value0: torch.Tensor, target: torch.Tensor, norm: str = "l1") -> torch.Tensor:
    """Terminal-condition loss ``reduce(V(x, 0) - l(x))``: ``[B], [B] -> []`` (vanilla form)."""
    if value0.shape != target.shape:
        raise ValueError(f"boundary_loss: shapes {tuple(value0.shape)} and {tuple(target.shape)}")
    return reduce(value0 - target, norm)


def rollout_bound_loss(mode: str, value: torch.Tensor, cost: torch.Tensor,
                       norm: str = "l1") -> torch.Tensor:
    """One-sided loss between ``V(x_k, tau_k)`` and a rollout's cost-to-go ``J_k``: ``[B], [B] -> []``.

    ``J_k = min_{j >= k} l(x_j)`` along a trajectory of the value-induced policy from ``x_k`` with
    time-to-go ``tau_k``. The policy is one admissible control, so a *successful* rollout bounds the
    true value: avoid ``V*(x_k, tau_k) >= J_k > 0`` (the penalty is ``relu(J - V)``), reach
    ``V* <= J_k <= 0`` (``relu(V - J)``). A *failed* rollout says the induced policy fails from
    there; ``V`` is pulled to ``J``'s side (avoid ``relu(V - J)``, reach ``relu(J - V)``), so
    that the learned value agrees with what verification will find. Systems with a disturbance
    have no such bound (the rollout's disturbance is not a worst case); do not use it for them.
    """
    if value.shape != cost.shape:
        raise ValueError(f"rollout_bound_loss: shapes {tuple(value.shape)} and {tuple(cost.shape)}")
    if mode == "avoid":
        r = torch.where(cost > 0, torch.relu(cost - value), torch.relu(value - cost))
    elif mode == "reach":
        r = torch.where(cost <= 0, torch.relu(value - cost), torch.relu(cost - value))
    else:
        raise ValueError(f"mode must be 'avoid' or 'reach', got {mode!r}")
    return reduce(r, norm)


def failure_ceiling_loss(value: torch.Tensor, cost: torch.Tensor, ceiling: float,
                         norm: str = "l1") -> torch.Tensor:
    """The failed-rollout half of :func:`rollout_bound_loss` (avoid) with a ceiling ``c``:
    ``mean relu(V - max(J, c))``, ``[B], [B] -> []``. Where ``c <= J`` it is the plain pull to
    ``J``; a higher ``c`` stops the pull at ``c``: a state whose policy fails is pushed out of
    ``{V > c}`` and no further (``training.retraining.RefineConfig.failure_ceiling``). With ``c``
    between 0 and the certificate's level, the failing state leaves the certified set but not
    the learned one, so the learned set (and its IoU against a grid) shrinks less where the
    policy fails on truly safe states."""
    if value.shape != cost.shape:
        raise ValueError(f"failure_ceiling_loss: shapes {tuple(value.shape)} and "
                         f"{tuple(cost.shape)}")
    return reduce(torch.relu(value - torch.clamp(cost, min=float(ceiling))), norm)
