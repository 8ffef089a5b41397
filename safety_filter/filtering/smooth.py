"""Smooth mode: the smallest passing correction, acting a few steps early.

**smooth** (``mode="smooth", anticipate=2, hold=6``): switch mode that acts a little earlier
and replaces the backup by a smaller correction where one exists. With ``a0`` the clipped
agent action:

* anticipation: a row is acted on where switch mode acts (its one-step look-ahead fails) and
  also where ``a0``, held for ``anticipate`` more steps after the look-ahead, fails the pass
  test at one of them: ``V(x_j, T) <= delta + margin`` for ``x_1 = Phi(x, u(a0))``,
  ``x_{j+1} = Phi(x_j, u(a0))``, ``j = 2 .. anticipate + 1`` (reach: ``V(x_j, tau' - (j - 1)
  dt) >= delta - margin``), one batched value query per step. Rows it leaves alone keep the
  agent's action exactly (they pass the one-step check too). With ``anticipate = 0`` it acts
  on exactly switch mode's rows.
* on the rows acted on, with ``a_b`` switch mode's backup action (same plan, same ``tau``),
  the correction is the smallest change of ``a0`` whose look-ahead passes, and after which
  the agent's own action ``a0``, held for ``hold`` more steps, passes too:
  ``V(x_j, T) > delta + margin`` for ``x_1 = Phi(x, u(a))``, ``x_{j+1} = Phi(x_j, u(a0))``,
  ``j = 1 .. hold + 1`` (reach: ``V(x_j, tau' - (j - 1) dt) < delta - margin``). The hold
  keeps a correction from leaving the state where the agent's next action fails again at once.
* it is found by linearising the step closest to failing in the action,
  ``V(x_j(a)) ~ V(x_j(a_k)) + g . (a - a_k)`` (``g`` by autograd through the env's integrator
  times the network's gradient, :meth:`hold_value_gradient`), and projecting ``a0`` exactly
  onto that half-space intersected with ``[-1, 1]^m``
  (:func:`safety_filter.filtering.projection.project_halfspace_box`), aiming ``SMOOTH_SLACK`` inside;
  ``SMOOTH_ITERATIONS`` re-linearisations at the latest candidate;
* it is applied only if, as the float32 action the env receives, its nonlinear look-ahead
  passes and ``||a - a0|| <= ||a_b - a0||``; then the row's plan is dropped (as when the
  agent's action passes: the next state is inside ``{V > delta + margin}``, a valid start for
  a later plan). Otherwise the row gets ``a_b`` with switch mode's plan
  (``FilterInfo.fallback``); a row acted on by anticipation alone starts (or continues) its
  plan exactly as a failing row would.

What smooth mode guarantees (tested row by row against switch mode and an explicit roll of the
held action): every applied action either passes the same look-ahead check as switch mode or
is the verified backup plan, so it keeps switch mode's guarantee; where it acts on switch
mode's rows only (``anticipate = 0``) it changes exactly those actions, by no more than switch
mode. Why act early: the greedy Dubins3D demo agent drives head-on at the obstacle, and by the
step switch mode first acts, the state is deep enough in the band below ``delta + margin``
that the agent's action keeps failing for about a dozen steps of backup; acting one or two
steps earlier shortens those runs by more than the steps it adds. On 4,096 episodes (margin
0.02, the band's level; ``benchmarks/vector_filter_demo.py``) smooth mode changed 53,563
steps against switch mode's 57,313, with total change 92,434 against 102,454 (1.726 per
changed step against 1.788, 0.415 per step against 0.443), and no collision in either. Acting
early by itself (the backup on the anticipated rows, no corrections) changed 53,542 steps by
1.791 each; corrections without anticipation changed 57,313 steps, as many as switch mode
(``hold = 3``: the corrections fell on the last step of each run of backups); smaller holds
with anticipation ride the boundary and change more steps (``hold = 3``: 60,093).
"""

from __future__ import annotations

import torch

from safety_filter.filtering.info import FilterInfo
from safety_filter.filtering.projection import project_halfspace_box

__all__ = ["SMOOTH_ANTICIPATE", "SMOOTH_HOLD", "SMOOTH_ITERATIONS", "SMOOTH_SLACK", "SmoothMode"]

#: smooth mode's re-linearisations of the one-step look-ahead value (:class:`SmoothMode`)
SMOOTH_ITERATIONS = 3
#: smooth mode's default hold: agent steps after a correction that must pass too
SMOOTH_HOLD = 6
#: smooth mode's default anticipation: agent steps ahead, after the look-ahead, that must pass too
SMOOTH_ANTICIPATE = 2
#: smooth mode aims this far (relative to ``max(|level|, 1)``) inside the pass test's level
SMOOTH_SLACK = 1e-4


class SmoothMode:
    """Smooth mode of :class:`~safety_filter.filtering.core.SafetyFilter`: a mixin that reads the
    filter's system, value function, levels and primitives (the module docstring states the rule)."""

    # ------------------------------------------------------------------ smooth mode
    def hold_value_gradient(self, states: torch.Tensor, actions: torch.Tensor,
                            agent: torch.Tensor, hold: int, tau_next: torch.Tensor | float,
                            gradient: bool = True
                            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The look-ahead of ``actions`` for one step, then of the agent's ``agent`` held for
        ``hold`` more steps (actions in ``[-1, 1]``): ``(v [B, hold + 1], worst [B], g [B, m])``
        with ``v[:, j] = V(x_{j+1}, tau'_j)`` (avoid ``tau' = T``; reach ``tau'_j = clip(tau_next
        - j dt, 0, T)``), ``worst`` the index of the step closest to failing the pass test, and
        ``g = d v[:, worst] / d actions`` (the network's gradient at that state, through the
        integrator by autograd; float64; None when ``gradient`` is False: values only)."""
        avoid = self.system.mode == "avoid"
        av = actions.to(torch.float64).detach().requires_grad_(gradient)
        u_agent = self.control_of(agent)
        xs = []
        with torch.set_grad_enabled(gradient):
            x = self.lookahead(states.to(torch.float64), self.control_of(av))
            xs.append(x)
            for _ in range(hold):
                x = self.lookahead(x, u_agent)
                xs.append(x)
        vs, ps = [], []
        for j, xj in enumerate(xs):
            tj = self._tau_ahead(tau_next, j)
            with torch.no_grad():
                if gradient:
                    v, p = self.value_function.value_and_gradient(
                        xj.detach().to(torch.float32), tj)
                    ps.append(p.to(torch.float64))
                else:
                    v = self.value_function.value(xj.to(torch.float32), tj)
            vs.append(v.double())
        v = torch.stack(vs, -1)
        worst = (v if avoid else -v).argmin(-1)
        if not gradient:
            return v, worst, None
        outs = [ps[j] * (worst == j)[:, None] for j in range(len(xs))]
        (g,) = torch.autograd.grad(xs, av, grad_outputs=outs)
        return v, worst, g

    def _anticipated(self, nxt: torch.Tensor, a: torch.Tensor, tau_next: torch.Tensor | float
                     ) -> torch.Tensor:
        """``[B]`` bool: rows whose agent action ``a``, held for ``anticipate`` more steps after
        the look-ahead state ``nxt`` (``[B, n]``), fails the pass test at one of them (avoid
        ``V(x_j, T) <= delta + margin``; reach ``V(x_j, tau' - (j - 1) dt) >= delta - margin``,
        ``j = 2 .. anticipate + 1``): one value query of ``B`` rows per step."""
        out = torch.zeros(nxt.shape[0], dtype=torch.bool, device=nxt.device)
        if not self.anticipate:
            return out
        u = self.control_of(a)
        x = nxt
        with torch.no_grad():
            for j in range(1, int(self.anticipate) + 1):
                x = self.lookahead(x, u)
                out |= ~self.passes(self.value_function.value(x.to(torch.float32),
                                                              self._tau_ahead(tau_next, j)))
        return out

    def _tau_ahead(self, tau_next: torch.Tensor | float, j: int) -> torch.Tensor | float:
        """``tau`` of the look-ahead state ``j`` steps after the first: avoid ``T`` (the
        stationary set, ``tau_next`` itself); reach ``clip(tau_next - j dt, 0, T)``."""
        if self.system.mode == "avoid":
            return tau_next
        return (torch.as_tensor(tau_next, dtype=torch.float64) - j * self.dt).clamp(
            0.0, float(self.system.horizon))

    def _filter_smooth(self, states: torch.Tensor, a: torch.Tensor, tau_next: torch.Tensor | float,
                       t_left: torch.Tensor | None, elapsed: torch.Tensor
                       ) -> tuple[torch.Tensor, FilterInfo]:
        value, nxt = self.lookahead_value(states, self.control_of(a), tau_next)
        fail = ~self.passes(value)  # the rows switch mode acts on
        fail = fail | self._anticipated(nxt, a, tau_next)
        applied = a.clone()
        rows, started, tau, backup_tau, new_elapsed, restarted, expired = self._backup_plan(
            fail, elapsed, t_left, states)
        fallback = fail.clone()
        if rows.numel():
            backup = self.safe_action(states[rows], tau)  # switch mode's action on these rows
            x = states[rows]
            a0 = a[rows].to(torch.float64).clamp(-1.0, 1.0)
            tn = tau_next if not isinstance(tau_next, torch.Tensor) else tau_next[rows]
            sign = 1.0 if t_left is None else -1.0  # avoid: V' > level; reach: V' < level
            level = self.delta + sign * self.margin
            slack = SMOOTH_SLACK * max(abs(level), 1.0)
            r = rows.numel()
            ok = torch.zeros(r, dtype=torch.bool, device=a.device)
            best = a0.clone()
            hold = int(self.hold)
            cand = a0.clone()
            for _ in range(SMOOTH_ITERATIONS):
                todo = torch.nonzero(~ok).flatten()
                if not todo.numel():
                    break
                tt = tn if not isinstance(tn, torch.Tensor) else tn[todo]
                v_all, worst, g = self.hold_value_gradient(x[todo], cand[todo], a0[todo],
                                                           hold, tt)
                v_c = v_all.gather(1, worst[:, None])[:, 0]
                # sign (v_c + g . (a - cand)) >= sign level + slack: a half-space in a
                w = sign * g
                b = sign * level + slack - sign * v_c + (w * cand[todo]).sum(-1)
                proj, _, feasible = project_halfspace_box(a0[todo], w, b)
                cand[todo] = torch.where(feasible[:, None], proj, cand[todo])
                v_new, _, _ = self.hold_value_gradient(x[todo], cand[todo], a0[todo], hold,
                                                       tt, gradient=False)
                met = (sign * (v_new - level) > 0).all(-1) & feasible
                best[todo] = torch.where(met[:, None], cand[todo], best[todo])
                ok[todo] = met
            cand32 = best.to(torch.float32)
            # the look-ahead check on the action as applied (float32), as switch mode's
            check, _ = self.lookahead_value(x, self.control_of(cand32), tn)
            smaller = ((cand32.double() - a0).norm(dim=-1)
                       <= (backup.double() - a0).norm(dim=-1))
            take = ok & self.passes(check) & smaller  # a passing correction, no larger than
            act = torch.where(take[:, None], cand32, backup)  # switch mode's change
            applied[rows] = act
            kept = rows[take]
            fallback[kept] = False
            value[kept] = check[take].to(value.dtype)
            nan = float("nan")
            new_elapsed[kept] = nan  # a passing action drops the plan, as in switch mode
            backup_tau[kept] = nan
            restarted[kept] = False
            expired[kept] = False
        return applied, self._checked(states, elapsed, FilterInfo(
            active=fail, lookahead_value=value, backup_tau=backup_tau, agent_action=a,
            applied_action=applied, plan_elapsed=new_elapsed, fallback=fallback,
            infeasible=torch.zeros_like(fail), restarted=restarted, expired=expired))
