"""The batched safety-filter core: the switching rule of
:class:`~safety_filter.integrations.wrapper.SafetyFilterWrapper` on ``B`` rows at once, with no Gymnasium
in it,
and beside it a smooth mode (the smallest passing correction, acting a few steps early) and a
barrier mode (control-barrier-function projection) (:class:`SafetyFilter`).

The switching rule (``mode="switch"``; with an explicit ``margin`` bit for bit the single
wrapper's). For each row ``i`` with state ``x_i`` (``[n]``), agent action ``a_i`` (``[m]``, in ``[-1, 1]``
after clipping) and the env's step ``dt``:

* look-ahead: ``x'_i = Phi(x_i, u(a_i))``, the env's integrator (``substeps`` steps of
  ``dt / substeps``, zero-order hold) with ``u(a) = lo + (clip(a, -1, 1) + 1) / 2 * (hi - lo)``
  (projected onto the control set when it is not a box);
* value: ``v_i = V(x'_i, tau'_i)`` with ``tau'_i = T`` (avoid) or
  ``tau'_i = clip(time_left_i - dt, 0, T)`` (reach): one batched query for all rows;
* pass: avoid ``v_i > delta + margin``, reach ``v_i < delta - margin``; a row that passes applies
  its agent action unchanged and drops its plan (``plan_elapsed_i = NaN``);
* backup (rows that fail): avoid starts a plan at ``s = 0`` when the row has none, applies
  ``u*(x_i, grad V(x_i, tau_i))`` with ``tau_i = max(T - s_i, 0)`` and then advances
  ``s_i <- s_i + dt`` (the time-varying policy from the last state that passed); reach uses
  ``tau_i = clip(time_left_i, 0, T)``. One batched value-and-gradient call for those rows only.
  The control is mapped back to an action, ``clip(2 (u - lo) / (hi - lo) - 1, -1, 1)``.
* plan restart (avoid): a running plan whose elapsed time has reached the horizon
  (``s_i >= T``, :meth:`SafetyFilter.plan_expired`) has used up its guarantee. If the row's
  current state lies in the certified set, ``V(x_i, T) > delta`` (:meth:`SafetyFilter.certified`,
  one value query for those rows only), the plan restarts from it: ``s_i = 0``, ``tau_i = T``,
  a fresh guarantee of ``T`` from a state the certificate covers (``FilterInfo.restarted``).
  If it does not, nothing is certified from there (``FilterInfo.expired``): the row applies the
  longest-horizon optimal control of the learned value, ``u*(x_i, grad V(x_i, T))``
  (``backup_tau = T``), a best effort with no guarantee, and repeats the check on every later
  step (``s_i`` keeps growing past ``T``), so a certified plan restarts as soon as the state is
  back in the set. Why ``tau = T`` and not ``tau = 0`` (the optimal control for the obstacle term
  ``l`` alone, the rule before): on 4,096 greedy 9-D episodes (margin 0.02, the band's level)
  2,465 episodes reached a plan that had run out outside the set; 5 of them collided under
  ``tau = 0``, 2 under ``tau = T`` (``benchmarks/results/vector_filter_demo.json``,
  ``filtered_margin_0.02`` against ``expired_plan_tau0_margin_0.02``); ``l`` only looks at the
  distance now. With plan checks (``plan_check > 0``, :meth:`SafetyFilter.check_plans`) a plan
  that ran out restarts wherever its simulation passes, and none collided.

``delta`` is the certificate's level, or the band-specific level when the certificate (or the
``band`` given) carries one, as the single-env wrapper chooses it.

Defaults, the same at every entry point (:class:`SafetyFilter`, :meth:`SafetyFilter.for_env`,
the single and vector wrappers, :func:`~safety_filter.integrations.sb3.filtered_vec_env`,
``train_agent``, ``hjr demo`` and ``hjr rl``): ``margin=None`` (derived,
:meth:`SafetyFilter.default_margin`), ``mode="switch"``, ``band=None`` (the certificate's band,
else its shipped band file), ``plan_check=None`` (``DEFAULT_PLAN_CHECK = 2`` horizons for avoid
filters on systems without a disturbance input, 0 for reach filters and disturbance systems),
``plan_pace=PLAN_PACE`` (plan checks run ahead of each plan on systems
without a disturbance input, :mod:`safety_filter.filtering.ahead`), ``backup=None`` (``"robust"``
on systems with a disturbance input, ``"value"`` elsewhere: :data:`BACKUPS`), smooth mode's
``hold=SMOOTH_HOLD`` and ``anticipate=SMOOTH_ANTICIPATE``, barrier mode's ``gamma=DEFAULT_GAMMA_DT / dt``,
``margin_samples=MARGIN_SAMPLES``, ``margin_seed=0``, ``trust="default"``
(:mod:`safety_filter.trust.policy`).

Numerics follow the single-env wrapper: the look-ahead runs in the dtype of ``states`` (pass
float64 to match the env's Python floats), the value network sees ``float32`` states and times,
actions are ``float32`` (the action space's dtype) and the action map runs in float64. The one
difference left is the elementwise math library (torch's ``sin``/``cos`` against Python's
``math``), which can differ in the last bit.

:class:`~safety_filter.integrations.wrapper.SafetyFilterWrapper` (one env) is a shell over this core: it keeps
a Python-float look-ahead for switch mode (pinned bit for bit to the core path by a test; about
twice as fast as tiny tensors, ``benchmarks/single_filter_speed.py``) and takes the level, margin
and backup control from here. :func:`delta_from_certificate` lives here, so the core needs no
Gymnasium.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import torch

from hj_envs.integrators import INTEGRATORS
from hj_envs.system import ControlAffineSystem
from hj_envs.value import ValueFunction
from safety_filter.filtering.ahead import PLAN_PACE, PlanShadows
from safety_filter.filtering.barrier import DEFAULT_GAMMA_DT, BarrierMode
from safety_filter.filtering.info import FilterInfo
from safety_filter.filtering.levels import (
    delta_from_certificate,
    derived_margin,
    filter_levels,
    require_env_system,
)
from safety_filter.filtering.lookahead import Lookahead
from safety_filter.filtering.plans import PLAN_EXPIRY_RTOL, PlanChecks
from safety_filter.filtering.smooth import SMOOTH_ANTICIPATE, SMOOTH_HOLD, SmoothMode
from safety_filter.trust.policy import resolve_trust

__all__ = ["DEFAULT_GAMMA_DT", "DEFAULT_PLAN_CHECK", "FilterInfo", "MARGIN_SAMPLES", "MODES",
           "PLAN_PACE", "SafetyFilter", "delta_from_certificate", "filter_levels",
           "require_env_system"]

MODES = ("switch", "smooth", "barrier")
#: samples of the recovered set behind the derived default margin (:meth:`SafetyFilter.default_margin`)
MARGIN_SAMPLES = 4096
#: plan horizons simulated by an avoid filter's plan checks when ``plan_check`` is not given
#: (``None``) and the system has no disturbance input; reach filters take 0 (a reach plan runs to
#: the task's deadline), and so do disturbance systems (their check is synchronous, against
#: every member of the plan adversary family, and left 5 of 6 captures of the previous Air3D
#: network; the robust backup, BACKUPS below, removed them)
DEFAULT_PLAN_CHECK = 2
#: the backup action: ``"value"``, the optimal control ``u*(x, grad V(x, tau))``; ``"robust"``,
#: the sampled-data robust step, the best of ``u*`` and the action box's corners and centre by
#: the worst case over the disturbance box's corners of ``V`` after one env step
#: (:meth:`~safety_filter.filtering.lookahead.Lookahead.robust_step`), the default on systems with
#: a disturbance input
BACKUPS = ("value", "robust")


def _check_options(mode: str, margin: float | None, integrator: str, substeps: int, dt: float,
                   gamma: float | None, hold: int | None, anticipate: int | None,
                   plan_check: int, plan_pace: int) -> None:
    """``ValueError`` naming the first bad :class:`SafetyFilter` option."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if margin is not None and (not np.isfinite(margin) or margin < 0):
        raise ValueError(f"margin must be finite and >= 0 (or None: derived), got {margin}")
    if integrator not in INTEGRATORS:
        raise ValueError(f"unknown integrator {integrator!r}; known: {sorted(INTEGRATORS)}")
    if int(substeps) < 1:
        raise ValueError(f"substeps must be >= 1, got {substeps}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    if gamma is not None and mode != "barrier":
        raise ValueError(f"gamma applies to mode='barrier' only (mode is {mode!r})")
    if gamma is not None and not (np.isfinite(gamma) and gamma > 0):
        raise ValueError(f"gamma must be finite and > 0, got {gamma}")
    if hold is not None and mode != "smooth":
        raise ValueError(f"hold applies to mode='smooth' only (mode is {mode!r})")
    if hold is not None and (int(hold) != hold or hold < 0):
        raise ValueError(f"hold must be an integer >= 0, got {hold}")
    if anticipate is not None and mode != "smooth":
        raise ValueError(f"anticipate applies to mode='smooth' only (mode is {mode!r})")
    if anticipate is not None and (int(anticipate) != anticipate or anticipate < 0):
        raise ValueError(f"anticipate must be an integer >= 0, got {anticipate}")
    if isinstance(plan_check, bool) or int(plan_check) != plan_check or plan_check < 0:
        raise ValueError(f"plan_check must be an integer >= 0 (plan horizons simulated), "
                         f"got {plan_check!r}")
    if isinstance(plan_pace, bool) or int(plan_pace) != plan_pace or plan_pace < 0:
        raise ValueError(f"plan_pace must be an integer >= 0 (shadow steps per filter call; "
                         f"0: check each plan when it starts), got {plan_pace!r}")


class SafetyFilter(Lookahead, SmoothMode, BarrierMode, PlanChecks, PlanShadows):
    """The safety filter on batches of states, in three modes.

    **switch** (least restrictive; module docstring for the rule): the agent's action passes
    unchanged while its one-step look-ahead stays inside the filter's level by ``margin``;
    otherwise the backup plan runs. What it guarantees: every applied action either keeps the
    look-ahead state inside ``{V(x, T) > delta + margin}`` (reach mirrored) or is the backup
    plan, the time-varying optimal control that the certificate *verified* from the last state
    that passed (with the certificate's probability, by volume, up to the env's step being
    coarser than the verification's; see :mod:`safety_filter.integrations.wrapper`).

    **smooth** (``mode="smooth", anticipate=2, hold=6``): switch mode that acts a little earlier
    and replaces the backup by a smaller correction where one exists
    (:mod:`safety_filter.filtering.smooth`, :class:`~safety_filter.filtering.smooth.SmoothMode`).

    **barrier** (``mode="barrier", gamma=...``): the smallest change of the agent action that
    keeps a control-barrier-function condition on the learned ``V``, then the switching rule's
    look-ahead check (:mod:`safety_filter.filtering.barrier`).

    Each mode keeps switch mode's guarantee: every applied action passes the same look-ahead
    check or is the verified backup plan. Plan checks (``plan_check``) add a simulation of each
    plan as it starts (:mod:`safety_filter.filtering.plans`).

    **margin**: how far inside the level the look-ahead value must stay. Default (``None``): the
    largest one-step change of ``V(., T)`` towards the boundary over one env step,
    :func:`safety_filter.verification.band.step_value_change` on ``MARGIN_SAMPLES`` states of the recovered
    set (extreme controls of the box's corners and the steepest-descent control, the env's own
    integrator and step; seed ``margin_seed``). An empirical maximum, not a bound: it sizes the
    look-ahead's slack by how much one step can move ``V``. ``self.margin_source`` records where
    the margin came from (``"explicit"`` or ``"step_value_change(samples=..., seed=...)"``); an
    explicit ``margin=`` (``>= 0``) overrides it and reproduces earlier filters bit for bit.

    Args:
        value_function: a value function for the env's system (the value-function contract).
        certificate: the verified level (see :func:`delta_from_certificate`);
            a certificate of another model is refused.
        margin: value units ``>= 0``, or None for the derived default (above).
        mode: ``"switch"``, ``"smooth"`` or ``"barrier"``.
        band: as :class:`~safety_filter.integrations.wrapper.SafetyFilterWrapper`'s ``band``.
        dt: the env's step (seconds); integrator, substeps: the env's integrator (``"rk4"`` or
            ``"euler"``) and integration steps per env step. :meth:`for_env` reads all three
            from an hj_envs env or vector env.
        gamma: the barrier's rate (1/s, ``> 0``), barrier mode only; default
            ``DEFAULT_GAMMA_DT / dt``. Larger: the filter acts later, closer to the boundary.
        hold: smooth mode only (integer ``>= 0``, default ``SMOOTH_HOLD``): the agent steps after
            a correction whose look-ahead must pass as well.
        anticipate: smooth mode only (integer ``>= 0``, default ``SMOOTH_ANTICIPATE``): the agent
            steps after the look-ahead, with its action held, that must pass too for the row to
            be left alone; 0: act exactly where switch mode acts.
        plan_check: avoid filters, any mode (integer ``>= 0``; default None: ``DEFAULT_PLAN_CHECK``
            = 2 for avoid filters without a disturbance input, 0 for reach filters and
            disturbance systems; 0: off): simulate every backup plan for this many
            plan horizons and rescue the rows whose plan fails (:meth:`check_plans`).
        plan_pace: with plan checks on a system without a disturbance input (integer ``>= 0``,
            default ``PLAN_PACE`` = 2): the plan's simulation runs ahead of it, half a horizon
            when it starts and this many steps per call after
            (:mod:`safety_filter.filtering.ahead`); 0: the whole simulation on the step each plan
            starts (:meth:`check_plans`). Disturbance systems always check at the start.
        margin_samples, margin_seed: the derived margin's sample count and seed.
        trust: ``"default"``, ``"strict"`` or ``"none"``: the trust policy on the certificate's
            and band file's signatures (:mod:`safety_filter.trust.policy`).
        backup: ``"value"`` or ``"robust"`` (:data:`BACKUPS`); default None: ``"robust"`` on
            systems with a disturbance input (where the env holds the action for a whole step
            against a disturbance that reacts within it), ``"value"`` elsewhere.

    Defaults: the same at every entry point (module docstring).
    """

    def __init__(self, value_function: ValueFunction, certificate: Any,
                 margin: float | None = None, mode: str = "switch", *, dt: float,
                 integrator: str = "rk4", substeps: int = 1, band: Any = None,
                 gamma: float | None = None, hold: int | None = None,
                 anticipate: int | None = None, plan_check: int | None = None,
                 plan_pace: int = PLAN_PACE, margin_samples: int = MARGIN_SAMPLES,
                 margin_seed: int = 0, trust: Any = "default", backup: str | None = None):
        self.system: ControlAffineSystem = value_function.system
        if backup is None:
            backup = "robust" if self.system.disturbance_set is not None else "value"
        if backup not in BACKUPS:
            raise ValueError(f"backup must be one of {BACKUPS}, got {backup!r}")
        if backup == "robust" and self.system.disturbance_set is None:
            raise ValueError("backup='robust' needs a system with a disturbance input; "
                             f"{self.system.name} has none")
        self.backup = backup
        if plan_check is None:  # on for deterministic avoid filters (module docstring)
            plan_check = (DEFAULT_PLAN_CHECK if self.system.mode == "avoid"
                          and self.system.disturbance_set is None else 0)
        _check_options(mode, margin, integrator, substeps, dt, gamma, hold, anticipate,
                       plan_check, plan_pace)
        self.trust = resolve_trust(trust)
        self.value_function = value_function
        if plan_check and self.system.mode != "avoid":
            raise ValueError("plan_check applies to avoid filters (a reach plan runs to the "
                             "task's deadline, not for a fixed horizon)")
        self.plan_check = int(plan_check)
        self.plan_pace = int(plan_pace)
        if mode != "switch" and type(self.system.control_set).__name__ != "Box":
            raise ValueError(f"mode={mode!r} needs a box control set, {self.system.name} has "
                             f"{type(self.system.control_set).__name__}")
        self.delta, self.certified_delta, self.band_delta = filter_levels(
            value_function, certificate, band, self.trust)
        self.mode = mode
        self.dt, self.substeps, self.integrator = float(dt), int(substeps), integrator
        self.hold = (None if mode != "smooth" else int(hold) if hold is not None
                     else SMOOTH_HOLD)
        self.anticipate = (None if mode != "smooth" else int(anticipate)
                           if anticipate is not None else SMOOTH_ANTICIPATE)
        self.gamma = (None if mode != "barrier" else
                      float(gamma) if gamma is not None else DEFAULT_GAMMA_DT / self.dt)
        self._integrate = INTEGRATORS[integrator]
        self._h = self.dt / self.substeps
        lo, hi = self.system.control_set.bounds
        self._lo, self._hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        self._is_box = type(self.system.control_set).__name__ == "Box"
        # the disturbance box's corners, [2^k, k] float64, for the worst-case look-ahead
        self._corners = None
        if self.system.disturbance_set is not None:
            d_lo, d_hi = self.system.disturbance_set.bounds
            self._corners = torch.tensor(list(itertools.product(*zip(d_lo, d_hi))),
                                         dtype=torch.float64)
        if margin is None:
            self.margin = self.default_margin(int(margin_samples), int(margin_seed))
            self.margin_source = (f"step_value_change(samples={int(margin_samples)}, "
                                  f"seed={int(margin_seed)})")
        else:
            self.margin, self.margin_source = float(margin), "explicit"

    def default_margin(self, samples: int = MARGIN_SAMPLES, seed: int = 0) -> float:
        """The derived margin: :func:`safety_filter.verification.band.step_value_change` of this
        filter's value function over one step of this filter's env (its ``dt``, integrator and
        substeps), on ``samples`` states of ``{V(x, T) > delta}`` (reach ``<``) at the filter
        level ``delta``: ``max_i max_u (V(x_i, T) - V(Phi(x_i, u), T))`` (reach: the rise).

        Computed once per filter, at construction, and remembered across filters
        (:func:`~safety_filter.filtering.levels.derived_margin`)."""
        return derived_margin(self.value_function, self.delta, self.dt, self.integrator,
                              self.substeps, samples, seed)

    @classmethod
    def for_env(cls, env: Any, value_function: ValueFunction, certificate: Any,
                margin: float | None = None, mode: str = "switch", band: Any = None, *,
                gamma: float | None = None, hold: int | None = None,
                anticipate: int | None = None, plan_check: int | None = None,
                plan_pace: int = PLAN_PACE, margin_samples: int = MARGIN_SAMPLES,
                margin_seed: int = 0, trust: Any = "default",
                backup: str | None = None) -> SafetyFilter:
        """A filter with ``env``'s step, integrator and substeps (``env.unwrapped`` must be an
        hj_envs env or vector env), after checking that ``value_function`` is for its system."""
        base = env.unwrapped
        for attr in ("system", "task", "integrator", "substeps"):
            if not hasattr(base, attr):
                raise TypeError(f"{type(base).__name__} is not an hj_envs reachability env "
                                f"(no {attr!r}); the safety filter needs one underneath")
        require_env_system("value function", value_function.system, base.system)
        return cls(value_function, certificate, margin, mode, dt=base.task.dt,
                   integrator=base.integrator, substeps=base.substeps, band=band, gamma=gamma,
                   hold=hold, anticipate=anticipate, plan_check=plan_check, plan_pace=plan_pace,
                   margin_samples=margin_samples, margin_seed=margin_seed, trust=trust,
                   backup=backup)

    # ------------------------------------------------------------------ pieces
    def passes(self, value: torch.Tensor) -> torch.Tensor:
        """``[B]`` bool: avoid ``V > delta + margin``, reach ``V < delta - margin``."""
        if self.system.mode == "avoid":
            return value > self.delta + self.margin
        return value < self.delta - self.margin

    def plan_expired(self, elapsed: torch.Tensor | float) -> torch.Tensor | bool:
        """Whether a running avoid plan with elapsed time ``elapsed`` (``[B]`` or a float; NaN: no
        plan, never expired) has run its full horizon: ``elapsed >= T`` up to the rounding of
        ``s <- s + dt`` (a relative ``1e-9``), i.e. its ``tau = max(T - s, 0)`` is 0."""
        return elapsed >= float(self.system.horizon) * (1.0 - PLAN_EXPIRY_RTOL)

    def certified(self, states: torch.Tensor) -> torch.Tensor:
        """``[R, n] -> [R]`` bool: ``V(x, T) > delta`` (avoid; reach ``<``) at the filter level
        ``delta`` (no margin): the states a new backup plan is certified from. One value query
        on ``float32`` states (the single wrapper's fast path makes the same call)."""
        with torch.no_grad():
            v = self.value_function.value(states.to(torch.float32), float(self.system.horizon))
        return v > self.delta if self.system.mode == "avoid" else v < self.delta

    def check_actions(self, actions: Any, batch: int) -> torch.Tensor:
        """``actions`` as a float32 tensor ``[batch, m]``, or a ``ValueError``/``TypeError`` that
        names what is wrong (shape, dtype, non-finite entries)."""
        m = self.system.control_dim
        if isinstance(actions, torch.Tensor):
            dtype_ok = actions.dtype.is_floating_point or not (
                actions.dtype.is_complex or actions.dtype == torch.bool)
            kind = str(actions.dtype)
        else:
            arr = np.asarray(actions)
            dtype_ok = arr.dtype.kind in "fiu"
            kind = str(arr.dtype)
            actions = torch.as_tensor(arr) if dtype_ok else None
        if not dtype_ok:
            raise TypeError(f"actions must be real numbers (a float array), got dtype {kind}")
        if tuple(actions.shape) != (batch, m):
            raise ValueError(f"actions must have shape ({batch}, {m}) (one {m}-D action per row), "
                             f"got shape {tuple(actions.shape)}")
        a = actions.to(torch.float32)
        bad = ~torch.isfinite(a).all(dim=-1)
        if bad.any():
            rows = torch.nonzero(bad).flatten()[:5].tolist()
            raise ValueError(f"actions must be finite: rows {rows} hold NaN or inf")
        return a

    # ------------------------------------------------------------------ the filter
    def filter(self, states: torch.Tensor, actions: torch.Tensor, time_left: torch.Tensor | None
               = None, plan_elapsed: torch.Tensor | None = None,
               row_ids: torch.Tensor | None = None) -> tuple[torch.Tensor, FilterInfo]:
        """Filter ``B`` rows: ``states [B, n]``, ``actions [B, m]``, ``time_left [B]`` (seconds to
        each row's deadline; needed for reach, ignored for avoid), ``plan_elapsed [B]`` (from the
        previous call's info; None or NaN: no plan), ``row_ids [B]`` (distinct integers ``>= 0``
        naming each row across calls, e.g. a vector env's row indices when only some rows are
        filtered; default: the position in the batch): the key of each row's plan shadow
        (:mod:`safety_filter.filtering.ahead`). Returns ``(applied [B, m] float32, info)``."""
        if row_ids is not None:
            row_ids = torch.as_tensor(row_ids, dtype=torch.long, device=states.device)
            if row_ids.shape != (states.shape[0],) or (row_ids.numel() and (
                    int(row_ids.min()) < 0 or row_ids.unique().numel() != row_ids.numel())):
                raise ValueError(f"row_ids must be {states.shape[0]} distinct integers >= 0, "
                                 f"got {row_ids.tolist()[:8]}")
        self._row_ids = row_ids
        if not isinstance(states, torch.Tensor) or states.ndim != 2 \
                or states.shape[1] != self.system.state_dim:
            shape = tuple(states.shape) if hasattr(states, "shape") else type(states).__name__
            raise ValueError(f"states must be a tensor [B, {self.system.state_dim}], got {shape}")
        if not states.dtype.is_floating_point:
            raise TypeError(f"states must be floating point, got {states.dtype}")
        b, dev = states.shape[0], states.device
        a = self.check_actions(actions, b).to(dev)
        avoid = self.system.mode == "avoid"
        horizon = float(self.system.horizon)
        t_left: torch.Tensor | None = None
        if avoid:
            tau_next: torch.Tensor | float = horizon
        else:
            if time_left is None:
                raise ValueError("a reach filter needs time_left [B] (seconds to the deadline)")
            t_left = torch.as_tensor(time_left, dtype=torch.float64, device=dev)
            if t_left.shape != (b,):
                raise ValueError(f"time_left must have shape ({b},), got {tuple(t_left.shape)}")
            tau_next = (t_left - self.dt).clamp(0.0, horizon)
        if plan_elapsed is None:
            elapsed = torch.full((b,), float("nan"), dtype=torch.float64, device=dev)
        else:
            elapsed = torch.as_tensor(plan_elapsed, dtype=torch.float64, device=dev)
            if elapsed.shape != (b,):
                raise ValueError(f"plan_elapsed must have shape ({b},), got {tuple(elapsed.shape)}")

        if self.mode == "smooth":
            return self._filter_smooth(states, a, tau_next, t_left, elapsed)
        if self.mode == "barrier":
            return self._filter_barrier(states, a, tau_next, t_left, elapsed)
        value, _ = self.lookahead_value(states, self.control_of(a), tau_next)
        active = ~self.passes(value)
        applied = a.clone()
        rows, started, tau, backup_tau, new_elapsed, restarted, expired = self._backup_plan(
            active, elapsed, t_left, states)
        if rows.numel():
            applied[rows] = self.safe_action(states[rows], tau)
        return applied, self._checked(states, elapsed, FilterInfo(
            active=active, lookahead_value=value, backup_tau=backup_tau, agent_action=a,
            applied_action=applied, plan_elapsed=new_elapsed, fallback=active,
            infeasible=torch.zeros_like(active), restarted=restarted, expired=expired))

    def _backup_plan(self, backup: torch.Tensor, elapsed: torch.Tensor,
                     t_left: torch.Tensor | None, states: torch.Tensor
                     ) -> tuple[torch.Tensor, ...]:
        """The backup plan of the rows ``backup`` (``[B]`` bool) marks, from ``elapsed`` (``[B]``,
        NaN: no plan), the rows' current ``states`` (``[B, n]``) and, for reach, ``t_left``
        (``[B]``; None for avoid): ``(rows [R], started [B], tau [R], backup_tau [B] (NaN
        elsewhere), new_elapsed [B], restarted [B], expired [B])``. Avoid: a plan starts at
        ``s = 0`` and runs ``tau = max(T - s, 0)``; an expired plan (``s >= T``) restarts at
        ``s = 0`` where the current state is certified, and runs ``tau = T`` where it is not
        (module docstring); reach: ``tau = clip(time_left, 0, T)``. ``new_elapsed`` is
        ``s + dt`` on backup rows, else NaN."""
        horizon = float(self.system.horizon)
        started = torch.where(torch.isnan(elapsed), torch.zeros_like(elapsed), elapsed)
        restarted = torch.zeros_like(backup)
        expired = torch.zeros_like(backup)
        if t_left is None:
            ran_out = torch.nonzero(backup & self.plan_expired(elapsed)).flatten()
            if ran_out.numel():
                ok = self.certified(states[ran_out])
                restarted[ran_out[ok]] = True
                expired[ran_out[~ok]] = True
                started = torch.where(restarted, torch.zeros_like(started), started)
        nan = torch.full_like(elapsed, float("nan"))
        backup_tau = nan.clone()
        rows = torch.nonzero(backup).flatten()
        if t_left is None:
            tau = (horizon - started[rows]).clamp(min=0.0)
            tau = torch.where(expired[rows], torch.full_like(tau, horizon), tau)
        else:
            tau = t_left[rows].clamp(0.0, horizon)
        backup_tau[rows] = tau
        return (rows, started, tau, backup_tau, torch.where(backup, started + self.dt, nan),
                restarted, expired)
