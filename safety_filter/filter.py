"""The batched safety-filter core: the switching rule of
:class:`~safety_filter.wrapper.SafetyFilterWrapper` on ``B`` rows at once, with no Gymnasium in it,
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

Numerics follow the single-env wrapper: the look-ahead runs in the dtype of ``states`` (pass
float64 to match the env's Python floats), the value network sees ``float32`` states and times,
actions are ``float32`` (the action space's dtype) and the action map runs in float64. The one
difference left is the elementwise math library (torch's ``sin``/``cos`` against Python's
``math``), which can differ in the last bit.

:class:`~safety_filter.wrapper.SafetyFilterWrapper` (one env) is a shell over this core: it keeps
a Python-float look-ahead for switch mode (pinned bit for bit to the core path by a test; about
twice as fast as tiny tensors, ``benchmarks/single_filter_speed.py``) and takes the level, margin
and backup control from here. :func:`delta_from_certificate` lives here, so the core needs no
Gymnasium.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from hj_envs.integrators import INTEGRATORS
from hj_envs.ops import TorchOps
from hj_envs.system import ControlAffineSystem, _stack
from hj_envs.value import ValueFunction
from safety_filter.projection import project_halfspace_box

__all__ = ["DEFAULT_GAMMA_DT", "FilterInfo", "MARGIN_SAMPLES", "MODES", "SafetyFilter",
           "filter_levels"]

MODES = ("switch", "smooth", "barrier")
#: smooth mode's re-linearisations of the one-step look-ahead value (:class:`SafetyFilter`)
SMOOTH_ITERATIONS = 3
#: smooth mode's default hold: agent steps after a correction that must pass too
SMOOTH_HOLD = 6
#: smooth mode's default anticipation: agent steps ahead, after the look-ahead, that must pass too
SMOOTH_ANTICIPATE = 2
#: smooth mode aims this far (relative to ``max(|level|, 1)``) inside the pass test's level
SMOOTH_SLACK = 1e-4
#: samples of the recovered set behind the derived default margin (:meth:`SafetyFilter.default_margin`)
MARGIN_SAMPLES = 4096
#: barrier mode's default ``gamma * dt`` (``gamma = DEFAULT_GAMMA_DT / dt``)
DEFAULT_GAMMA_DT = 0.25
#: a plan has run its horizon when ``elapsed >= T * (1 - PLAN_EXPIRY_RTOL)`` (rounding of ``s + dt``)
PLAN_EXPIRY_RTOL = 1e-9



def delta_from_certificate(certificate: Any, value_function: ValueFunction | None = None) -> float:
    """The verified level from a certificate: a number, a
    :class:`~safety_filter.verify.VerificationResult`, a certificate dict, or the path of a
    certificate JSON file. A certificate file or dict must be intact (its integrity digest is
    checked: an edited field is refused by name) and certified (an uncertified, non-converged
    result is refused) and, when it records a binding and ``value_function`` is given, bound to
    exactly that value function and its system."""
    from safety_filter.certificate import SCHEMA, check_binding, check_record, load_certificate

    bound = False  # binding already checked
    if isinstance(certificate, (str, os.PathLike)):
        certificate = load_certificate(certificate, value_function)
        bound = value_function is not None
    if isinstance(certificate, (int, float)):
        delta, record = float(certificate), None
    elif isinstance(certificate, Mapping):
        record = certificate
        if record.get("schema") == SCHEMA:  # a certificate dict: schema, seal and binding
            check_record(record, "certificate", value_function)
            bound = value_function is not None
        delta = float(record["delta"])
    elif hasattr(certificate, "delta"):
        record = certificate.to_dict() if hasattr(certificate, "to_dict") else None
        delta = float(certificate.delta)
    else:
        raise TypeError(f"cannot read a certified level from {type(certificate).__name__}")
    if record is not None:
        if record.get("certified") is False or (
                "certified" not in record and record.get("converged") is False):
            raise ValueError("the verification did not converge: it certifies no level")
        if (value_function is not None and not bound and "value_function" in record
                and "system" in record):
            check_binding(dict(record), value_function)
    if not np.isfinite(delta):
        raise ValueError(f"certified level must be finite, got {delta} (a level of -inf/+inf "
                         "gives the filter no boundary to protect)")
    return delta


def filter_levels(value_function: ValueFunction, certificate: Any, band: Any = None
                  ) -> tuple[float, float, float | None]:
    """``(filter level, certified delta-hat, band level or None)``, chosen exactly as
    :class:`~safety_filter.wrapper.SafetyFilterWrapper` chooses them: the certificate is checked
    (integrity, certified, bound to ``value_function``), and a band level (``band``, or the
    certificate's own ``band`` field when ``band`` is None; ``band=False`` ignores bands) replaces
    delta-hat when it lies on the safe side of it (avoid ``>=``, reach ``<=``)."""

    certified = delta_from_certificate(certificate, value_function)
    level, band_level = certified, None
    if band is not False:
        from safety_filter.band import filter_level  # noqa: PLC0415

        found = filter_level(certificate, band)
        if found is not None:
            avoid = value_function.system.mode == "avoid"
            if (found < certified) if avoid else (found > certified):
                raise ValueError(f"band level {found} lies outside the certified level "
                                 f"{certified}: it belongs to another certificate")
            level = band_level = float(found)
    return level, certified, band_level


@dataclass
class FilterInfo:
    """Per-row outcome of :meth:`SafetyFilter.filter` (all tensors on the states' device).

    * ``active``: ``[B]`` bool, the filter replaced the agent's action;
    * ``lookahead_value``: ``[B]``, ``V`` at the state the agent's action leads to (value dtype;
      smooth and barrier modes: the state the corrected action leads to, where it was applied);
    * ``backup_tau``: ``[B]`` float64, the ``tau`` of the backup control, NaN where it was not
      applied;
    * ``agent_action``: ``[B, m]`` float32, the agent's action as given (not clipped);
    * ``applied_action``: ``[B, m]`` float32, the action to send to the env;
    * ``plan_elapsed``: ``[B]`` float64, time into each row's backup plan after this step, NaN for
      rows without a plan (pass it back on the next call);
    * ``fallback``: ``[B]`` bool, the backup control (the switching rule's optimal control) was
      applied; in ``"switch"`` mode the same as ``active``; in ``"smooth"`` mode the changed rows
      where no passing correction no larger than the backup's change was found; in ``"barrier"``
      mode the rows whose barrier condition no action in the box met (``infeasible``) or whose
      projected action failed the look-ahead check;
    * ``infeasible``: ``[B]`` bool, ``"barrier"`` only: no action in the box meets the barrier
      condition (all False in the other modes);
    * ``restarted``: ``[B]`` bool, avoid: the row's backup plan had run its full horizon and
      restarted from the current state, which lies in the certified set (module docstring);
    * ``expired``: ``[B]`` bool, avoid: the row's plan has run its full horizon and the current
      state is outside the certified set: the backup control applied (``tau = T``) carries no
      guarantee;
    * ``rescued``: ``[B]`` bool, with plan checks (``plan_check > 0``): the plan that would have
      started here failed its simulation, and the applied action is the first rescue candidate
      whose next state's plan passes it (:meth:`SafetyFilter.check_plans`);
    * ``plan_unsafe``: ``[B]`` bool, with plan checks: the plan failed its simulation and no
      rescue candidate passed; the backup applied is a best effort.

    ``active`` is ``True`` wherever the filter changed the agent's action: the backup in
    ``"switch"`` mode; the correction or the backup in ``"smooth"`` mode (the same rows as switch
    mode on the same inputs); the projection or the backup in ``"barrier"`` mode.
    """

    active: torch.Tensor
    lookahead_value: torch.Tensor
    backup_tau: torch.Tensor
    agent_action: torch.Tensor
    applied_action: torch.Tensor
    plan_elapsed: torch.Tensor
    fallback: torch.Tensor
    infeasible: torch.Tensor
    restarted: torch.Tensor
    expired: torch.Tensor
    rescued: torch.Tensor | None = None
    plan_unsafe: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.rescued is None:
            self.rescued = torch.zeros_like(self.active)
        if self.plan_unsafe is None:
            self.plan_unsafe = torch.zeros_like(self.active)


def require_env_system(what: str, system: Any, env_system: Any) -> None:
    """``ValueError`` unless ``system`` (of the value function or filter named ``what``) is the
    env's system."""
    if not system.same_as(env_system):
        raise ValueError(f"{what} is for {system.spec()}, the env's system is "
                         f"{env_system.spec()}")


class SafetyFilter:
    """The safety filter on batches of states, in two modes.

    **switch** (least restrictive; module docstring for the rule): the agent's action passes
    unchanged while its one-step look-ahead stays inside the filter's level by ``margin``;
    otherwise the backup plan runs. What it guarantees: every applied action either keeps the
    look-ahead state inside ``{V(x, T) > delta + margin}`` (reach mirrored) or is the backup
    plan, the time-varying optimal control that the certificate *verified* from the last state
    that passed (with the certificate's probability, by volume, up to the env's step being
    coarser than the verification's; see :mod:`safety_filter.wrapper`).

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
      (:func:`safety_filter.projection.project_halfspace_box`), aiming ``SMOOTH_SLACK`` inside;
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
    with ``[-1, 1]^m`` (:func:`safety_filter.projection.project_halfspace_box`: sort-based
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

    **margin**: how far inside the level the look-ahead value must stay. Default (``None``): the
    largest one-step change of ``V(., T)`` towards the boundary over one env step,
    :func:`safety_filter.band.step_value_change` on ``MARGIN_SAMPLES`` states of the recovered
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
        band: as :class:`~safety_filter.wrapper.SafetyFilterWrapper`'s ``band``.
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
        plan_check: avoid filters, any mode (integer ``>= 0``, default 0: off): simulate every
            backup plan as it starts, for this many plan horizons, and rescue the rows whose plan
            fails (:meth:`check_plans`).
        margin_samples, margin_seed: the derived margin's sample count and seed.
    """

    def __init__(self, value_function: ValueFunction, certificate: Any,
                 margin: float | None = None, mode: str = "switch", *, dt: float,
                 integrator: str = "rk4", substeps: int = 1, band: Any = None,
                 gamma: float | None = None, hold: int | None = None,
                 anticipate: int | None = None, plan_check: int = 0,
                 margin_samples: int = MARGIN_SAMPLES, margin_seed: int = 0):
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
        self.value_function = value_function
        self.system: ControlAffineSystem = value_function.system
        if plan_check and self.system.mode != "avoid":
            raise ValueError("plan_check applies to avoid filters (a reach plan runs to the "
                             "task's deadline, not for a fixed horizon)")
        self.plan_check = int(plan_check)
        if mode != "switch" and type(self.system.control_set).__name__ != "Box":
            raise ValueError(f"mode={mode!r} needs a box control set, {self.system.name} has "
                             f"{type(self.system.control_set).__name__}")
        self.delta, self.certified_delta, self.band_delta = filter_levels(
            value_function, certificate, band)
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
        if margin is None:
            self.margin = self.default_margin(int(margin_samples), int(margin_seed))
            self.margin_source = (f"step_value_change(samples={int(margin_samples)}, "
                                  f"seed={int(margin_seed)})")
        else:
            self.margin, self.margin_source = float(margin), "explicit"

    def default_margin(self, samples: int = MARGIN_SAMPLES, seed: int = 0) -> float:
        """The derived margin: :func:`safety_filter.band.step_value_change` of this filter's value
        function over one step of this filter's env (its ``dt``, integrator and substeps), on
        ``samples`` states of ``{V(x, T) > delta}`` (reach ``<``) at the filter level ``delta``."""
        from types import SimpleNamespace  # noqa: PLC0415

        from safety_filter.band import step_value_change  # noqa: PLC0415

        if samples < 1:
            raise ValueError(f"margin_samples must be >= 1, got {samples}")
        env = SimpleNamespace(unwrapped=SimpleNamespace(
            system=self.system, task=SimpleNamespace(dt=self.dt), substeps=self.substeps,
            integrator=self.integrator))
        with torch.no_grad():
            return float(step_value_change(self.value_function, env, self.delta, samples, seed))

    @classmethod
    def for_env(cls, env: Any, value_function: ValueFunction, certificate: Any,
                margin: float | None = None, mode: str = "switch", band: Any = None, *,
                gamma: float | None = None, hold: int | None = None,
                anticipate: int | None = None, plan_check: int = 0,
                margin_samples: int = MARGIN_SAMPLES, margin_seed: int = 0) -> SafetyFilter:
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
                   hold=hold, anticipate=anticipate, plan_check=plan_check,
                   margin_samples=margin_samples, margin_seed=margin_seed)

    # ------------------------------------------------------------------ pieces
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

    def lookahead(self, states: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """``Phi(x, u)``: one env step with the env's integrator, ``[B, n], [B, m] -> [B, n]``
        in ``states``' dtype."""
        s = list(states.unbind(-1))
        u = list(controls.to(states.dtype).unbind(-1))
        for _ in range(self.substeps):
            s = self._integrate(self.system, s, u, self._h, TorchOps)
        return torch.stack([c if isinstance(c, torch.Tensor) else torch.full_like(states[:, 0], c)
                            for c in s], -1)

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

    def safe_action(self, states: torch.Tensor, tau: torch.Tensor | float) -> torch.Tensor:
        """``clip(2 (u* - lo) / (hi - lo) - 1, -1, 1)`` with ``u* = u*(x, grad V(x, tau))``:
        ``[B, n], [B] | float -> [B, m]`` float32 (one value-and-gradient call)."""
        x = states.to(torch.float32)
        t = torch.as_tensor(tau, device=x.device).to(torch.float32)
        with torch.no_grad():
            _, grad = self.value_function.value_and_gradient(x, t)
        return self._action_of_gradient(x, grad)

    def _action_of_gradient(self, x: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
        """The optimal control's action for float32 states ``[B, n]`` and ``grad V [B, n]``."""
        u = self.system.optimal_control(x, grad).to(torch.float64)
        lo = torch.as_tensor(self._lo, device=u.device)
        hi = torch.as_tensor(self._hi, device=u.device)
        return (2.0 * (u - lo) / (hi - lo) - 1.0).clamp(-1.0, 1.0).to(torch.float32)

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
               = None, plan_elapsed: torch.Tensor | None = None) -> tuple[torch.Tensor, FilterInfo]:
        """Filter ``B`` rows: ``states [B, n]``, ``actions [B, m]``, ``time_left [B]`` (seconds to
        each row's deadline; needed for reach, ignored for avoid), ``plan_elapsed [B]`` (from the
        previous call's info; None or NaN: no plan). Returns ``(applied [B, m] float32, info)``."""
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
        nxt = self.lookahead(states, self.control_of(a))
        with torch.no_grad():
            value = self.value_function.value(nxt.to(torch.float32), tau_next)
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
        k_plan, horizon = self.plan_steps(), float(self.system.horizon)
        with torch.no_grad():
            ok = self.system.target(states) > 0
            idx = torch.nonzero(ok).flatten()  # rows still out of the target, and their states
            x = states[idx]
            for k in range(k_plan * h):
                if not idx.numel():
                    break
                a = self.safe_action(x, max(horizon - (k % k_plan) * self.dt, 0.0))
                x = self.lookahead(x, self.control_of(a))
                out = self.system.target(x) > 0
                ok[idx[~out]] = False
                x, idx = x[out], idx[out]
        return ok

    def rescue_candidates(self, backup: torch.Tensor) -> list[torch.Tensor]:
        """Actions tried, in order, where a plan fails its simulation: the backup action itself
        (``[R, m]``), then the corners of ``[-1, 1]^m`` (when ``2^m <= 16``; else the two
        opposite corners ``-1`` and ``+1``)."""
        m = backup.shape[1]
        corners = (itertools.product((-1.0, 1.0), repeat=m) if 2 ** m <= 16
                   else ((-1.0,) * m, (1.0,) * m))
        return [backup] + [torch.tensor(c, dtype=backup.dtype, device=backup.device)
                           .expand_as(backup) for c in corners]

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
            xb = states[bad]
            done = torch.zeros(bad.numel(), dtype=torch.bool, device=states.device)
            for cand in self.rescue_candidates(info.applied_action[bad]):
                todo = torch.nonzero(~done).flatten()
                if not todo.numel():
                    break
                x1 = self.lookahead(xb[todo], self.control_of(cand[todo]))
                with torch.no_grad():
                    good = self.system.target(x1) > 0
                if good.any():
                    good[good.clone()] = self.plan_safe(x1[good])
                sel = todo[good]
                info.applied_action[bad[sel]] = cand[sel]
                done[sel] = True
            nan = float("nan")
            saved = bad[done]
            info.rescued[saved] = True
            info.plan_elapsed[saved] = nan
            info.backup_tau[saved] = nan
            info.restarted[saved] = False
            info.expired[saved] = False
            info.plan_unsafe[bad[~done]] = True
        return info

    def _checked(self, states: torch.Tensor, elapsed: torch.Tensor, info: FilterInfo
                 ) -> FilterInfo:
        return self.check_plans(states, elapsed, info) if self.plan_check else info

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
        nxt = self.lookahead(states, self.control_of(a))
        with torch.no_grad():
            value = self.value_function.value(nxt.to(torch.float32), tau_next)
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
            nx = self.lookahead(x, self.control_of(cand32))
            with torch.no_grad():
                check = self.value_function.value(nx.to(torch.float32), tn)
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
        w, b, _, grad = self.barrier_halfspace(states, tau_now)
        projected, lam, feasible = project_halfspace_box(a, w, b)
        moved = feasible & (lam > 0)
        proposal = torch.where(moved[:, None], projected.to(torch.float32), a)
        nxt = self.lookahead(states, self.control_of(proposal))
        with torch.no_grad():
            value = self.value_function.value(nxt.to(torch.float32), tau_next)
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
                act[fresh] = self._action_of_gradient(x_rows[fresh], grad[rows[fresh]])
            if (~fresh).any():
                act[~fresh] = self.safe_action(states[rows[~fresh]], tau[~fresh])
            applied[rows] = act
        return applied, self._checked(states, elapsed, FilterInfo(
            active=moved | fallback, lookahead_value=value, backup_tau=backup_tau,
            agent_action=a, applied_action=applied, plan_elapsed=new_elapsed, fallback=fallback,
            infeasible=~feasible, restarted=restarted, expired=expired))
