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
verification's) is that no collision happens within ``T`` of the last state that passed the check;
if a plan runs its full horizon without the agent's action passing, ``tau`` stays at 0 (the
policy of ``l`` itself) and ``info["backup_tau"] == 0`` reports that the guarantee has expired.

The margin absorbs the look-ahead's discretisation. ``info`` gains ``filter_active`` (bool),
``agent_action`` (the agent's action as given, float32 ``[m]``), ``applied_action`` (float32
``[m]``: exactly the action the env below received, on every step), ``lookahead_value`` (``V`` at
the state the agent's action leads to: the new state itself whenever the filter let the action
pass) and ``backup_tau`` (the ``tau`` of the safe control applied, None when the agent's action
passed): the keys of :class:`~safety_filter.vector.VectorSafetyFilterWrapper` and
:class:`~safety_filter.sb3.NativeVecEnv`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from hj_envs.integrators import INTEGRATORS
from hj_envs.ops import FloatOps
from hj_envs.value import ValueFunction

__all__ = ["SafetyFilterWrapper", "delta_from_certificate"]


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


class SafetyFilterWrapper(gym.Wrapper):
    """Filter an env's actions through a verified value function.

    Args:
        env: an env whose ``unwrapped`` is a :class:`hj_envs.ReachabilityEnv` (it supplies the
            system, the state, the step size and, for reach tasks, the time left).
        value_function: anything meeting the value-function contract, for ``env``'s system.
        certificate: the verified level (see :func:`delta_from_certificate`).
        margin: how far inside the certified level the look-ahead state must stay for the agent's
            action to pass (value units; default 0).
        band: a band certificate (:mod:`safety_filter.band`: a band dict or a band file), or
            None to use the certificate's own ``band`` field when it has one, or False to ignore
            bands. When the band failed more often than its epsilon, its certificate raised the
            level inside the band; the filter then switches at that band-specific level
            (``self.delta``; ``self.certified_delta`` keeps delta-hat), so its plans start in a
            band that showed at most ``k`` failures in ``N_b`` samples.

    What the filter guarantees with a band certificate (each statement with probability
    ``1 - beta``, jointly ``1 - 2 beta``; by volume; for the certificate's rollouts): at most
    ``epsilon`` of the recovered set fails under the backup plan, and at most ``eps_b`` of the band
    ``{filter level < V(x, T) <= filter level + w}`` (reach mirrored), which holds every state a
    plan can start from when ``w >= margin +`` the largest one-step value change
    (:func:`safety_filter.band.band_width`). The band record's ``bound_at_delta`` is the band's
    failure bound at delta-hat itself. Neither bounds a given agent's episodes (its plans start at
    states it chooses); :func:`safety_filter.certify_episodes` does.
    """

    def __init__(self, env: gym.Env, value_function: ValueFunction, certificate: Any,
                 margin: float = 0.0, band: Any = None):
        super().__init__(env)
        base = env.unwrapped
        for attr in ("system", "task", "state", "time_to_go"):
            if not hasattr(base, attr):
                raise TypeError("SafetyFilterWrapper needs an hj_envs ReachabilityEnv underneath")
        if not value_function.system.same_as(base.system):
            raise ValueError(f"value function is for {value_function.system.spec()}, the env's "
                             f"system is {base.system.spec()}")
        if not np.isfinite(margin) or margin < 0:
            raise ValueError(f"margin must be finite and >= 0, got {margin}")
        self.value_function = value_function
        self.delta = self.certified_delta = delta_from_certificate(certificate, value_function)
        self.band_delta = None
        if band is not False:
            from safety_filter.band import filter_level  # noqa: PLC0415

            level = filter_level(certificate, band)
            if level is not None:
                avoid = base.system.mode == "avoid"
                if (level < self.delta) if avoid else (level > self.delta):
                    raise ValueError(f"band level {level} lies outside the certified level "
                                     f"{self.delta}: it belongs to another certificate")
                self.delta = self.band_delta = float(level)
        self.margin = float(margin)
        self.system = base.system
        self._integrate = INTEGRATORS[base.integrator]
        self._h, self._substeps = base.task.dt / base.substeps, base.substeps
        self.interventions = 0
        self.steps = 0
        self._backup_elapsed: float | None = None  # time into the current backup plan (avoid)
        self._control_lo, self._control_hi = (np.asarray(b, dtype=np.float64)
                                              for b in self.system.control_set.bounds)

    # ------------------------------------------------------------------ value queries
    def _tau(self, after_step: bool) -> float:
        base = self.env.unwrapped
        if self.system.mode == "avoid":
            return self.system.horizon
        tau = base.time_to_go - (base.task.dt if after_step else 0.0)
        return min(max(tau, 0.0), self.system.horizon)

    def _value(self, s: list[float], tau: float) -> float:
        x = torch.tensor([s], dtype=torch.float32)
        with torch.no_grad():
            return float(self.value_function.value(x, tau)[0])

    def _lookahead(self, s: list[float], u: list[float]) -> list[float]:
        for _ in range(self._substeps):
            s = self._integrate(self.system, s, u, self._h, FloatOps)
        return s

    def _passes(self, value: float) -> bool:
        if self.system.mode == "avoid":
            return value > self.delta + self.margin
        return value < self.delta - self.margin

    def _backup_tau(self) -> float:
        """``tau`` of the safe control now: the backup plan's time left (avoid), the task's (reach)."""
        if self.system.mode == "avoid":
            elapsed = self._backup_elapsed or 0.0
            return max(self.system.horizon - elapsed, 0.0)
        return self._tau(False)

    def safe_action(self, state: np.ndarray | None = None, tau: float | None = None) -> np.ndarray:
        """The optimal safe control ``u*(x, grad V(x, tau))`` at ``state`` (default: the env's), as
        an action in [-1, 1]; ``tau`` defaults to the current backup plan's (module docstring)."""
        base = self.env.unwrapped
        s = base.state if state is None else np.asarray(state, dtype=np.float64)
        x = torch.tensor(s[None], dtype=torch.float32)
        tau = self._backup_tau() if tau is None else float(tau)
        with torch.no_grad():
            _, grad = self.value_function.value_and_gradient(x, tau)
        u = self.system.optimal_control(x, grad)[0].double().numpy()
        lo, hi = self._control_lo, self._control_hi
        return np.clip(2.0 * (u - lo) / (hi - lo) - 1.0, -1.0, 1.0).astype(np.float32)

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
        s = base.state.tolist()
        agent_action = np.asarray(action, dtype=np.float32)
        nxt = self._lookahead(s, base.control_of(agent_action))
        value = self._value(nxt, self._tau(True))
        active = not self._passes(value)
        backup_tau = None
        if active:
            if self._backup_elapsed is None:
                self._backup_elapsed = 0.0  # a new plan from the last state that passed
            backup_tau = self._backup_tau()
            applied = self.safe_action(tau=backup_tau)
            self._backup_elapsed += base.task.dt
        else:
            self._backup_elapsed = None
            applied = agent_action
        applied = np.array(applied, dtype=np.float32, copy=True)
        obs, reward, terminated, truncated, info = self.env.step(applied)
        self.steps += 1
        self.interventions += int(active)
        info = dict(info, filter_active=active, agent_action=agent_action,
                    applied_action=applied.copy(), lookahead_value=value, backup_tau=backup_tau)
        return obs, reward, terminated, truncated, info
