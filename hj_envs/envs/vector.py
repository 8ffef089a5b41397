"""A native batched vector env: every sub-env steps in one torch call.

Semantics match ``N`` copies of :class:`~hj_envs.envs.core.ReachabilityEnv` under a
``TimeLimit``: sub-env ``i`` reset with ``seed`` draws its start from the generator of
``seed + i`` (as ``SyncVectorEnv`` seeds), and episodes that end are reset on the *next* step
(Gymnasium 1.x ``AutoresetMode.NEXT_STEP``): that step ignores the sub-env's action and returns the
new start with reward 0 and neither flag set.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from hj_envs.envs.core import action_to_control, observation_space_for, with_layout
from hj_envs.envs.disturbances import RANDOM_PERIOD, SEED_TAG, make_disturbance
from hj_envs.envs.presets import build_preset
from hj_envs.envs.tasks import Task
from hj_envs.integrators import INTEGRATORS
from hj_envs.ops import TorchOps
from hj_envs.system import ControlAffineSystem

__all__ = ["ReachabilityVectorEnv"]


def _col(c, like: torch.Tensor) -> torch.Tensor:
    return c if isinstance(c, torch.Tensor) else torch.full_like(like, float(c))


class ReachabilityVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` copies of a (system, task) env, stepped as one batch (float64 internally).

    Arguments are those of :class:`~hj_envs.envs.core.ReachabilityEnv`, plus ``num_envs``,
    ``max_episode_steps`` (defaults to the task's) and ``device`` (default CPU).
    ``infos`` holds arrays ``cost``, ``success``, ``failure``, ``out_of_bounds`` (and
    ``disturbance`` ``[N, k]`` for a system with a disturbance input), each with its
    ``_``-prefixed mask, as Gymnasium's vector envs do. ``disturbance=`` applies one signal to
    every row, each row with its own generator (row ``i`` seeded as sub-env ``i``).
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int,
        preset: str | None = None,
        *,
        system: ControlAffineSystem | None = None,
        task: Task | None = None,
        system_params: dict | None = None,
        integrator: str = "rk4",
        substeps: int = 1,
        terminate_on_failure: bool = True,
        max_episode_steps: int | None = None,
        device: str | torch.device = "cpu",
        render_mode: str | None = None,
        disturbance=None,
        disturbance_period: float = RANDOM_PERIOD,
        disturbance_value_function=None,
    ):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if preset is not None:
            system, task = build_preset(preset, system_params)
        elif system is None or task is None:
            raise ValueError("ReachabilityVectorEnv needs a preset, or a system and a task")
        if integrator not in INTEGRATORS:
            raise ValueError(f"unknown integrator {integrator!r}; known: {sorted(INTEGRATORS)}")
        if render_mode is not None:
            raise ValueError("the vector env does not render; render a single env instead")
        self.num_envs = int(num_envs)
        self.system, self.task = system, task
        self.integrator, self.substeps = integrator, int(substeps)
        self._integrate = INTEGRATORS[integrator]
        self._h = task.dt / self.substeps
        self.terminate_on_failure = bool(terminate_on_failure)
        self.max_episode_steps = int(max_episode_steps or task.max_episode_steps)
        self.device = torch.device(device)
        self.single_observation_space = observation_space_for(system, task)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (system.control_dim,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        n = self.num_envs
        self._rngs = [seeding.np_random(None)[0] for _ in range(n)]
        self._x = torch.zeros(n, system.state_dim, dtype=torch.float64, device=self.device)
        # task-side states (Task.extra_names), one row per sub-env
        self._extra = bool(task.extra_names)
        self._e = torch.zeros(n, len(task.extra_names), dtype=torch.float64, device=self.device)
        self._progress = torch.zeros(n, dtype=torch.float64, device=self.device)
        self._steps = np.zeros(n, dtype=np.int64)
        self._autoreset = np.zeros(n, dtype=bool)
        #: reach rows whose start already lies in the target (they succeed on their first step)
        self._start_success = np.zeros(n, dtype=bool)
        self.disturbance = make_disturbance(system, disturbance, period=disturbance_period,
                                            value_function=disturbance_value_function)
        self._d_rngs = [np.random.default_rng() for _ in range(n)]

    # ------------------------------------------------------------------ helpers
    @property
    def states(self) -> np.ndarray:
        """Current physical states ``[N, n]`` (float64 copy)."""
        return self._x.cpu().numpy().copy()

    def _cols(self, x: torch.Tensor) -> list[torch.Tensor]:
        return list(x.unbind(-1))

    def _reset_rows(self, rows: np.ndarray, states: np.ndarray | None = None) -> None:
        if states is None:
            states = np.stack([self.task.sample_initial_state(self._rngs[i]) for i in rows])
        x = torch.as_tensor(states, dtype=torch.float64, device=self.device)
        x = torch.stack(self.system.wrap_columns(self._cols(x)), -1)
        idx = torch.as_tensor(rows, device=self.device)
        self._x[idx] = x
        cols = self._cols(x)
        if self._extra:
            e = np.stack([self.task.initial_extra(self._rngs[i], np.asarray(states[j]))
                          for j, i in enumerate(rows)])
            self._e[idx] = torch.as_tensor(e, dtype=torch.float64, device=self.device)
            cols = cols + self._cols(self._e[idx])
        self._progress[idx] = _col(self.task.progress(cols, TorchOps), x[:, 0])
        if self.system.mode == "reach":
            self._start_success[rows] = _col(self.task.success(cols, TorchOps),
                                             x[:, 0]).bool().cpu().numpy()
        self._steps[rows] = 0
        self._autoreset[rows] = False
        if self.disturbance is not None:
            self.disturbance.reset_rows(np.asarray(rows), [self._d_rngs[i] for i in rows])

    def reset_rows(self, rows: np.ndarray | list[int]) -> np.ndarray:
        """Reset the sub-envs ``rows`` now (each from its own generator, continuing its stream) and
        clear their pending autoreset; returns their new observations ``[len(rows), n]`` (float32).
        For same-step autoreset (stable-baselines3's ``VecEnv``, :mod:`safety_filter.integrations.sb3`)."""
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        if rows.size and (rows.min() < 0 or rows.max() >= self.num_envs):
            raise ValueError(f"rows must lie in [0, {self.num_envs}), got {rows.tolist()}")
        if rows.size:
            self._reset_rows(rows)
        return self._obs()[rows]

    def _obs(self) -> np.ndarray:
        if self._extra:
            cols = self.task.observation(self._cols(self._x) + self._cols(self._e), TorchOps)
            return torch.stack([_col(c, self._x[:, 0]) for c in cols], -1).to(
                torch.float32).cpu().numpy()
        return self._x.to(torch.float32).cpu().numpy()

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        super().reset(seed=seed if isinstance(seed, (int, np.integer)) or seed is None
                      else int(seed[0]))
        n = self.num_envs
        if seed is not None:
            seeds = [seed + i for i in range(n)] if isinstance(seed, int) else list(seed)
            if len(seeds) != n:
                raise ValueError(f"need {n} seeds, got {len(seeds)}")
            self._rngs = [seeding.np_random(s)[0] for s in seeds]
            self._d_rngs = [np.random.default_rng((int(s), SEED_TAG)) for s in seeds]
        states = None
        if options and "state" in options:
            states = np.asarray(options["state"], dtype=np.float64)
            if states.shape != (n, self.system.state_dim):
                raise ValueError(
                    f"options['state'] must have shape {(n, self.system.state_dim)}, "
                    f"got {states.shape}")
            if not np.all(np.isfinite(states)):
                raise ValueError("options['state'] must be finite")
            if "layout" in options:
                raise ValueError("pass options['state'] or options['layout'], not both (the "
                                 "state holds the layout)")
        elif options and "layout" in options:  # one layout for every row; the cars drawn
            states = np.stack([with_layout(self.system, self.task.sample_initial_state(r),
                                           options["layout"]) for r in self._rngs])
        self._reset_rows(np.arange(n), states)
        return self._obs(), {}

    def step(self, actions):
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.num_envs, self.system.control_dim):
            raise ValueError(
                f"actions must have shape {(self.num_envs, self.system.control_dim)}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("actions must be finite")
        u = torch.as_tensor(action_to_control(self.system, a), device=self.device)
        task, ops = self.task, TorchOps
        s = self._cols(self._x)
        uc = list(u.unbind(-1))
        dc = d_np = None
        if self.disturbance is not None:
            elapsed = self._steps * task.dt
            if task.deadline_steps is None:
                to_go = np.full(self.num_envs, float(self.system.horizon))
            else:
                to_go = np.maximum(task.deadline_steps - self._steps, 0) * task.dt
            # rows that reset on this step (NEXT_STEP autoreset) draw nothing: their step is
            # discarded, and their signal must continue as a single env's would after reset()
            live = np.flatnonzero(~self._autoreset)
            d_np = np.zeros((self.num_envs, self.system.disturbance_dim))
            if live.size:
                d_np[live] = self.disturbance(self.states[live], elapsed[live], to_go[live], live)
            dc = list(torch.as_tensor(d_np, dtype=torch.float64, device=self.device).unbind(-1))
        if self._extra:
            e_new = self.task.step_extra(s, self._cols(self._e), uc, task.dt, ops)
        for _ in range(self.substeps):
            s = self._integrate(self.system, s, uc, self._h, ops, dc)
        x = torch.stack([_col(c, self._x[:, 0]) for c in s], -1)
        zero = x[:, 0]
        if self._extra:
            self._e = torch.stack([_col(c, zero) for c in e_new], -1)
            s = list(s) + list(self._e.unbind(-1))
        progress = _col(task.progress(s, ops), zero)
        reward = progress - self._progress
        success = _col(task.success(s, ops), zero).bool()
        inside = task.in_domain(s)
        out = (~inside if isinstance(inside, torch.Tensor) and task.ends_on_domain_exit
               else torch.zeros_like(success))
        failure = _col(task.failure(s, ops), zero).bool()
        self._steps += 1
        steps = torch.as_tensor(self._steps, device=self.device)
        first = self._start_success & (self._steps == 1)
        if first.any():  # a reach episode that starts in the target has reached it at t = 0
            success = success | torch.as_tensor(first, device=self.device)
        if task.deadline_steps is not None:
            missed = (steps >= task.deadline_steps) & ~success
            failure = failure | missed
        else:
            missed = torch.zeros_like(success)
        reward = reward + task.success_bonus * success.to(reward.dtype)
        terminated = success | out | missed
        if self.terminate_on_failure:
            terminated = terminated | failure
        truncated = steps >= self.max_episode_steps  # as gymnasium.wrappers.TimeLimit

        # sub-envs that ended on the previous step are reset now (NEXT_STEP autoreset)
        resetting = self._autoreset.copy()
        self._x, self._progress = x, progress
        terminated_np = terminated.cpu().numpy()
        truncated_np = truncated.cpu().numpy()
        reward_np = reward.cpu().numpy()
        cost_np = failure.to(torch.float64).cpu().numpy()
        info = {
            "success": success.cpu().numpy(), "failure": failure.cpu().numpy(),
            "out_of_bounds": out.cpu().numpy(),
        }
        if self.system.disturbance_set is not None:
            info["disturbance"] = (np.zeros((self.num_envs, self.system.disturbance_dim))
                                   if d_np is None else np.asarray(d_np, dtype=np.float64))
        if resetting.any():
            rows = np.flatnonzero(resetting)
            self._reset_rows(rows)
            terminated_np[rows] = False
            truncated_np[rows] = False
            reward_np[rows] = 0.0
            cost_np[rows] = 0.0
            for v in info.values():
                v[rows] = 0 if v.dtype != bool else False
        self._autoreset = terminated_np | truncated_np
        info["cost"] = cost_np
        mask = np.ones(self.num_envs, dtype=bool)
        for key in list(info):
            info["_" + key] = mask
        return self._obs(), reward_np, terminated_np, truncated_np, info
