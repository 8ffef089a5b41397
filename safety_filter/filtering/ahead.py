"""Plan checks that run ahead of the plan: each running backup plan carries a simulation of its
own future (its *shadow*), advanced a few env steps per filter call, so that the plan is known
safe well before it gets there, at the cost of a few value-and-gradient calls per step.

Why: the synchronous plan check (:meth:`~safety_filter.filtering.plans.PlanChecks.check_plans`)
simulates ``H`` plan horizons (``H T / dt`` sequential value-and-gradient calls) on the step a
plan starts. Near the set's boundary an agent starts plans on most steps (its action passes, the
plan is dropped, the next action fails again), so on a batch some row starts a plan on nearly
every step and every step pays the whole simulation: on the 9-D MultiVehicleCollision env with
16 envs and a random agent, 193 ms per step against 20 ms without checks. The shadow spreads the
same simulation over the plan's own steps.

The rule (deterministic systems, ``plan_check=H``, ``plan_pace=r``; ``K = T / dt`` env steps per
plan horizon). For each row whose applied action is its backup plan, at plan step ``p`` (``p = 0``
where the plan starts; ``p`` counts env steps, ``p = K`` is the restart):

* the shadow holds the states ``x_p, x_{p+1}, .., x_h`` that the plan will reach if it keeps
  running, simulated exactly as :meth:`~safety_filter.filtering.plans.PlanChecks.plan_safe` does
  (the env's integrator and step, ``u*(x, grad V(x, T - (q mod K) dt))`` at plan step ``q``, a
  restart every ``K`` steps), up to its head ``h``;
* it is **valid** when the row's plan is the one it simulated: the plan continues
  (``plan_elapsed`` is the one the filter returned last call) and the row's state equals the
  shadow's state for this plan step (``|x - x_p| <= SHADOW_ATOL`` in every coordinate). A plan
  that starts, or a row whose state does not match (another caller, a disturbance, a reset),
  starts a new shadow at its state;
* every call advances the head by ``r`` steps (``ceil(SHADOW_BURST K)``, half a horizon, where
  the shadow starts), never past ``p + H K``: one batched value-and-gradient call per step of
  advance, for the rows that need it. With ``r >= 2`` the head reaches ``2 K`` by the time the
  plan reaches ``K``, so the horizon after a restart is simulated before the restart happens;
* a shadow that enters the target set (``l <= 0``) at its head ``h > p`` is a plan that will fail
  at step ``h`` if it keeps running: the rescue of the synchronous check runs at once, ``h - p``
  steps ahead of the failure (the first candidate action whose next state is out of the target
  and whose plan from there passes ``H`` horizons of synchronous simulation; ``rescued``); where
  none passes the backup stays (``plan_unsafe``) and the rescue is tried again on the next call;
* a plan that runs its horizon (``p = K``) restarts where its shadow has simulated the next
  horizon without failure (``restarted``, whether or not the state is certified); a plan whose
  shadow has not (an invalid shadow) is checked synchronously, as the synchronous check does.

What it adds, for a deterministic env whose step the filter simulates (the env's integrator and
``dt``): no plan reaches a restart without its next horizon simulated safe, and a failure
inside the first horizon is seen ``h - p`` steps ahead, where ``h - p`` grows by ``r - 1`` steps
per step of the plan (it is half a horizon on the step the plan starts; the synchronous check
sees the whole ``H`` horizons at once). The episode-long statement is therefore: every row keeps
a plan that is safe by computation for at least the steps its shadow has simulated, except the rows marked
``plan_unsafe``. Systems with a disturbance input keep the synchronous check (the state the env
reaches depends on the disturbance, so no single simulation is the plan's future).
"""

from __future__ import annotations

import math

import torch

from safety_filter.filtering.info import FilterInfo

__all__ = ["PLAN_PACE", "SHADOW_ATOL", "SHADOW_BURST", "PlanShadows"]

#: shadow steps per filter call (the default ``plan_pace``)
PLAN_PACE = 2
#: a row's state matches its shadow when every coordinate is within this of the shadow's state
SHADOW_ATOL = 1e-6
#: the part of a plan horizon a new shadow simulates on the step its plan starts
SHADOW_BURST = 0.5


class PlanShadows:
    """The shadow plan checks of :class:`~safety_filter.filtering.core.SafetyFilter` (module
    docstring): a mixin that keeps one shadow per row id (``SafetyFilter.filter``'s ``row_ids``,
    by default the position in the batch)."""

    def _shadow_buffers(self, states: torch.Tensor, slots: int) -> dict:
        """The shadow buffers (one slot per row id, at least ``slots``) for states like
        ``states`` (``[B, n]``); new (no slot with a shadow) when the state width, dtype or
        device changed, grown (keeping the slots) when more slots are needed."""
        n = states.shape[1]
        width = (self.plan_check + 1) * self.plan_steps() + 1
        sh = getattr(self, "_shadows", None)
        if sh is not None and sh["traj"].shape[0] < slots and sh["traj"].shape[1:] == (width, n):
            grow = slots - sh["traj"].shape[0]
            for key, fill in (("traj", float("nan")), ("head", 0), ("failed", False),
                              ("live", False), ("next_elapsed", float("nan"))):
                v = sh[key]
                sh[key] = torch.cat([v, torch.full((grow, *v.shape[1:]), fill, dtype=v.dtype,
                                                   device=v.device)])
        b = max(slots, 1)
        if (sh is None or sh["traj"].shape[1:] != (width, n) or sh["traj"].dtype != states.dtype
                or sh["traj"].device != states.device):
            dev = states.device
            sh = self._shadows = {
                "traj": torch.full((b, width, n), float("nan"), dtype=states.dtype, device=dev),
                "head": torch.zeros(b, dtype=torch.long, device=dev),
                "failed": torch.zeros(b, dtype=torch.bool, device=dev),
                "live": torch.zeros(b, dtype=torch.bool, device=dev),
                "next_elapsed": torch.full((b,), float("nan"), dtype=torch.float64, device=dev),
            }
        return sh

    def reset_shadows(self) -> None:
        """Forget every shadow (the next call starts new ones for the rows on a plan)."""
        self._shadows = None

    @property
    def shadow_counts(self) -> dict:
        """Counts since the filter was built: ``started`` (shadows begun where a plan starts),
        ``lost`` (continuing plans whose shadow did not match: the plan is not the one it
        simulated, or the state is not the one it predicted; a new shadow starts there),
        ``matched`` (continuing plans whose shadow matched), ``steps`` (shadow row-steps
        simulated), ``rescue_calls`` (filter calls that ran a rescue)."""
        counts = getattr(self, "_shadow_counts", None)
        if counts is None:
            counts = self._shadow_counts = dict.fromkeys(
                ("started", "lost", "matched", "steps", "rescue_calls"), 0)
        return counts

    def _advance_shadows(self, sh: dict, rows: torch.Tensor, target: torch.Tensor) -> None:
        """Advance the shadows of ``rows`` (``[R]``) until their head reaches ``target`` (``[R]``)
        or they fail: one batched value-and-gradient call per step, on the rows still short."""
        k_plan, horizon = self.plan_steps(), float(self.system.horizon)
        while rows.numel():
            short = (sh["head"][rows] < target) & ~sh["failed"][rows]
            rows, target = rows[short], target[short]
            if not rows.numel():
                break
            head = sh["head"][rows]
            x = sh["traj"][rows, head]
            tau = (horizon - (head % k_plan).to(torch.float64) * self.dt).clamp(min=0.0)
            a, _ = self.safe_action_and_gradient(x, tau)
            x1 = self.lookahead(x, self.control_of(a))
            with torch.no_grad():
                out = self.system.target(x1) > 0
            sh["traj"][rows, head + 1] = x1
            sh["head"][rows] = head + 1
            sh["failed"][rows] = ~out
            self.shadow_counts["steps"] += int(rows.numel())

    def check_plans_ahead(self, states: torch.Tensor, elapsed: torch.Tensor, info: FilterInfo
                          ) -> FilterInfo:
        """Shadow plan checks on one filtered batch (module docstring; ``info`` is updated in
        place). ``states [B, n]``: the rows' states before this step; ``elapsed [B]``: the
        ``plan_elapsed`` the caller passed (NaN: no plan)."""
        ids = getattr(self, "_row_ids", None)
        b = states.shape[0]
        if ids is None:
            ids = torch.arange(b, device=states.device)
        sh = self._shadow_buffers(states, int(ids.max()) + 1 if b else 0)
        k_plan, h_max = self.plan_steps(), self.plan_check * self.plan_steps()
        on_plan = torch.isfinite(info.backup_tau)
        off = ids[~on_plan]  # rows off a plan drop their shadow
        sh["live"][off] = False
        sh["failed"][off] = False
        sh["next_elapsed"][off] = float("nan")
        rows = torch.nonzero(on_plan).flatten()  # batch rows on a plan (states, info)
        if not rows.numel():
            return info
        slot = ids[rows]  # their shadow slots (sh)
        el = elapsed[rows]
        fresh = torch.isnan(el)
        p = torch.where(fresh, torch.zeros_like(el), el / self.dt).round().long()
        # a continuing plan's shadow is valid when the plan is the one it simulated and the state
        # is the one it predicted for this plan step
        same = (sh["live"][slot] & ~fresh & (el == sh["next_elapsed"][slot])
                & (p <= sh["head"][slot]))
        if same.any():
            pred = sh["traj"][slot[same], p[same]]
            same[same.clone()] = ((pred - states[rows[same]]).abs() <= SHADOW_ATOL).all(dim=-1)
        # a plan that ran its horizon: its shadow restarts with it (shift by K)
        at_end = same & (p >= k_plan)
        if at_end.any():
            r = slot[at_end]
            sh["traj"][r, :-k_plan] = sh["traj"][r, k_plan:].clone()
            sh["traj"][r, -k_plan:] = float("nan")
            sh["head"][r] -= k_plan
            p[at_end] -= k_plan
        # new shadows: plans that start, and rows whose shadow does not match
        new = ~same
        counts = self.shadow_counts
        counts["started"] += int(fresh.sum())
        counts["lost"] += int((new & ~fresh).sum())
        counts["matched"] += int(same.sum())
        ended = info.expired[rows] | info.restarted[rows]
        if new.any():
            r = slot[new]
            # at the plan's own step: 0 where it starts or restarts now (an expired plan runs
            # u*(x, grad V(x, T)), plan step 0's control), else the step it has reached
            p[new] = torch.where(fresh | ended, torch.zeros_like(p), p)[new]
            sh["traj"][r] = float("nan")
            sh["traj"][r, p[new]] = states[rows[new]]
            sh["head"][r] = p[new]
            sh["failed"][r] = self.system.target(states[rows[new]]) <= 0
            sh["live"][r] = True
        # expired rows without a valid shadow: the synchronous check decides now (its rule)
        sync = new & ended
        if sync.any():
            r = slot[sync]
            self._advance_shadows(sh, r, torch.full_like(r, h_max))
        pace = int(self.plan_pace)
        burst = max(pace, math.ceil(SHADOW_BURST * k_plan))
        target = torch.minimum(sh["head"][slot] + torch.where(new, burst, pace), p + h_max)
        self._advance_shadows(sh, slot, target)
        # a plan at its restart: restarts where the shadow covers the next horizon
        covered = ~sh["failed"][slot] & (sh["head"][slot] >= p + k_plan)
        revive = rows[ended & covered & info.expired[rows]]
        info.expired[revive] = False
        info.restarted[revive] = True
        info.plan_elapsed[revive] = self.dt
        # shadows that fail ahead (and expired plans whose next horizon is not covered): rescue
        bad = sh["failed"][slot] | (info.expired[rows] & ~covered)
        if bad.any():
            counts["rescue_calls"] += 1
            self._rescue_rows(states, rows[bad], info)
            saved = bad & info.rescued[rows]
            sh["live"][slot[saved]] = False
            sh["failed"][slot[saved]] = False
        # the plan_elapsed the next call must pass back for the shadow to stay valid
        nxt = info.plan_elapsed[rows]
        sh["next_elapsed"][slot] = torch.where(sh["live"][slot], nxt, torch.full_like(nxt,
                                                                                     float("nan")))
        sh["live"][slot] &= torch.isfinite(nxt)
        return info
