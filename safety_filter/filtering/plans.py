"""Plan checks: simulate each backup plan as it starts, and rescue the rows whose plan fails.

**plan checks** (``plan_check=H``, avoid filters, any mode): every backup plan is simulated
as it starts, at the env's step and integrator, for ``H`` plan horizons with a restart after
each (:meth:`PlanChecks.plan_safe`); a plan that fails gets a rescue action whose next
state's plan passes (:meth:`PlanChecks.check_plans`).

**Under a disturbance** (a system with a disturbance box) a plan passes only if it passes against
every member of a plan adversary family, each simulated separately: the disturbance's best
response to the learned value at every step, ``d*(x, grad V(x, tau))``; each corner of the box
held for the whole plan; and :data:`PLAN_RANDOM_SIGNALS` seeded random bang-bang signals
(:func:`safety_filter.verification.rollout.random_signals`, period :data:`PLAN_SIGNAL_PERIOD`,
seed 0, the family the shipped certificates name, restarted with every plan). The certificate's
per-state falsifier is not run (a search per plan start would cost hundreds of rollouts); the
check is a computation against these members, not a worst case over all signals. A rescue
action passes only if, for every corner of the box over its step, the next state is out of the
target and its plan passes.
"""

from __future__ import annotations

import math

import torch

from safety_filter.filtering.info import FilterInfo
from safety_filter.filtering.lookahead import corner_actions

__all__ = ["PLAN_EXPIRY_RTOL", "PLAN_RANDOM_SIGNALS", "PLAN_SIGNAL_PERIOD", "PlanChecks"]

#: a plan has run its horizon when ``elapsed >= T * (1 - PLAN_EXPIRY_RTOL)`` (rounding of ``s + dt``)
PLAN_EXPIRY_RTOL = 1e-9
#: random bang-bang signals in the plan adversary family (systems with a disturbance input)
PLAN_RANDOM_SIGNALS = 4
#: their switching period in seconds
PLAN_SIGNAL_PERIOD = 0.1


class PlanChecks:
    """Plan checks of :class:`~safety_filter.filtering.core.SafetyFilter`: a mixin that reads the
    filter's system, value function, levels and primitives (the module docstring states the rule)."""

    # ------------------------------------------------------------------ plan checks
    def plan_steps(self) -> int:
        """``K``: env steps of one backup plan (``s = 0, dt, ..`` until ``s >= T``)."""
        return max(1, math.ceil(float(self.system.horizon) / self.dt * (1.0 - PLAN_EXPIRY_RTOL)))

    def plan_safe(self, states: torch.Tensor, horizons: int | None = None) -> torch.Tensor:
        """``[R, n] -> [R]`` bool: the backup plan started at ``states`` (``s = 0``) stays out of
        the target for ``horizons`` plan horizons (default ``plan_check``), simulated exactly as
        the filter would run it: at each of ``K = plan_steps()`` env steps the action
        :meth:`safe_action` at ``tau = T - k dt``, one env step by :meth:`lookahead` (the env's
        integrator and step, in ``states``' dtype), and ``l(x_k) > 0`` at every step (the env's
        own failure test); after ``K`` steps the plan restarts at ``s = 0`` (as the filter
        restarts a plan that ran its horizon). ``R`` value-and-gradient calls per step."""
        h = int(self.plan_check if horizons is None else horizons)
        with torch.no_grad():
            ok = self.system.target(states) > 0
            if self._corners is None:
                return ok & self._plan_rollout(states, h, None)
            for adversary in self.plan_adversaries(states.dtype, states.device):
                live = torch.nonzero(ok).flatten()
                if not live.numel():
                    break
                ok[live] = self._plan_rollout(states[live], h, adversary)
        return ok

    def plan_adversaries(self, dtype=torch.float64, device=None) -> list:
        """The plan adversary family (module docstring): functions ``(k, x, grad) -> d [R, k]``
        of the plan's step ``k``, the states and ``grad V`` there; empty without a disturbance."""
        if self._corners is None:
            return []
        from safety_filter.verification.rollout import RolloutConfig, random_signals

        system = self.system
        # in the states' dtype: a float32 corner (0.1 -> 0.10000000149) would leave the box
        members = [lambda k, x, grad: system.optimal_disturbance(x, grad.to(x.dtype))]
        for c in self._corners.to(device=device, dtype=dtype):
            members.append(lambda k, x, grad, c=c: c.expand(x.shape[0], -1))
        signals = getattr(self, "_plan_signals", None)
        if signals is None:  # the same seeded signals for every plan: drawn once per filter
            signals = self._plan_signals = random_signals(
                system, RolloutConfig(random_signals=PLAN_RANDOM_SIGNALS,
                                      signal_period=PLAN_SIGNAL_PERIOD))
        pieces = signals.shape[1]
        for sig in signals.to(device=device, dtype=dtype):
            def member(k, x, grad, sig=sig):
                p = min(int(math.floor(k * self.dt / PLAN_SIGNAL_PERIOD + 1e-9)), pieces - 1)
                return sig[p].expand(x.shape[0], -1)
            members.append(member)
        return members

    def _plan_rollout(self, states: torch.Tensor, h: int, adversary) -> torch.Tensor:
        """``[R]`` bool: the plan from ``states`` stays out of the target for ``h`` horizons
        (``adversary``: the disturbance, a plan adversary member, or None for none)."""
        k_plan, horizon = self.plan_steps(), float(self.system.horizon)
        ok = torch.ones(states.shape[0], dtype=torch.bool, device=states.device)
        idx = torch.arange(states.shape[0], device=states.device)
        x = states
        for k in range(k_plan * h):
            if not idx.numel():
                break
            tau = max(horizon - (k % k_plan) * self.dt, 0.0)
            a, grad = self.safe_action_and_gradient(x, tau)
            d = None if adversary is None else adversary(k % k_plan, x, grad)
            x = self.lookahead(x, self.control_of(a), d)
            out = self.system.target(x) > 0
            ok[idx[~out]] = False
            x, idx = x[out], idx[out]
        return ok

    def rescue_candidates(self, backup: torch.Tensor) -> list[torch.Tensor]:
        """Actions tried, in order, where a plan fails its simulation: the backup action itself
        (``[R, m]``), then the corners of ``[-1, 1]^m``
        (:func:`~safety_filter.filtering.lookahead.corner_actions`)."""
        return [backup, *corner_actions(backup)]

    def check_plans(self, states: torch.Tensor, elapsed: torch.Tensor, info: FilterInfo
                    ) -> FilterInfo:
        """Plan checks on one filtered batch (``plan_check > 0``; ``info`` is updated in place).

        The rows where a plan starts now (a backup applied with no plan before, a restart, or a
        plan that ran out outside the certified set) are simulated from the current state
        (:meth:`plan_safe`, ``plan_check`` horizons). A passing plan runs as usual; where it ran
        out outside the certified set it restarts (``restarted``) instead of running without a
        guarantee. Where the plan fails, the first of :meth:`rescue_candidates` whose next state
        is out of the target and whose plan from there passes its simulation is applied instead
        (``rescued``; the plan is dropped, so the next step starts a checked plan if the agent's
        action fails again); if none passes, the backup stays, a best effort (``plan_unsafe``).
        What it adds to the certificate: for a deterministic env (no disturbance input) the
        simulation is the trajectory the filter will follow if the agent's actions keep failing,
        so each plan it starts is safe for ``plan_check`` horizons by computation, state by state,
        where the certificate bounds the failing fraction of the set by volume only."""
        fresh = torch.isfinite(info.backup_tau) & (torch.isnan(elapsed) | info.restarted
                                                   | info.expired)
        rows = torch.nonzero(fresh).flatten()
        if not rows.numel():
            return info
        x = states[rows]
        ok = self.plan_safe(x)
        # ran out outside the set, but its plan passes: a restart. Its action is already
        # u*(x, grad V(x, T)) (the expired rule's tau = T), the restarted plan's first action.
        revive = rows[ok & info.expired[rows]]
        info.expired[revive] = False
        info.restarted[revive] = True
        info.plan_elapsed[revive] = self.dt
        bad = rows[~ok]
        if bad.numel():
            self._rescue_rows(states, bad, info)
        return info

    def _rescue_rows(self, states: torch.Tensor, bad: torch.Tensor, info: FilterInfo) -> None:
        """Rescue the rows ``bad`` (``[R]``) whose plan fails: apply the first of
        :meth:`rescue_candidates` that :meth:`_rescue_passes`, drop the plan and mark the row
        ``rescued``; rows where none passes keep the backup and are marked ``plan_unsafe``."""
        # every candidate of every row in one batch (one simulation instead of one per
        # candidate); the first passing candidate of each row is applied, as if tried in order
        cands = self.rescue_candidates(info.applied_action[bad])
        r = bad.numel()
        xs = states[bad].repeat(len(cands), 1)
        us = self.control_of(torch.cat(cands, 0))
        good = self._rescue_passes(xs, us).reshape(len(cands), r)
        done = good.any(0)
        first = good.to(torch.int8).argmax(0)  # the first True per row (0 where none)
        pick = torch.stack(cands, 0)[first, torch.arange(r, device=states.device)]
        info.applied_action[bad[done]] = pick[done]
        nan = float("nan")
        saved = bad[done]
        info.rescued[saved] = True
        info.plan_elapsed[saved] = nan
        info.backup_tau[saved] = nan
        info.restarted[saved] = False
        info.expired[saved] = False
        info.plan_unsafe[bad[~done]] = True

    def _rescue_passes(self, states: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """``[R]`` bool: the next state is out of the target and its plan passes, for every
        corner of the disturbance box over the step (the one next state without one)."""
        corners = [None] if self._corners is None else list(self._corners)
        good = torch.ones(states.shape[0], dtype=torch.bool, device=states.device)
        for c in corners:
            live = torch.nonzero(good).flatten()
            if not live.numel():
                break
            d = None if c is None else c.to(states.device).expand(live.numel(), -1)
            x1 = self.lookahead(states[live], controls[live], d)
            with torch.no_grad():
                fine = self.system.target(x1) > 0
            if fine.any():
                fine[fine.clone()] = self.plan_safe(x1[fine])
            good[live] = fine
        return good

    def _checked(self, states: torch.Tensor, elapsed: torch.Tensor, info: FilterInfo
                 ) -> FilterInfo:
        if not self.plan_check:
            return info
        if self._corners is None and self.plan_pace:
            return self.check_plans_ahead(states, elapsed, info)
        return self.check_plans(states, elapsed, info)
