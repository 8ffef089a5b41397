"""One Gymnasium env class for every (system, task) pair."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from hj_envs.envs.actions import action_to_control, control_to_action
from hj_envs.envs.disturbances import RANDOM_PERIOD, SEED_TAG, make_disturbance
from hj_envs.envs.presets import build_preset
from hj_envs.envs.tasks import Task
from hj_envs.integrators import INTEGRATORS
from hj_envs.ops import FloatOps
from hj_envs.system import ControlAffineSystem

__all__ = ["ReachabilityEnv", "action_to_control", "control_to_action", "observation_space_for",
           "with_layout"]

#: observation bounds of the exit dimensions are the domain widened by this fraction of its width
#: on each side (an episode ends as soon as the state leaves them, so observations stay inside)
OBS_MARGIN = 0.1
#: other non-periodic dimensions (the rocket's velocities and rate) may leave the domain; their
#: bounds are widened by this many widths (the rocket's rate, +-10 rad/s, gets +-210: 2.8 s of
#: full torque from rest, past its 1 s episodes); parameter dimensions keep their box exactly
OBS_FREE_MARGIN = 10.0


def observation_space_for(system: ControlAffineSystem, task: Task | None = None
                          ) -> gym.spaces.Box:
    low = np.array(system.domain_low, dtype=np.float64)
    high = np.array(system.domain_high, dtype=np.float64)
    exits = np.zeros(system.state_dim, dtype=bool)
    exits[list(system.exit_dims)] = True
    margin = np.where(exits, OBS_MARGIN, OBS_FREE_MARGIN) * (high - low)
    margin[list(system.param_dims)] = 0.0  # parameters never move: their box is exact
    periodic = np.zeros(system.state_dim, dtype=bool)
    periodic[list(system.periodic_dims)] = True
    low = np.where(periodic, low, low - margin)
    high = np.where(periodic, high, high + margin)
    if task is not None:  # the task's features after the state
        lo_x, hi_x = task.observation_extra_bounds()
        low, high = np.concatenate([low, lo_x]), np.concatenate([high, hi_x])
    return gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)


def with_layout(system: ControlAffineSystem, x: np.ndarray, layout: dict) -> np.ndarray:
    """The initial state ``x`` ``[n]`` with the parameter dimensions named in ``layout`` (a
    ``{name: value}`` dict, e.g. ``{"ox": 0.1, "oy": 0.0, "radius": 0.25}``) set; the others keep
    their drawn values. Names that are not parameter dimensions and values outside the layout
    box are refused."""
    if not system.param_dims:
        raise ValueError(f"{system.name} has no parameter dimensions: no layout to fix")
    if not isinstance(layout, dict):
        raise ValueError(f"options['layout'] must be a dict {{name: value}} of "
                         f"{', '.join(system.param_names)}, got {type(layout).__name__}")
    bad = [k for k in layout if k not in system.param_names]
    if bad:
        raise ValueError(f"options['layout']: {', '.join(map(repr, bad))} not among the layout's "
                         f"parameters ({', '.join(system.param_names)})")
    x = np.array(x, dtype=np.float64)
    for i, v in system.check_fixed(layout).items():
        x[i] = v
    return x


class ReachabilityEnv(gym.Env):
    """A reachability system driven by a task.

    ## Dynamics
    The system's own ``dx/dt = f(x) + G(x) u (+ E(x) d)`` (``env.unwrapped.system``), integrated
    with a fixed step ``task.dt`` (RK4 by default) and the action (and disturbance) held over the
    step. Systems with a disturbance input take ``disturbance=`` (:mod:`hj_envs.envs.disturbances`:
    ``"none"``, ``"random"``, ``"adversarial"`` or a callable ``(state, t) -> d``); the applied
    ``d`` is ``info["disturbance"]`` (zeros with ``"none"``).

    ## Action space
    ``Box(-1, 1, (m,), float32)``, mapped affinely to the control bounds (e.g. ``[-1.1, 1.1]`` rad/s
    of steering for Dubins3D). Out-of-range actions are clipped to ``[-1, 1]`` (as the safety
    filter clips an agent's action); an action of another shape than ``(m,)`` (a bare scalar or a
    ``(1, m)`` array included) and a non-finite action raise ``ValueError``.

    ## Observation space
    The physical state (float32), e.g. ``(px, py, theta)``; angles in ``[-pi, pi)``.

    ## Reward
    The increase of the task's progress potential (see :mod:`hj_envs.envs.tasks`) plus
    ``task.success_bonus`` on the step that succeeds.

    ## Cost
    ``info["cost"] = 1.0`` on a step whose state is in the failure set (avoid: the target, e.g.
    the obstacle; reach: out of the domain or the deadline missed), else ``0.0``.

    ## Starting state
    Drawn by the task from ``self.np_random``; ``reset(options={"state": x})`` sets it instead. A
    state given that way may lie in the failure set (to evaluate from anywhere): the reset's
    ``info`` then has ``cost = 1.0`` and ``failure = True``, and the episode ends on its first step
    (with ``terminate_on_failure``). A system with parameter dimensions (a randomised layout)
    draws them with the state; ``reset(options={"layout": {"ox": 0.1, ...}})`` fixes some or all
    of them (:func:`with_layout`). A reach episode whose start lies in the target has reached
    it at ``t = 0`` (as the certificate counts it: ``J = min_{k >= 0} l(x_k)``): the reset's
    ``info`` has ``success = True`` and the first step ends the episode with success.

    ## Episode end
    Terminated on success, on leaving the domain, on failure (if ``terminate_on_failure``), and for
    reach tasks at the deadline; truncated by the registered ``max_episode_steps``.

    ## Arguments
    * ``preset``: a registered pair (``"dubins3d-avoid"``, ...), or pass ``system`` and ``task``;
    * ``system_params``: overrides of the preset system's parameters;
    * ``integrator``: ``"rk4"`` or ``"euler"``; ``substeps``: integration steps per env step;
    * ``terminate_on_failure``: end the episode on entering the failure set (default True);
    * ``render_mode``: ``"rgb_array"`` or ``"human"``;
    * ``disturbance``, ``disturbance_period`` (seconds, ``"random"``),
      ``disturbance_value_function`` (``"adversarial"``; default: the system's registered
      adversary): see :mod:`hj_envs.envs.disturbances`. The random signal's generator is seeded
      by ``reset(seed=...)`` on a stream of its own, so initial states do not depend on it.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 20}

    def __init__(
        self,
        preset: str | None = None,
        *,
        system: ControlAffineSystem | None = None,
        task: Task | None = None,
        system_params: dict | None = None,
        integrator: str = "rk4",
        substeps: int = 1,
        terminate_on_failure: bool = True,
        render_mode: str | None = None,
        disturbance: Any = "none",
        disturbance_period: float = RANDOM_PERIOD,
        disturbance_value_function: Any = None,
    ):
        if preset is not None:
            if system is not None or task is not None:
                raise ValueError("pass either preset or system and task, not both")
            system, task = build_preset(preset, system_params)
        elif system is None or task is None:
            raise ValueError("ReachabilityEnv needs a preset, or a system and a task")
        if integrator not in INTEGRATORS:
            raise ValueError(f"unknown integrator {integrator!r}; known: {sorted(INTEGRATORS)}")
        if int(substeps) < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}")
        self.system, self.task = system, task
        self.integrator, self.substeps = integrator, int(substeps)
        self._integrate = INTEGRATORS[integrator]
        self._h = task.dt / self.substeps
        self.terminate_on_failure = bool(terminate_on_failure)
        self.render_mode = render_mode
        self.observation_space = observation_space_for(system, task)
        m = system.control_dim
        self.action_space = gym.spaces.Box(-1.0, 1.0, (m,), dtype=np.float32)
        lo, hi = system.control_set.bounds
        self._c_lo = tuple(lo)
        self._c_span = tuple(h - l for l, h in zip(lo, hi))
        self._is_box = type(system.control_set).__name__ == "Box"
        self._s: list[float] = []
        self._e: list[float] = []  # task-side states (Task.extra_names)
        self._start_success = False  # a reach start inside the target (reset)
        self._extra = bool(task.extra_names)
        self._steps = 0
        self._progress = 0.0
        self._renderer = None
        self.disturbance = make_disturbance(system, disturbance, period=disturbance_period,
                                            value_function=disturbance_value_function)
        self._d_zero = np.zeros(system.disturbance_dim)
        self._d_rng: np.random.Generator | None = None

    # ------------------------------------------------------------------ state access
    @property
    def state(self) -> np.ndarray:
        """The current physical state (float64 copy)."""
        return np.array(self._s, dtype=np.float64)

    @property
    def time_to_go(self) -> float:
        """Seconds left before a reach task's deadline (the system horizon for avoid tasks)."""
        if self.task.deadline_steps is None:
            return self.system.horizon
        return max(self.task.deadline_steps - self._steps, 0) * self.task.dt

    def _obs(self) -> np.ndarray:
        if self._extra:
            return np.array(self.task.observation(self._s + self._e, FloatOps), dtype=np.float32)
        return np.array(self._s, dtype=np.float32)

    @property
    def task_state(self) -> np.ndarray:
        """The task-side states (``task.extra_names``; empty for most tasks), float64 copy."""
        return np.array(self._e, dtype=np.float64)

    def _info(self, **extra: Any) -> dict:
        return {"cost": 0.0, "target": float(self.system.target_columns(self._s, FloatOps)),
                "time_to_go": self.time_to_go, **extra}

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "state" in options:
            x = np.asarray(options["state"], dtype=np.float64).reshape(-1)
            if x.shape != (self.system.state_dim,):
                raise ValueError(
                    f"options['state'] must have {self.system.state_dim} entries, got {x.shape}")
            if not np.all(np.isfinite(x)):
                raise ValueError("options['state'] must be finite")
            if "layout" in options:
                raise ValueError("pass options['state'] or options['layout'], not both (the "
                                 "state holds the layout)")
        else:
            x = self.task.sample_initial_state(self.np_random)
            if "layout" in options:
                x = with_layout(self.system, x, options["layout"])
        self._s = self.system.wrap_columns(x.tolist())
        self._steps = 0
        if self._extra:
            self._e = [float(v) for v in self.task.initial_extra(self.np_random, np.asarray(x))]
        self._progress = float(self.task.progress(self._s + self._e, FloatOps))
        if self.disturbance is not None:
            if seed is not None or self._d_rng is None:
                self._d_rng = np.random.default_rng(None if seed is None else (int(seed), SEED_TAG))
            self.disturbance.reset_rows(np.zeros(1, dtype=np.int64), [self._d_rng])
        if self.render_mode == "human":
            self.render()
        failure = bool(self.task.failure(self._s, FloatOps))
        # a reach episode that starts in the target has reached it at t = 0 (the certificate's
        # J = min over k >= 0 of l(x_k)): it succeeds on its first step
        self._start_success = (self.system.mode == "reach"
                               and bool(self.task.success(self._s + self._e, FloatOps)))
        info = self._info(cost=1.0 if failure else 0.0, failure=failure)
        if self._start_success:
            info["success"] = True
        return self._obs(), info

    def control_of(self, action: np.ndarray) -> list[float]:
        """The physical control for an action in ``[-1, 1]^m`` (clipped; then projected onto the
        control set when it is not a box). Plain-float arithmetic: this is the env's hot path."""
        arr = np.asarray(action, dtype=np.float64)
        if arr.shape != (self.system.control_dim,):
            raise ValueError(f"action must have shape ({self.system.control_dim},) like the action "
                             f"space, got shape {arr.shape}")
        a = arr.tolist()
        u = []
        for v, lo, span in zip(a, self._c_lo, self._c_span):
            if not math.isfinite(v):
                raise ValueError(f"action must be finite, got {a}")
            u.append(lo + 0.5 * ((-1.0 if v < -1.0 else 1.0 if v > 1.0 else v) + 1.0) * span)
        if not self._is_box:
            u = self.system.control_set.project(np.asarray(u)).tolist()
        return u

    def step(self, action):
        if not self._s:
            raise RuntimeError("call reset() before step()")
        u = self.control_of(action)
        s = self._s
        d = None
        if self.disturbance is not None:
            d = self.disturbance(np.asarray([s], dtype=np.float64),
                                 np.asarray([self._steps * self.task.dt]),
                                 np.asarray([self.time_to_go]))[0].tolist()
        if self._extra:
            self._e = self.task.step_extra(s, self._e, u, self.task.dt, FloatOps)
        for _ in range(self.substeps):
            s = self._integrate(self.system, s, u, self._h, FloatOps, d)
        self._s = s
        self._steps += 1
        task = self.task
        if self._extra:
            s = s + self._e  # the task methods see the task-side states after the system's
        progress = float(task.progress(s, FloatOps))
        reward = progress - self._progress
        self._progress = progress
        success = bool(task.success(s, FloatOps)) or (self._steps == 1 and self._start_success)
        out = task.ends_on_domain_exit and not task.in_domain(s)
        failure = bool(task.failure(s, FloatOps))
        missed = (task.deadline_steps is not None and self._steps >= task.deadline_steps
                  and not success)
        failure = failure or missed
        if success:
            reward += task.success_bonus
        terminated = success or out or missed or (failure and self.terminate_on_failure)
        info = self._info(cost=1.0 if failure else 0.0, success=success, failure=failure,
                          out_of_bounds=out)
        if self.system.disturbance_set is not None:
            info["disturbance"] = self._d_zero.copy() if d is None else np.asarray(d)
        if self.render_mode == "human":
            self.render()
        return self._obs(), float(reward), bool(terminated), False, info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode at creation")
            return None
        if self._renderer is None:
            from hj_envs.envs.render import Renderer

            self._renderer = Renderer(self.system, self.task, human=self.render_mode == "human")
        return self._renderer.draw(np.asarray(self._s))

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
