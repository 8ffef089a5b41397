"""A least-restrictive safety filter as a Gymnasium wrapper.

Given a verified level ``delta`` (the certificate), the agent's action is applied while the state
stays well inside the recovered set, and replaced by the value function's optimal safe control
when it would not:

* avoid: the recovered safe set is ``S = {x : V(x, T) > delta}``. The agent's action ``a`` is kept
  if the state it leads to after one env step, ``x'``, has ``V(x', T) > delta + margin``
  (one-step look-ahead with the env's own integrator). Otherwise the filter runs the *backup plan*
  that the certificate verified: the time-varying policy ``u*(x, grad V(x, T - s))``, ``s`` the time
  since this run of interventions began, from the last state that passed the check (a member of
  ``S``). The plan is dropped, and the agent resumes, as soon as its action passes again.
* reach: the recovered reach set is ``{x : V(x, tau) < delta}`` with ``tau`` the time left to the
  task's deadline; the agent's action is kept if ``V(x', tau - dt) < delta - margin``, otherwise
  ``u*(x, grad V(x, tau))`` is applied (already the verified time-varying policy).

Why a backup plan and not ``u*(x, grad V(x, T))`` at every step: the certificate covers
trajectories of the time-varying policy over one horizon from states of ``S``. With a horizon too
short for the tube to converge (``dV/dtau != 0`` at ``T``), ``S`` is not invariant under the
stationary policy; for the shipped 9-D model it leads a state of ``S`` into a collision in 0.9 s
that the time-varying policy avoids (``tests/test_safety_filter_wrapper.py``). What the filter
then guarantees (with the certificate's probability, up to the env's step being coarser than the
verification's) is that no collision happens within ``T`` of the last state that passed the check.
If a plan runs its full horizon without the agent's action passing, its guarantee has expired:
when the current state lies in the certified set (``V(x, T) > delta``) the plan restarts from it
(``tau = T`` again, a fresh guarantee from a state the certificate covers); when it does not, the
filter applies ``u*(x, grad V(x, T))`` (a best effort with no guarantee; ``self.expired_steps``
counts those steps, :class:`~safety_filter.filtering.core.FilterInfo` ``expired`` marks them) and repeats
the restart check on every step (:mod:`safety_filter.filtering.core`, "plan restart").

The margin absorbs the look-ahead's discretisation. ``info`` gains ``filter_active`` (bool),
``agent_action`` (the agent's action as given, float32 ``[m]``), ``applied_action`` (float32
``[m]``: exactly the action the env below received, on every step), ``lookahead_value`` (``V`` at
the state the agent's action leads to: the new state itself whenever the filter let the action
pass) and ``backup_tau`` (the ``tau`` of the safe control applied, None when the agent's action
passed): the keys of :class:`~safety_filter.integrations.vector.VectorSafetyFilterWrapper` and
:class:`~safety_filter.integrations.sb3.NativeVecEnv`.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from hj_envs.ops import FloatOps
from hj_envs.value import ValueFunction
from safety_filter.filtering.core import SafetyFilter
from safety_filter.filtering.levels import delta_from_certificate

__all__ = ["SafetyFilterWrapper", "delta_from_certificate"]


class SafetyFilterWrapper(gym.Wrapper):
    """Filter an env's actions through a verified value function.

    Args:
        env: an env whose ``unwrapped`` is a :class:`hj_envs.ReachabilityEnv` (it supplies the
            system, the state, the step size and, for reach tasks, the time left).
        value_function: anything meeting the value-function contract, for ``env``'s system.
        certificate: the verified level (see :func:`delta_from_certificate`).
        margin: how far inside the certified level the look-ahead state must stay for the agent's
            action to pass (value units ``>= 0``; default None: the core's derived margin, the
            largest one-step value change,
            :meth:`~safety_filter.filtering.core.SafetyFilter.default_margin`, computed once per
            wrapper; ``self.margin_source`` says which).
        band: a band certificate (:mod:`safety_filter.verification.band`: a band dict or a band file), or
            None to use the certificate's own ``band`` field when it has one, else the shipped
            band file bound to it (a shipped model's certificate;
            :func:`safety_filter.verification.band.shipped_band_for`), or False to ignore bands. When the
            band failed more often than its epsilon, its certificate raised the level inside
            the band; the filter then switches at that band-specific level
            (``self.delta``; ``self.certified_delta`` keeps delta-hat), so its plans start in a
            band that showed at most ``k`` failures in ``N_b`` samples.
        filter_kwargs: further options of the core,
            :meth:`SafetyFilter.for_env <safety_filter.filtering.core.SafetyFilter.for_env>` (``mode``,
            ``hold``, ``anticipate``, ``gamma``, ``plan_check``, ``margin_samples``,
            ``margin_seed``, ``trust``: the trust policy on the certificate's and band file's
            signatures, :mod:`safety_filter.trust.policy`), passed through unchanged; their
            defaults are the core's, the same as every other entry point's.

        float_path: in ``"switch"`` mode, run the look-ahead on Python floats (the env's own
            integrator) instead of the core's tensors: the same decisions, values and actions
            bit for bit (tested), about 2x the filtered steps per second
            (``benchmarks/results/single_filter_speed.json``). False: every step through
            :meth:`SafetyFilter.filter <safety_filter.filtering.core.SafetyFilter.filter>`.

    The wrapper is a shell over :class:`~safety_filter.filtering.core.SafetyFilter` (``self.filter``): the
    core owns the levels, the margin, the pass test's constants and the backup control; a step
    filters one row (``B = 1``; the env's float64 state, its ``time_to_go``, the running plan's
    elapsed time) and sends the row's applied action to the env. Modes other than ``"switch"``
    run every step through the core, and so do filters with plan checks (``plan_check=2``).
    ``info`` also has ``filter_fallback`` (the backup control was applied: ``filter_active`` itself
    in switch mode; :class:`~safety_filter.filtering.core.FilterInfo`), ``filter_restarted`` and
    ``filter_expired`` (the backup plan ran its horizon and restarted from a certified state / the
    state was outside the certified set: no guarantee this step), ``filter_rescued`` and
    ``filter_plan_unsafe`` (with plan checks: a new plan failed its simulation and a rescue action
    was applied / none passed; :meth:`~safety_filter.filtering.core.SafetyFilter.check_plans`).

    What the filter guarantees with a band certificate (each statement with probability
    ``1 - beta``, jointly ``1 - 2 beta``; by volume; for the certificate's rollouts): at most
    ``epsilon`` of the recovered set fails under the backup plan, and at most ``eps_b`` of the band
    ``{filter level < V(x, T) <= filter level + w}`` (reach mirrored), which holds every state a
    plan can start from when ``w >= margin +`` the largest one-step value change
    (:func:`safety_filter.verification.band.band_width`). The band record's ``bound_at_delta`` is the band's
    failure bound at delta-hat itself. Neither bounds a given agent's episodes (its plans start at
    states it chooses); :func:`safety_filter.certify_episodes` does.
    """

    def __init__(self, env: gym.Env, value_function: ValueFunction, certificate: Any,
                 margin: float | None = None, band: Any = None, float_path: bool = True,
                 **filter_kwargs: Any):
        super().__init__(env)
        base = env.unwrapped
        for attr in ("system", "task", "state", "time_to_go"):
            if not hasattr(base, attr):
                raise TypeError("SafetyFilterWrapper needs an hj_envs ReachabilityEnv underneath")
        self.filter = SafetyFilter.for_env(env, value_function, certificate, margin, band=band,
                                           **filter_kwargs)
        core = self.filter
        self.value_function = value_function
        self.delta, self.certified_delta, self.band_delta = (
            core.delta, core.certified_delta, core.band_delta)
        self.margin, self.margin_source = core.margin, core.margin_source
        self.system = base.system
        self.interventions = 0
        self.steps = 0
        self.restarts = 0  # backup plans restarted from a certified state after running out
        self.expired_steps = 0  # backup steps of a plan that ran out outside the certified set
        self._backup_elapsed: float | None = None  # time into the current backup plan (avoid)
        self.float_path = bool(float_path)

    # ------------------------------------------------------------------ value queries
    def _backup_tau(self) -> float:
        """``tau`` of the safe control now: the backup plan's time left (avoid), the task's (reach)."""
        horizon = float(self.system.horizon)
        if self.system.mode == "avoid":
            elapsed = self._backup_elapsed or 0.0
            if self.filter.plan_expired(elapsed):  # ran its horizon outside the certified set
                return horizon
            return max(horizon - elapsed, 0.0)
        return min(max(float(self.env.unwrapped.time_to_go), 0.0), horizon)

    def safe_action(self, state: np.ndarray | None = None, tau: float | None = None) -> np.ndarray:
        """The optimal safe control ``u*(x, grad V(x, tau))`` at ``state`` (default: the env's), as
        an action in [-1, 1] (float32 ``[m]``); ``tau`` defaults to the current backup plan's
        (module docstring). :meth:`SafetyFilter.safe_action` on one row."""
        base = self.env.unwrapped
        s = base.state if state is None else np.asarray(state, dtype=np.float64)
        x = torch.as_tensor(np.asarray(s, dtype=np.float64)[None])
        tau = self._backup_tau() if tau is None else float(tau)
        return self.filter.safe_action(x, tau)[0].numpy()

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, **kwargs):
        self._backup_elapsed = None
        out = self.env.reset(**kwargs)
        self._reset_done = True
        return out

    def step(self, action):
        if not getattr(self, "_reset_done", False):
            raise gym.error.ResetNeeded("SafetyFilterWrapper: call reset() before step()")
        base = self.env.unwrapped
        m = self.system.control_dim
        if np.shape(action) != (m,):
            raise ValueError(f"action must have shape ({m},) like the action space, got shape "
                             f"{np.shape(action)}")
        arr = np.asarray(action)
        if arr.dtype.kind not in "fiu":
            self.filter.check_actions(arr[None], 1)  # raises the core's error for this dtype
        with np.errstate(over="ignore"):
            agent = arr.astype(np.float32)
        if not np.isfinite(agent).all():  # NaN, inf, or finite float64 beyond float32's range
            self.filter.check_actions(agent[None], 1)
        if (self.float_path and self.filter.mode == "switch" and not self.filter.plan_check
                and self.system.disturbance_set is None):  # a disturbance: the core's corners
            applied, active, value, tau, extra = self._step_floats(base, agent)
        else:
            applied, active, value, tau, extra = self._step_core(base, agent)
        applied = np.array(applied, dtype=np.float32, copy=True)
        obs, reward, terminated, truncated, info = self.env.step(applied)
        self.steps += 1
        self.interventions += int(active)
        info = dict(info, filter_active=active, agent_action=agent.copy(),
                    applied_action=applied.copy(), lookahead_value=value, backup_tau=tau, **extra)
        return obs, reward, terminated, truncated, info

    def _step_core(self, base: Any, agent: np.ndarray
                   ) -> tuple[np.ndarray, bool, float, float | None, dict]:
        """The core on one row: ``(applied [m], active, lookahead value, backup tau or None,
        extra info)``; updates the plan."""
        applied_t, finfo = self.filter.filter(
            torch.as_tensor(np.asarray(base.state, dtype=np.float64)[None]),
            torch.as_tensor(agent[None]),
            torch.tensor([float(base.time_to_go)], dtype=torch.float64),
            torch.tensor([float("nan") if self._backup_elapsed is None else self._backup_elapsed],
                         dtype=torch.float64))
        self.restarts += int(finfo.restarted[0])
        self.expired_steps += int(finfo.expired[0])
        new_elapsed = float(finfo.plan_elapsed[0])
        self._backup_elapsed = None if np.isnan(new_elapsed) else new_elapsed
        tau = float(finfo.backup_tau[0])
        extra = {"filter_fallback": bool(finfo.fallback[0]),
                 "filter_restarted": bool(finfo.restarted[0]),
                 "filter_expired": bool(finfo.expired[0]),
                 "filter_rescued": bool(finfo.rescued[0]),
                 "filter_plan_unsafe": bool(finfo.plan_unsafe[0])}
        return (applied_t[0].numpy(), bool(finfo.active[0]), float(finfo.lookahead_value[0]),
                None if np.isnan(tau) else tau, extra)

    def _step_floats(self, base: Any, agent: np.ndarray
                     ) -> tuple[np.ndarray, bool, float, float | None, dict]:
        """The switching rule on one row with the look-ahead on Python floats (the env's own
        integrator and control map: no tiny tensors), the core's level, margin and backup
        control; ``tests/test_sb3_filter.py`` pins it to :meth:`_step_core` bit for bit."""
        core = self.filter
        s = base.state.tolist()
        u = base.control_of(agent)
        h = core.dt / core.substeps
        for _ in range(core.substeps):
            s = core._integrate(self.system, s, u, h, FloatOps)
        horizon = float(self.system.horizon)
        if self.system.mode == "avoid":
            tau_next = horizon
        else:
            tau_next = min(max(float(base.time_to_go) - core.dt, 0.0), horizon)
        with torch.no_grad():
            value = float(self.value_function.value(torch.tensor([s], dtype=torch.float32),
                                                    tau_next)[0])
        passes = (value > core.delta + core.margin if self.system.mode == "avoid"
                  else value < core.delta - core.margin)
        extra = {"filter_fallback": not passes, "filter_restarted": False,
                 "filter_expired": False, "filter_rescued": False, "filter_plan_unsafe": False}
        if passes:
            self._backup_elapsed = None
            return agent, False, value, None, extra
        if self._backup_elapsed is None:
            self._backup_elapsed = 0.0  # a new plan from the last state that passed
        elif self.system.mode == "avoid" and core.plan_expired(self._backup_elapsed):
            # the plan ran its horizon: restart from a certified state, else tau = T (_backup_tau)
            if bool(core.certified(torch.as_tensor(
                    np.asarray(base.state, dtype=np.float64)[None]))[0]):
                self._backup_elapsed = 0.0
                self.restarts += 1
                extra["filter_restarted"] = True
            else:
                self.expired_steps += 1
                extra["filter_expired"] = True
        tau = self._backup_tau()
        applied = self.safe_action(tau=tau)
        self._backup_elapsed += core.dt
        return applied, True, value, tau, extra
