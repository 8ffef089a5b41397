"""stable-baselines3 on the native batched env, with or without the safety filter.

SB3 cannot consume a Gymnasium ``VectorEnv``; :class:`NativeVecEnv` is an SB3 ``VecEnv`` backed by
:class:`hj_envs.ReachabilityVectorEnv` (one torch step for all ``N`` rows) and, optionally, the
batched filter core :class:`~safety_filter.filtering.core.SafetyFilter` (one batched look-ahead and one
batched backup query per step). It keeps SB3's conventions:

* ``step`` returns ``(obs [N, n] float32, rewards [N] float32, dones [N] bool, infos)``, ``infos`` a
  list of ``N`` dicts; a row whose episode ended is reset *in the same step* (SB3 auto-reset): the
  returned observation is the new episode's first one, the last one is in
  ``infos[i]["terminal_observation"]``, ``infos[i]["TimeLimit.truncated"]`` marks time-outs, and
  ``infos[i]["episode"] = {"r", "l", "t", "cost", "interventions"}`` and ``infos[i]["is_success"]``
  feed SB3's ``ep_rew_mean``/``ep_len_mean``/``success_rate`` (as its ``Monitor`` does);
* every ``infos[i]`` has the env's ``cost``, ``success``, ``failure``, ``out_of_bounds`` and the
  filter's keys, as the single :class:`~safety_filter.integrations.wrapper.SafetyFilterWrapper` reports them:
  ``filter_active`` and ``filter_fallback`` (bool), ``agent_action`` and ``applied_action``
  (float32 ``[m]``; ``applied_action`` is exactly what the env received), ``lookahead_value``
  and ``backup_tau`` (floats; NaN where the single wrapper reports None, and everywhere without a
  filter).

Rows follow the single wrapper's rule with the same-step reset: a reset row starts with no backup
plan. :class:`SafetyStatsCallback` logs the filter's intervention rate, the cost rate and failed
episodes to SB3's logger. :class:`AppliedActionReplayBuffer` lets off-policy learners (SAC, TD3)
learn from the action the env executed rather than the agent's proposal.

Needs the ``rl`` extra (``pip install 'hj-envs[rl]'``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from hj_envs.value import ValueFunction
from safety_filter.filtering.core import SafetyFilter
from safety_filter.filtering.levels import require_env_system

__all__ = ["AppliedActionReplayBuffer", "NativeVecEnv", "SafetyStatsCallback", "filtered_vec_env"]


def _native_base(venv: Any) -> Any:
    from hj_envs.envs.vector import ReachabilityVectorEnv  # noqa: PLC0415

    base = getattr(venv, "unwrapped", None)
    if not isinstance(base, ReachabilityVectorEnv):
        raise TypeError("NativeVecEnv needs an hj_envs ReachabilityVectorEnv (gym.make_vec(id, "
                        "num_envs=N, vectorization_mode='vector_entry_point')) or an hj_envs env "
                        f"id, got {type(venv).__name__}")
    return base


class NativeVecEnv(VecEnv):
    """An SB3 ``VecEnv`` over the native batched env (module docstring for the conventions).

    Args:
        env: an hj_envs env id (``"hj_envs/Dubins3DAvoid-v0"``), built with
            ``gym.make_vec(env, num_envs=n_envs, vectorization_mode="vector_entry_point")``, or such
            a vector env already built (vector wrappers above it are kept: each step goes through
            them; resets of ended rows go to the env itself).
        n_envs: rows (``>= 1``); with a built env, None or its ``num_envs``.
        seed: the first :meth:`reset` seeds row ``i`` with ``seed + i`` (SB3's ``seed()`` overrides);
            None: unseeded.
        filter: a :class:`~safety_filter.filtering.core.SafetyFilter` for the env's system and step (build
            one with ``SafetyFilter.for_env`` or :func:`filtered_vec_env`), or None (no filter).
        override_penalty: ``>= 0``; the reward the learner sees is the env's minus
            ``override_penalty * filter_active`` (off by default).
        cost_penalty: ``>= 0``; the learner's reward also loses ``cost_penalty * info["cost"]``
            (a reward-penalty baseline of safe RL; off by default). Episode returns
            (``info["episode"]["r"]``, :attr:`episodes`) are the env's, without either penalty.
        make_kwargs: passed to ``gym.make_vec`` when ``env`` is an id (``device=...``, ...).

    Attributes: ``filter`` (the core or None), ``plan_elapsed`` (``[N]`` float64, NaN: no plan),
    ``episodes`` (one dict per finished episode: ``return``, ``cost``, ``length``,
    ``interventions``, ``success``), ``steps`` and ``interventions`` (row-steps, filtered row-steps).
    """

    def __init__(self, env: str | gym.vector.VectorEnv, n_envs: int | None = 16,
                 seed: int | None = None, filter: SafetyFilter | None = None,
                 override_penalty: float = 0.0, cost_penalty: float = 0.0,
                 **make_kwargs: Any):
        if isinstance(env, str):
            if n_envs is None or int(n_envs) < 1:
                raise ValueError(f"n_envs must be >= 1, got {n_envs}")
            env = gym.make_vec(env, num_envs=int(n_envs), vectorization_mode="vector_entry_point",
                               **make_kwargs)
        elif make_kwargs:
            raise ValueError(f"make_kwargs {sorted(make_kwargs)} only apply to an env id")
        base = _native_base(env)
        if n_envs is not None and int(n_envs) != env.num_envs:
            raise ValueError(f"n_envs={n_envs} but the vector env has {env.num_envs} rows")
        if filter is not None:
            if not isinstance(filter, SafetyFilter):
                raise TypeError(f"filter must be a SafetyFilter or None, got "
                                f"{type(filter).__name__}")
            require_env_system("the filter", filter.system, base.system)
            if (filter.dt, filter.integrator, filter.substeps) != (
                    base.task.dt, base.integrator, base.substeps):
                raise ValueError("the filter's step (dt, integrator, substeps) = "
                                 f"{(filter.dt, filter.integrator, filter.substeps)} is not the "
                                 f"env's {(base.task.dt, base.integrator, base.substeps)}: build it "
                                 "with SafetyFilter.for_env(env, ...)")
        for name, value in (("override_penalty", override_penalty),
                            ("cost_penalty", cost_penalty)):
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        self.venv, self._base, self.filter = env, base, filter
        self.override_penalty = float(override_penalty)
        self.cost_penalty = float(cost_penalty)
        self.system = base.system
        self.device = getattr(base, "device", torch.device("cpu"))
        super().__init__(env.num_envs, base.single_observation_space, base.single_action_space)
        n = self.num_envs
        self._seeds = [None if seed is None else int(seed) + i for i in range(n)]
        self.plan_elapsed = torch.full((n,), float("nan"), dtype=torch.float64, device=self.device)
        self._steps = np.zeros(n, dtype=np.int64)
        self._ret = np.zeros(n)
        self._cost = np.zeros(n)
        self._active = np.zeros(n, dtype=np.int64)
        self._t0 = np.full(n, time.perf_counter())
        self._actions: np.ndarray | None = None
        self._reset_done = False
        self.episodes: list[dict] = []
        self.steps = self.interventions = 0

    # ------------------------------------------------------------------ VecEnv API
    def reset(self) -> np.ndarray:
        """Reset every row (with the seeds SB3's ``seed()`` set, else the constructor's on the first
        reset; from the states SB3's ``set_options`` gave, ``{"state": x_i}`` for every row, when it
        was called since the last reset); returns ``obs [N, n]`` float32."""
        seeds = self._seeds
        if any(s is None for s in seeds):
            seed = None
        elif all(s == seeds[0] + i for i, s in enumerate(seeds)):
            seed = int(seeds[0])
        else:
            seed = [int(s) for s in seeds]
        given = [(o or {}).get("state") for o in getattr(self, "_options", None) or []]
        options = None
        if any(x is not None for x in given):
            if len(given) != self.num_envs or any(x is None for x in given):
                raise ValueError("set_options: give every row a 'state' (the batched env resets "
                                 "all rows at once)")
            options = {"state": np.stack([np.asarray(x, dtype=np.float64) for x in given])}
        obs, _ = self.venv.reset(seed=seed, options=options)
        if hasattr(self, "_options"):
            self._reset_options()
        self._start_certified = self._classify(self._base.states)
        self._reset_seeds()
        self.plan_elapsed.fill_(float("nan"))
        self._steps[:] = 0
        self._ret[:] = self._cost[:] = 0.0
        self._active[:] = 0
        self._t0[:] = time.perf_counter()
        self._reset_done = True
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return np.asarray(obs, dtype=np.float32)

    def _classify(self, states: np.ndarray) -> np.ndarray:
        """``[R, n] -> [R]`` object array: whether each start state (the env's state, which an
        observation may extend, e.g. Air3D's) lies in the filter's certified set
        (:func:`safety_filter.integrations.starts.in_certified_set` at the certified level), None
        unfiltered."""
        if self.filter is None:
            return np.full(len(states), None, dtype=object)
        from safety_filter.integrations.starts import in_certified_set

        inside = in_certified_set(self.filter.value_function, self.filter.certified_delta, states)
        return np.array([bool(v) for v in inside], dtype=object)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def _time_left(self) -> np.ndarray:
        task = self._base.task
        if task.deadline_steps is None:
            return np.full(self.num_envs, float(self.system.horizon))
        return np.maximum(task.deadline_steps - self._steps, 0) * task.dt

    def _check_actions(self, actions: Any) -> torch.Tensor:
        if self.filter is not None:
            return self.filter.check_actions(actions, self.num_envs).cpu()
        a = np.asarray(actions)
        if a.dtype.kind not in "fiu":
            raise TypeError(f"actions must be real numbers (a float array), got dtype {a.dtype}")
        m = self.system.control_dim
        if a.shape != (self.num_envs, m):
            raise ValueError(f"actions must have shape ({self.num_envs}, {m}), got shape {a.shape}")
        return torch.as_tensor(a.astype(np.float32))

    def step_wait(self) -> VecEnvStepReturn:
        """One batched step (module docstring for what comes back)."""
        if not self._reset_done:
            raise gym.error.ResetNeeded("NativeVecEnv: call reset() before step()")
        if self._actions is None:
            raise RuntimeError("NativeVecEnv: step_wait() without step_async(actions)")
        n = self.num_envs
        agent = self._check_actions(self._actions)
        self._actions = None
        nan = np.full(n, np.nan)
        if self.filter is not None:
            states = torch.as_tensor(self._base.states, dtype=torch.float64, device=self.device)
            time_left = torch.as_tensor(self._time_left(), device=self.device)
            applied_t, finfo = self.filter.filter(states, agent.to(self.device), time_left,
                                                  self.plan_elapsed)
            self.plan_elapsed = finfo.plan_elapsed.clone()
            applied = applied_t.cpu().numpy()
            active = finfo.active.cpu().numpy()
            fallback = finfo.fallback.cpu().numpy()
            value = finfo.lookahead_value.double().cpu().numpy()
            backup_tau = finfo.backup_tau.cpu().numpy()
        else:
            applied, active = agent.numpy().copy(), np.zeros(n, dtype=bool)
            fallback = active
            value, backup_tau = nan, nan
        obs, reward, term, trunc, vinfo = self.venv.step(applied)
        obs = np.array(obs, dtype=np.float32)
        reward = np.asarray(reward, dtype=np.float64)
        term, trunc = np.asarray(term, dtype=bool), np.asarray(trunc, dtype=bool)
        dones = term | trunc
        self._steps += 1
        self.steps += n
        self.interventions += int(active.sum())
        cost = np.asarray(vinfo.get("cost", np.zeros(n)), dtype=np.float64)
        self._ret += reward
        self._cost += cost
        self._active += active
        agent_np = agent.numpy()
        env_keys = [k for k in ("success", "failure", "out_of_bounds") if k in vinfo]
        infos: list[dict[str, Any]] = []
        for i in range(n):
            info: dict[str, Any] = {"cost": float(cost[i])}
            for k in env_keys:
                info[k] = bool(vinfo[k][i])
            info.update(filter_active=bool(active[i]), filter_fallback=bool(fallback[i]),
                        agent_action=agent_np[i].copy(),
                        applied_action=applied[i].copy(), lookahead_value=float(value[i]),
                        backup_tau=float(backup_tau[i]))
            infos.append(info)
        rows = np.flatnonzero(dones)
        if rows.size:
            now = time.perf_counter()
            for i in rows:
                success = bool(vinfo["success"][i]) if "success" in vinfo else False
                ep = {"r": float(self._ret[i]), "l": int(self._steps[i]),
                      "t": round(now - self._t0[i], 6), "cost": float(self._cost[i]),
                      "interventions": int(self._active[i])}
                infos[i]["terminal_observation"] = obs[i].copy()
                infos[i]["TimeLimit.truncated"] = bool(trunc[i] and not term[i])
                infos[i]["episode"] = ep
                infos[i]["is_success"] = success
                self.episodes.append({"return": ep["r"], "cost": ep["cost"], "length": ep["l"],
                                      "interventions": ep["interventions"], "success": success,
                                      "start_certified": self._start_certified[i]})
            obs[rows] = self._base.reset_rows(rows)
            self._start_certified[rows] = self._classify(self._base.states[rows])
            self.plan_elapsed[torch.as_tensor(rows, device=self.device)] = float("nan")
            self._steps[rows] = 0
            self._ret[rows] = self._cost[rows] = 0.0
            self._active[rows] = 0
            self._t0[rows] = now
        learner_reward = reward - self.override_penalty * active - self.cost_penalty * cost
        return obs, learner_reward.astype(np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    def _indices(self, indices: VecEnvIndices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, int):
            return [indices]
        return list(indices)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of the batched env (the same object for every row)."""
        value = getattr(self._base, attr_name)
        return [value for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of the batched env (shared by all rows: ``indices`` must be all)."""
        if len(self._indices(indices)) != self.num_envs:
            raise ValueError("NativeVecEnv rows share one batched env: set_attr needs all rows")
        setattr(self._base, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        """Call a method of the batched env once; its result is returned for each row."""
        out = getattr(self._base, method_name)(*method_args, **method_kwargs)
        return [out for _ in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper],
                       indices: VecEnvIndices = None) -> list[bool]:
        """False for every row: the rows are not Gymnasium envs (episode statistics come from
        this class itself)."""
        return [False for _ in self._indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None for _ in range(self.num_envs)]


def filtered_vec_env(env_id: str, n_envs: int, value_function: ValueFunction, certificate: Any,
                     margin: float | None = None, seed: int | None = None,
                     override_penalty: float = 0.0, make_kwargs: dict | None = None,
                     cost_penalty: float = 0.0, **filter_kwargs: Any) -> NativeVecEnv:
    """``NativeVecEnv(env_id, n_envs, seed, filter=SafetyFilter.for_env(env, value_function,
    certificate, margin, **filter_kwargs))``: ``filter_kwargs`` (``mode``, ``band``, ``trust``,
    and whatever options the core grows) go to :meth:`SafetyFilter.for_env` unchanged, with the
    core's defaults (``margin=None``: the derived margin), the same as every other entry
    point's."""
    venv = gym.make_vec(env_id, num_envs=int(n_envs), vectorization_mode="vector_entry_point",
                        **(make_kwargs or {}))
    core = SafetyFilter.for_env(venv, value_function, certificate, margin, **filter_kwargs)
    return NativeVecEnv(venv, int(n_envs), seed, filter=core, override_penalty=override_penalty,
                        cost_penalty=cost_penalty)


class SafetyStatsCallback(BaseCallback):
    """Logs the safety figures of training to SB3's logger (stdout, CSV, TensorBoard: whatever the
    model's logger writes), at the end of every rollout, cumulative since training began:

    * ``safety/intervention_rate``: filtered steps / steps (``info["filter_active"]``; 0 without a
      filter);
    * ``safety/cost_rate``: steps with ``info["cost"] > 0`` / steps;
    * ``safety/episode_failures``: finished episodes with a step of positive cost;
    * ``safety/episodes``, ``safety/failure_rate``: finished episodes, and the failing fraction.

    Works with any VecEnv whose infos carry ``cost`` (and ``filter_active``): :class:`NativeVecEnv`
    or SB3's ``DummyVecEnv`` over a :class:`~safety_filter.integrations.wrapper.SafetyFilterWrapper`. The
    totals are also attributes (``steps``, ``interventions``, ``cost_steps``, ``episodes``,
    ``failures``).
    """

    def __init__(self, verbose: int = 0):
        super().__init__(verbose)
        self.steps = self.interventions = self.cost_steps = self.episodes = self.failures = 0
        self._episode_cost: np.ndarray | None = None

    def _on_step(self) -> bool:
        infos = self.locals.get("infos")
        dones = self.locals.get("dones")
        if infos is None or dones is None:
            raise RuntimeError("SafetyStatsCallback needs an SB3 algorithm's step locals "
                               "('infos', 'dones')")
        if self._episode_cost is None or self._episode_cost.shape[0] != len(infos):
            self._episode_cost = np.zeros(len(infos))
        cost = np.array([float(i.get("cost", 0.0)) for i in infos])
        self.steps += len(infos)
        self.interventions += sum(bool(i.get("filter_active", False)) for i in infos)
        self.cost_steps += int((cost > 0).sum())
        self._episode_cost += cost
        done = np.asarray(dones, dtype=bool)
        self.episodes += int(done.sum())
        self.failures += int((done & (self._episode_cost > 0)).sum())
        self._episode_cost[done] = 0.0
        return True

    def record(self) -> None:
        """Write the current figures to the model's logger (called at every rollout's end)."""
        steps = max(self.steps, 1)
        self.logger.record("safety/intervention_rate", self.interventions / steps)
        self.logger.record("safety/cost_rate", self.cost_steps / steps)
        self.logger.record("safety/episode_failures", self.failures)
        self.logger.record("safety/episodes", self.episodes)
        self.logger.record("safety/failure_rate",
                           self.failures / self.episodes if self.episodes else float("nan"))

    def _on_rollout_end(self) -> None:
        self.record()

    def _on_training_end(self) -> None:
        self.record()


class AppliedActionReplayBuffer(ReplayBuffer):
    """A ``ReplayBuffer`` that stores the action the env executed, ``infos[i]["applied_action"]``,
    in place of the agent's, so an off-policy learner behind the filter learns the transition's
    true action::

        SAC("MlpPolicy", venv, replay_buffer_class=AppliedActionReplayBuffer,
            replay_buffer_kwargs={"override_penalty": 0.0})

    The applied action is in the env's action space; the buffer stores SB3's normalised action,
    ``2 (a - low) / (high - low) - 1`` (the identity, bit for bit, for the ``Box(-1, 1)`` actions
    of hj_envs envs). ``override_penalty >= 0`` subtracts ``override_penalty * filter_active`` from
    the stored reward (off by default). Every info must hold ``applied_action`` (a filtered env:
    :class:`NativeVecEnv`, :class:`~safety_filter.integrations.wrapper.SafetyFilterWrapper`); otherwise
    ``add``
    raises ``KeyError``.
    """

    def __init__(self, *args: Any, override_penalty: float = 0.0, **kwargs: Any):
        super().__init__(*args, **kwargs)
        if not (np.isfinite(override_penalty) and override_penalty >= 0):
            raise ValueError(f"override_penalty must be finite and >= 0, got {override_penalty}")
        if not isinstance(self.action_space, spaces.Box):
            raise TypeError(f"AppliedActionReplayBuffer needs a Box action space, got "
                            f"{type(self.action_space).__name__}")
        self.override_penalty = float(override_penalty)
        low, high = self.action_space.low, self.action_space.high
        self._identity = bool(np.all(low == -1.0) and np.all(high == 1.0))

    def add(self, obs: np.ndarray, next_obs: np.ndarray, action: np.ndarray, reward: np.ndarray,
            done: np.ndarray, infos: list[dict[str, Any]]) -> None:
        """As ``ReplayBuffer.add``, with ``action [n_envs, m]`` replaced by the infos' applied
        actions (normalised) and the optional override penalty taken off ``reward [n_envs]``."""
        missing = [i for i, info in enumerate(infos) if "applied_action" not in info]
        if missing:
            raise KeyError(f"AppliedActionReplayBuffer: infos of envs {missing[:5]} have no "
                           "'applied_action' (train behind the safety filter, or use SB3's "
                           "ReplayBuffer)")
        applied = np.stack([np.asarray(info["applied_action"], dtype=np.float32)
                            for info in infos]).reshape(np.shape(action))
        if not self._identity:
            low, high = self.action_space.low, self.action_space.high
            applied = (2.0 * ((applied - low) / (high - low)) - 1.0).astype(np.float32)
        if self.override_penalty:
            active = np.array([float(info.get("filter_active", False)) for info in infos])
            reward = np.asarray(reward) - self.override_penalty * active.reshape(np.shape(reward))
        super().add(obs, next_obs, applied, reward, done, infos)
