"""Barrier mode: a control-barrier-function projection of the agent's action on the learned value.

**barrier** (``mode="barrier", gamma=...``): the smallest change of the (clipped) agent action
``a0`` that keeps a control-barrier-function condition on the learned ``V``, then the switching
rule's look-ahead check on the result. With ``h`` the barrier:

* avoid, ``h(x) = V(x, T) - delta - margin`` (stationary: the safe set ``{V(x, T) > delta}``
  does not move, so ``dV/dt = grad_x V(x, T) . (f(x) + G(x) u)`` exactly, no ``tau`` term).
  Condition ``dh/dt >= -gamma h``, i.e. ``dV/dt >= -gamma (V - delta - margin)``.
* reach, the reach set ``{V(x, tau) < delta}`` with ``tau = clip(time_left, 0, T)`` running
  down at rate 1: ``h(x, t) = delta - margin - V(x, tau)``, so ``dV/dt = grad_x V . (f + G u)
  - dV/dtau`` and ``dh/dt >= -gamma h`` reads ``dV/dt <= -gamma (V - delta + margin)``.
  ``dV/dtau`` comes from the value function's ``value_gradient_dtau(x, tau)`` where it has
  one (the DeepReach networks, :class:`training.NeuralValueFunction`: exact, from the same
  pass as ``V`` and ``grad V``); otherwise (the bare contract exposes only ``value`` and
  ``gradient``) it is a one-sided finite difference of ``V`` in ``tau``
  (``(V(x, tau) - V(x, tau'))/(tau - tau')``, ``tau' = tau - k`` or ``tau + k`` inside
  ``[0, T]``, ``k = T / 100``; with float32 values its rounding is about ``1e-7 / k``). The
  HJB relation ``dV/dtau = min(0, H(x, grad V))`` is not used: it holds for a learned ``V``
  only up to the training residual, and not where the obstacle term of the variational
  inequality is active.

With ``u = c + D a`` (``c = (lo + hi) / 2``, ``D = diag((hi - lo) / 2)``, box control sets
only) the condition is the half-space ``w . a >= b`` with, avoid,
``w = D G^T p``, ``b = -gamma h - p . f - (G^T p) . c`` (``p = grad_x V``), and for reach
``w = -D G^T p``, ``b = p . f + (G^T p) . c - dV/dtau + gamma (V - delta + margin)``. The
applied action is the exact Euclidean projection of ``a0`` onto that half-space intersected
with ``[-1, 1]^m`` (:func:`safety_filter.filtering.projection.project_halfspace_box`: sort-based
breakpoint search on ``clip(a0 + lam w, -1, 1)``, exact by the KKT conditions). Rows where no
action in the box meets the condition (``info.infeasible``), and rows whose projected action
fails the switching look-ahead check, get the switching backup plan (``info.fallback``).

What barrier mode guarantees: the barrier condition is on the *learned* ``V``; it is not what
the certificate verified (the certificate covers the backup plan's rollouts, not trajectories
that keep ``dV/dt >= -gamma h``), so the projection by itself carries no verified guarantee.
The safety net does: every applied action either passes the same look-ahead check as
``"switch"`` mode or is the verified backup plan, so barrier mode keeps switch mode's
guarantee and only changes which passing action is applied. It acts before switch mode would
(where ``h`` falls fast), so it changes more steps, each by less (Dubins3D demo, margin 0.02,
``gamma = 5/s``: 75,641 changed steps at 1.388 per changed step, switch 57,313 at 1.788).
"""

from __future__ import annotations

import torch

from hj_envs.system import _stack
from safety_filter.filtering.info import FilterInfo
from safety_filter.filtering.projection import project_halfspace_box

__all__ = ["DEFAULT_GAMMA_DT", "BarrierMode"]

#: barrier mode's default ``gamma * dt`` (``gamma = DEFAULT_GAMMA_DT / dt``)
DEFAULT_GAMMA_DT = 0.25


class BarrierMode:
    """Barrier mode of :class:`~safety_filter.filtering.core.SafetyFilter`: a mixin that reads the
    filter's system, value function, levels and primitives (the module docstring states the rule)."""

    # ------------------------------------------------------------------ barrier mode
    def barrier_halfspace(self, states: torch.Tensor, tau: torch.Tensor | float
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The barrier condition as a half-space in the action (class docstring):
        ``states [B, n]``, ``tau`` (``T`` for avoid; ``[B]`` time-to-go for reach) ->
        ``(w [B, m], b [B], V(x, tau) [B], grad_x V [B, n])`` (``w``, ``b`` float64; ``V`` and its
        gradient in the value dtype), so that ``w . a >= b`` is ``dh/dt >= -gamma h``."""
        x = states.to(torch.float32)
        t = torch.as_tensor(tau, device=x.device).to(torch.float32)
        avoid = self.system.mode == "avoid"
        dv_dtau = torch.zeros(x.shape[0], dtype=torch.float64, device=x.device)
        exact_dtau = hasattr(self.value_function, "value_gradient_dtau")
        with torch.no_grad():
            if not avoid and exact_dtau:
                v, grad, dv = self.value_function.value_gradient_dtau(x, t)
                dv_dtau = dv.to(torch.float64)
            else:
                v, grad = self.value_function.value_and_gradient(x, t)
        if not avoid and not exact_dtau:
            horizon = float(self.system.horizon)
            k = horizon / 100.0
            t64 = torch.as_tensor(tau, dtype=torch.float64, device=x.device).expand(x.shape[0])
            other = torch.where(t64 - k >= 0.0, t64 - k, (t64 + k).clamp(max=horizon))
            with torch.no_grad():
                v_other = self.value_function.value(x, other.to(torch.float32))
            dt_ = t64.to(torch.float32).double() - other.to(torch.float32).double()
            dv_dtau = (v.double() - v_other.double()) / dt_
        x64, p = states.to(torch.float64), grad.to(torch.float64)
        p_f, p_g, _ = self.system._input_directions(x64, p)
        pf = torch.as_tensor(p_f, dtype=torch.float64, device=x.device).expand(x.shape[0])
        pg = _stack(p_g, x64)  # G^T p: [B, m]
        lo = torch.as_tensor(self._lo, device=x.device)
        hi = torch.as_tensor(self._hi, device=x.device)
        center, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        drift = pf + (pg * center).sum(-1) - dv_dtau  # dV/dt at a = 0
        gamma = float(self.gamma)
        if avoid:
            w = pg * half
            b = -gamma * (v.double() - self.delta - self.margin) - drift
        else:
            w = -pg * half
            b = drift + gamma * (v.double() - self.delta + self.margin)
        return w, b, v, grad

    def _filter_barrier(self, states: torch.Tensor, a: torch.Tensor, tau_next: torch.Tensor | float,
                       t_left: torch.Tensor | None, elapsed: torch.Tensor
                       ) -> tuple[torch.Tensor, FilterInfo]:
        horizon = float(self.system.horizon)
        avoid = t_left is None
        tau_now = horizon if avoid else t_left.clamp(0.0, horizon)
        w, b, v_now, grad = self.barrier_halfspace(states, tau_now)
        projected, lam, feasible = project_halfspace_box(a, w, b)
        moved = feasible & (lam > 0)
        proposal = torch.where(moved[:, None], projected.to(torch.float32), a)
        value, _ = self.lookahead_value(states, self.control_of(proposal), tau_next)
        fallback = ~feasible | ~self.passes(value)
        applied = proposal.clone()
        rows, started, tau, backup_tau, new_elapsed, restarted, expired = self._backup_plan(
            fallback, elapsed, t_left, states)
        if rows.numel():
            # the barrier's gradient is the backup's where the backup's tau is the barrier's (a
            # new or restarted avoid plan or an expired one, tau = T; reach, tau = time left):
            # only running plans need a query
            fresh = ((started[rows] == 0.0) | expired[rows] if avoid
                     else torch.ones_like(rows, dtype=torch.bool))
            x_rows = states[rows].to(torch.float32)
            act = torch.empty((rows.numel(), a.shape[1]), dtype=torch.float32, device=a.device)
            if fresh.any():
                act[fresh] = self._policy_action(x_rows[fresh], grad[rows[fresh]],
                                                      v_now[rows[fresh]])
            if (~fresh).any():
                act[~fresh] = self.safe_action(states[rows[~fresh]], tau[~fresh])
            applied[rows] = act
        return applied, self._checked(states, elapsed, FilterInfo(
            active=moved | fallback, lookahead_value=value, backup_tau=backup_tau,
            agent_action=a, applied_action=applied, plan_elapsed=new_elapsed, fallback=fallback,
            infeasible=~feasible, restarted=restarted, expired=expired))
