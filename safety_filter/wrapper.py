"""A least-restrictive safety filter as a Gymnasium wrapper.

Given a verified level ``delta`` (the certificate), the agent's action is applied while the state
stays well inside the recovered set, and replaced by the value function's optimal safe control
``u*(x, grad V(x, tau))`` when it would not:

* avoid: the recovered safe set is ``{x : V(x, T) > delta}``. The agent's action ``a`` is kept if
  the state it leads to after one env step, ``x'``, has ``V(x', T) > delta + margin``
  (one-step look-ahead with the env's own integrator); otherwise the safe control is applied.
* reach: the recovered reach set is ``{x : V(x, tau) < delta}`` with ``tau`` the time left to the
  task's deadline; the agent's action is kept if ``V(x', tau - dt) < delta - margin``.

Inside the certified set the safe control keeps the state there (with the certificate's
probability); the margin absorbs the look-ahead's discretisation. ``info`` gains
``filter_active`` (bool), ``agent_action`` and ``lookahead_value`` (``V`` at the state the agent's
action leads to: the new state itself whenever the filter let the action pass).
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
    certificate JSON file. A certificate must be certified (an uncertified, non-converged result is
    refused) and, when it records a binding and ``value_function`` is given, bound to exactly that
    value function and its system."""
    from safety_filter.certificate import check_binding, load_certificate

    if isinstance(certificate, (str, os.PathLike)):
        certificate = load_certificate(certificate, value_function)
    if isinstance(certificate, (int, float)):
        delta, record = float(certificate), None
    elif isinstance(certificate, Mapping):
        record = certificate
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
        if value_function is not None and "value_function" in record and "system" in record:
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
    """

    def __init__(self, env: gym.Env, value_function: ValueFunction, certificate: Any,
                 margin: float = 0.0):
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
        self.delta = delta_from_certificate(certificate, value_function)
        self.margin = float(margin)
        self.system = base.system
        self._integrate = INTEGRATORS[base.integrator]
        self._h, self._substeps = base.task.dt / base.substeps, base.substeps
        self.interventions = 0
        self.steps = 0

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

    def safe_action(self, state: np.ndarray | None = None) -> np.ndarray:
        """The optimal safe control at ``state`` (default: the env's), as an action in [-1, 1]."""
        base = self.env.unwrapped
        s = base.state if state is None else np.asarray(state, dtype=np.float64)
        x = torch.tensor(s[None], dtype=torch.float32)
        with torch.no_grad():
            _, grad = self.value_function.value_and_gradient(x, self._tau(False))
        u = self.system.optimal_control(x, grad)[0].double().numpy()
        lo, hi = (np.asarray(b) for b in self.system.control_set.bounds)
        return np.clip(2.0 * (u - lo) / (hi - lo) - 1.0, -1.0, 1.0).astype(np.float32)

    # ------------------------------------------------------------------ gymnasium API
    def step(self, action):
        base = self.env.unwrapped
        s = base.state.tolist()
        agent_action = np.asarray(action, dtype=np.float32)
        nxt = self._lookahead(s, base.control_of(agent_action))
        value = self._value(nxt, self._tau(True))
        active = not self._passes(value)
        applied = self.safe_action() if active else agent_action
        obs, reward, terminated, truncated, info = self.env.step(applied)
        self.steps += 1
        self.interventions += int(active)
        info = dict(info, filter_active=active, agent_action=agent_action,
                    lookahead_value=value)
        return obs, reward, terminated, truncated, info
