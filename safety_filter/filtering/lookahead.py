"""The filter's model of one env step: actions to controls, the look-ahead ``Phi(x, u, d)``, the
value the pass test reads (worst over the disturbance box's corners where there is one), and the
backup action: the optimal safe control ``u*(x, grad V)``, or on systems with a disturbance input
the sampled-data robust step (:meth:`Lookahead.robust_step`)."""

from __future__ import annotations

import itertools

import torch

from hj_envs.ops import TorchOps

__all__ = ["Lookahead", "corner_actions"]


def corner_actions(like: torch.Tensor) -> list[torch.Tensor]:
    """The corners of the action box ``[-1, 1]^m``, each expanded to ``like`` (``[R, m]``), in
    ``itertools.product`` order; only the two opposite corners ``-1`` and ``+1`` when
    ``2^m > 16``."""
    m = like.shape[1]
    corners = (itertools.product((-1.0, 1.0), repeat=m) if 2 ** m <= 16
               else ((-1.0,) * m, (1.0,) * m))
    return [torch.tensor(c, dtype=like.dtype, device=like.device).expand_as(like)
            for c in corners]


class Lookahead:
    """The step model of :class:`~safety_filter.filtering.core.SafetyFilter`: a mixin that reads
    the filter's system, value function, integrator, step and control bounds."""

    def control_of(self, actions: torch.Tensor) -> torch.Tensor:
        """Physical controls ``[B, m]`` (float64) for actions ``[B, m]``: clip to ``[-1, 1]``, then
        ``lo + (a + 1) / 2 * (hi - lo)`` (projected for non-box control sets, through NumPy)."""
        a = actions.to(torch.float64).clamp(-1.0, 1.0)
        lo = torch.as_tensor(self._lo, device=a.device)
        span = torch.as_tensor(self._hi - self._lo, device=a.device)
        u = lo + 0.5 * (a + 1.0) * span
        if not self._is_box:
            u = torch.as_tensor(self.system.control_set.project(u.cpu().numpy()),
                                dtype=torch.float64, device=a.device)
        return u

    def lookahead(self, states: torch.Tensor, controls: torch.Tensor,
                  disturbances: torch.Tensor | None = None) -> torch.Tensor:
        """``Phi(x, u, d)``: one env step with the env's integrator, ``[B, n], [B, m] (, [B, k])
        -> [B, n]`` in ``states``' dtype (no disturbance input when ``disturbances`` is None)."""
        s = list(states.unbind(-1))
        u = list(controls.to(states.dtype).unbind(-1))
        d = None if disturbances is None else list(disturbances.to(states.dtype).unbind(-1))
        for _ in range(self.substeps):
            s = self._integrate(self.system, s, u, self._h, TorchOps, d)
        return torch.stack([c if isinstance(c, torch.Tensor) else torch.full_like(states[:, 0], c)
                            for c in s], -1)

    def lookahead_value(self, states: torch.Tensor, controls: torch.Tensor,
                        tau: torch.Tensor | float) -> tuple[torch.Tensor, torch.Tensor]:
        """``(v [B], x' [B, n])``: the value the pass test reads at the look-ahead state.

        Without a disturbance input ``v = V(Phi(x, u), tau)``. With one (a box ``D``), the
        look-ahead must pass for the worst disturbance of the box over the step:
        ``v = min_{d in corners(D)} V(Phi(x, u, d), tau)`` (reach: ``max``), and ``x'`` is the
        state of the worst corner. The corners are exact for the linearisation
        ``V(Phi(x, u, d)) ~ V(Phi(x, u, 0)) + dt grad V . E d`` (linear in ``d``, so extreme at a
        vertex of the box); the error is second order in ``dt`` (tested against a dense search
        of the box). One value query of ``B * 2^k`` rows."""
        corners = self._corners
        if corners is None:
            nxt = self.lookahead(states, controls)
            with torch.no_grad():
                return self.value_function.value(nxt.to(torch.float32), tau), nxt
        c = corners.shape[0]
        b = states.shape[0]
        d = corners.to(states.device).repeat_interleave(b, 0)  # [C * B, k], corner-major
        nxt = self.lookahead(states.repeat(c, 1), controls.repeat(c, 1), d)
        tt = tau.repeat(c) if isinstance(tau, torch.Tensor) and tau.ndim else tau
        with torch.no_grad():
            v = self.value_function.value(nxt.to(torch.float32), tt).reshape(c, b)
        worst = v.argmin(0) if self.system.mode == "avoid" else v.argmax(0)
        rows = torch.arange(b, device=states.device)
        return v[worst, rows], nxt.reshape(c, b, -1)[worst, rows]

    def safe_action(self, states: torch.Tensor, tau: torch.Tensor | float) -> torch.Tensor:
        """``clip(2 (u - lo) / (hi - lo) - 1, -1, 1)`` with ``u`` the value policy's control
        (:meth:`~hj_envs.system.ControlAffineSystem.policy_control`, ``u*(x, grad V(x, tau))``
        unless the system has a nominal stabiliser):
        ``[B, n], [B] | float -> [B, m]`` float32 (one value-and-gradient call)."""
        return self.safe_action_and_gradient(states, tau)[0]

    def safe_action_and_gradient(self, states: torch.Tensor, tau: torch.Tensor | float
                                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(action [B, m], grad V(x, tau) [B, n])``: :meth:`safe_action` and the float32
        gradient it was computed from (one value-and-gradient call)."""
        x = states.to(torch.float32)
        t = torch.as_tensor(tau, device=x.device).to(torch.float32)
        with torch.no_grad():
            value, grad = self.value_function.value_and_gradient(x, t)
        action = self._policy_action(x, grad, value)
        if self.backup == "robust":
            action = self.robust_step(states, action, tau)
        return action, grad

    def robust_candidates(self, action: torch.Tensor) -> list[torch.Tensor]:
        """The actions the robust step compares (``[R, m]`` each): ``action`` (the optimal
        control's), the corners of ``[-1, 1]^m`` (:func:`corner_actions`) and the centre."""
        return [action, *corner_actions(action), torch.zeros_like(action)]

    def robust_step(self, states: torch.Tensor, action: torch.Tensor,
                    tau: torch.Tensor | float) -> torch.Tensor:
        """The sampled-data robust backup action, ``[R, n], [R, m], [R] | float -> [R, m]``:
        among :meth:`robust_candidates` (``a_0 = action`` first), the one with the best worst
        case one env step ahead,

            a = argmax_{a_i} min_{d in corners(D)} V(Phi(x, u(a_i), d), tau - dt)

        (reach: argmin of the max), ties to the earliest candidate. The env holds an action for a
        whole step while a disturbance may react within it; ``u*(x, grad V)`` is optimal for the
        continuous game (``dt -> 0``), this is the discrete-time game's one-step Bellman choice
        over a few actions, with the look-ahead's own worst case (:meth:`lookahead_value`, on
        every candidate of every row in one batch: one value query of ``(2 + 2^m) R 2^k``
        rows)."""
        cands = self.robust_candidates(action)
        c, r = len(cands), action.shape[0]
        if isinstance(tau, torch.Tensor) and tau.ndim:
            t_next = (tau.to(torch.float64) - self.dt).clamp(min=0.0).to(torch.float32).repeat(c)
        else:
            t_next = max(float(tau) - self.dt, 0.0)
        vals, _ = self.lookahead_value(states.repeat(c, 1), self.control_of(torch.cat(cands, 0)),
                                       t_next)
        vals = vals.reshape(c, r)
        best = vals.argmax(0) if self.system.mode == "avoid" else vals.argmin(0)
        return torch.stack(cands, 0)[best, torch.arange(r, device=action.device)]

    def _policy_action(self, x: torch.Tensor, grad: torch.Tensor, value: torch.Tensor
                            ) -> torch.Tensor:
        """The value policy's action (:meth:`~hj_envs.system.ControlAffineSystem.policy_control`)
        for float32 states ``[B, n]``, ``grad V [B, n]`` and ``V [B]``."""
        u = self.system.policy_control(x, value, grad).to(torch.float64)
        lo = torch.as_tensor(self._lo, device=u.device)
        hi = torch.as_tensor(self._hi, device=u.device)
        return (2.0 * (u - lo) / (hi - lo) - 1.0).clamp(-1.0, 1.0).to(torch.float32)
