"""Disturbance signals for envs whose system has a disturbance input: ``dx/dt = f + G u + E d``.

An env built with ``disturbance=`` asks its signal for ``d`` once per env step (zero-order hold
over the step, as for the control) and reports it in ``info["disturbance"]``. A signal maps a
batch of states to a batch of disturbances, so one object serves a single env (``B = 1``) and a
vector env (``B = num_envs``, one row per sub-env):

    d = signal(states [B, n] float64, elapsed [B] seconds since the row's reset,
               time_to_go [B] seconds, rows [B] the rows' indices (default 0 .. B - 1))
        ->  [B, k] float64, inside the disturbance box

Kinds (:func:`make_disturbance`):

* ``"none"``: no disturbance input at all (``d`` is not passed to the integrator);
* ``"random"``: piecewise constant, uniform on the box, redrawn every ``period`` seconds from the
  row's own generator (seeded by the env's ``reset(seed=...)``), so an episode's signal is fixed
  by its seed;
* ``"adversarial"``: the best response to a value function, ``d*(x, grad V(x, tau))``
  (:meth:`~hj_envs.system.ControlAffineSystem.optimal_disturbance`: the extreme point of the box
  that opposes the control), with ``tau = T`` for avoid (the stationary safe set) and
  ``tau = clip(time_to_go, 0, T)`` for reach. The value function is the one given, or the
  default registered for the system (:func:`register_default_adversary`; the shipped model's,
  registered by :mod:`training.pretrained` when it is imported; a grid value works too);
* ``"pursuit"`` (Air3D only): pure-pursuit guidance, the pursuer turns towards the evader,
  ``d = clip(gain * wrap(atan2(-y, -x) - psi), -omega_p, omega_p)`` (:class:`PursuitDisturbance`);
* a callable ``(state [n], t) -> d [k]``, applied row by row; its output must lie in the box
  (a ``ValueError`` otherwise);
* a :class:`DisturbanceSignal` instance.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from hj_envs.system import ControlAffineSystem

__all__ = ["DISTURBANCE_KINDS", "SEED_TAG", "AdversarialDisturbance", "CallableDisturbance",
           "DisturbanceSignal", "PursuitDisturbance", "RandomDisturbance", "default_adversary",
           "make_disturbance", "register_default_adversary"]

DISTURBANCE_KINDS = ("none", "random", "adversarial", "pursuit")
#: default switching period of the random signal (seconds)
RANDOM_PERIOD = 0.25
#: tolerance of the box check on a callable's output
BOX_ATOL = 1e-9

#: stream tag of the disturbance generators derived from an env's reset seed (independent of the
#: initial-state stream, which stays what it is without a disturbance)
SEED_TAG = 0xD157

#: (system, zero-argument loader of the default adversary's value function), newest last
_DEFAULT_ADVERSARIES: list[tuple[ControlAffineSystem, Callable[[], Any]]] = []


def register_default_adversary(system: ControlAffineSystem, loader: Callable[[], Any]) -> None:
    """Make ``loader()`` (a value function for ``system``) the default value function of
    ``disturbance="adversarial"`` for envs of exactly that system (same name, mode and
    parameters). A later registration for the same system replaces an earlier one."""
    _DEFAULT_ADVERSARIES[:] = [(s, f) for s, f in _DEFAULT_ADVERSARIES if not s.same_as(system)]
    _DEFAULT_ADVERSARIES.append((system, loader))


def default_adversary(system: ControlAffineSystem) -> Any:
    """The registered default adversary's value function for ``system``, or a ``ValueError``."""
    for registered, loader in _DEFAULT_ADVERSARIES:
        if registered.same_as(system):
            return loader()
    known = sorted({s.name for s, _ in _DEFAULT_ADVERSARIES})
    raise ValueError(
        f"disturbance='adversarial' needs a value function for {system.spec()}: pass "
        "disturbance_value_function=..., or import training (it registers the shipped models' "
        f"values; registered for: {known or 'none'})")


class DisturbanceSignal:
    """Base class: ``reset_rows(rows, rngs)`` at each row's reset, ``__call__`` per step."""

    def __init__(self, system: ControlAffineSystem):
        if system.disturbance_set is None:
            raise ValueError(f"{system.name} has no disturbance input (its disturbance_set is "
                             "None); only disturbance='none' applies")
        self.system = system
        lo, hi = system.disturbance_set.bounds
        self.low, self.high = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)

    @property
    def dim(self) -> int:
        return int(self.low.size)

    def reset_rows(self, rows: np.ndarray, rngs: list[np.random.Generator]) -> None:
        """Called when the rows ``rows`` reset; ``rngs[i]`` is row ``rows[i]``'s generator."""

    def __call__(self, states: np.ndarray, elapsed: np.ndarray, time_to_go: np.ndarray,
                 rows: np.ndarray | None = None) -> np.ndarray:
        raise NotImplementedError

    def describe(self) -> str:
        return type(self).__name__


class RandomDisturbance(DisturbanceSignal):
    """Uniform on the box, held for ``period`` seconds (module docstring)."""

    def __init__(self, system: ControlAffineSystem, period: float = RANDOM_PERIOD):
        super().__init__(system)
        if not (np.isfinite(period) and period > 0):
            raise ValueError(f"disturbance_period must be finite and > 0, got {period}")
        self.period = float(period)
        self._held = np.zeros((0, self.dim))
        self._next = np.zeros(0)
        self._rngs: list[np.random.Generator] = []

    def _ensure(self, n: int) -> None:
        if self._held.shape[0] < n:
            grow = n - self._held.shape[0]
            self._held = np.concatenate([self._held, np.zeros((grow, self.dim))])
            self._next = np.concatenate([self._next, np.zeros(grow)])
            self._rngs += [np.random.default_rng(0) for _ in range(grow)]

    def reset_rows(self, rows, rngs):
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        if rows.size:
            self._ensure(int(rows.max()) + 1)
        for r, g in zip(rows.tolist(), rngs):
            self._rngs[r] = g
            self._next[r] = 0.0  # draw on the first step

    def __call__(self, states, elapsed, time_to_go, rows=None):
        rows = np.arange(states.shape[0]) if rows is None else np.asarray(rows, dtype=np.int64)
        if rows.size:
            self._ensure(int(rows.max()) + 1)
        elapsed = np.asarray(elapsed, dtype=np.float64)
        # a row redraws when its elapsed time reaches its next switching time (rounding-safe)
        due = elapsed >= self._next[rows] - 1e-9 * self.period
        for i in np.flatnonzero(due).tolist():
            r = int(rows[i])
            self._held[r] = self._rngs[r].uniform(self.low, self.high)
            self._next[r] = float(elapsed[i]) + self.period
        return self._held[rows].copy()

    def describe(self) -> str:
        return f"random(period={self.period:g} s)"


class AdversarialDisturbance(DisturbanceSignal):
    """``d*(x, grad V(x, tau))`` of ``value_function`` (module docstring)."""

    def __init__(self, system: ControlAffineSystem, value_function: Any):
        super().__init__(system)
        if not value_function.system.same_as(system):
            raise ValueError(f"the adversary's value function is for {value_function.system.spec()}"
                             f", the env's system is {system.spec()}")
        self.value_function = value_function

    def __call__(self, states, elapsed, time_to_go, rows=None):
        horizon = float(self.system.horizon)
        x = torch.as_tensor(np.asarray(states), dtype=torch.float32)
        if self.system.mode == "avoid":
            tau: Any = horizon
        else:
            tau = torch.as_tensor(np.clip(time_to_go, 0.0, horizon), dtype=torch.float32)
        with torch.no_grad():
            _, grad = self.value_function.value_and_gradient(x, tau)
            d = self.system.optimal_disturbance(x, grad)
        return d.to(torch.float64).cpu().numpy()

    def describe(self) -> str:
        return "adversarial(best response to a value function)"


class PursuitDisturbance(DisturbanceSignal):
    """Air3D's pursuer flying pure pursuit: it turns its heading towards the evader at
    ``gain`` (1/s) times the heading error, saturated at its turn rate (module docstring). The
    evader is at ``-(x, y)`` from the pursuer in the evader's frame, where the pursuer's heading is
    ``psi``."""

    def __init__(self, system: ControlAffineSystem, gain: float = 4.0):
        super().__init__(system)
        if system.name != "air3d":
            raise ValueError(f"disturbance='pursuit' is Air3D's pursuer; {system.name} has none")
        self.gain = float(gain)

    def __call__(self, states, elapsed, time_to_go, rows=None):
        x, y, psi = states[:, 0], states[:, 1], states[:, 2]
        err = np.arctan2(-y, -x) - psi
        err = (err + np.pi) % (2 * np.pi) - np.pi
        return np.clip(self.gain * err, self.low[0], self.high[0])[:, None]

    def describe(self) -> str:
        return f"pursuit(gain={self.gain:g})"


class CallableDisturbance(DisturbanceSignal):
    """A user's ``fn(state [n], t) -> d [k]``, row by row, checked against the box."""

    def __init__(self, system: ControlAffineSystem, fn: Callable[[np.ndarray, float], Any]):
        super().__init__(system)
        self.fn = fn

    def __call__(self, states, elapsed, time_to_go, rows=None):
        out = np.empty((states.shape[0], self.dim))
        for r in range(states.shape[0]):
            d = np.asarray(self.fn(np.array(states[r]), float(elapsed[r])), dtype=np.float64)
            d = d.reshape(-1) if d.ndim <= 1 else d
            if d.shape != (self.dim,):
                raise ValueError(f"the disturbance callable must return {self.dim} values, got "
                                 f"shape {d.shape}")
            if not np.all(np.isfinite(d)) or np.any(d < self.low - BOX_ATOL) \
                    or np.any(d > self.high + BOX_ATOL):
                raise ValueError(f"the disturbance callable returned {d.tolist()}, outside the "
                                 f"disturbance box [{self.low.tolist()}, {self.high.tolist()}]")
            out[r] = d
        return out

    def describe(self) -> str:
        return f"callable({getattr(self.fn, '__name__', type(self.fn).__name__)})"


def make_disturbance(system: ControlAffineSystem, disturbance: Any = "none", *,
                     period: float = RANDOM_PERIOD, value_function: Any = None
                     ) -> DisturbanceSignal | None:
    """The signal for an env's ``disturbance=`` argument (module docstring); None for ``"none"``.
    ``ValueError`` for an unknown kind, or any kind but ``"none"`` on a system without a
    disturbance input."""
    if disturbance is None or (isinstance(disturbance, str) and disturbance == "none"):
        return None
    if isinstance(disturbance, DisturbanceSignal):
        if not disturbance.system.same_as(system):
            raise ValueError("the disturbance signal is for another system")
        return disturbance
    if isinstance(disturbance, str):
        if disturbance == "random":
            return RandomDisturbance(system, period)
        if disturbance == "pursuit":
            return PursuitDisturbance(system)
        if disturbance == "adversarial":
            vf = value_function if value_function is not None else default_adversary(system)
            return AdversarialDisturbance(system, vf)
        raise ValueError(f"disturbance must be one of {DISTURBANCE_KINDS}, a callable "
                         f"(state, t) -> d or a DisturbanceSignal, got {disturbance!r}")
    if callable(disturbance):
        return CallableDisturbance(system, disturbance)
    raise TypeError(f"disturbance must be a kind name, a callable or a DisturbanceSignal, got "
                    f"{type(disturbance).__name__}")
