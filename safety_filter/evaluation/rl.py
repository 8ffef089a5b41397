"""Safe RL with stable-baselines3: train an agent with or without the safety filter and count the
failures it commits while learning (the library of ``hjr rl``, :mod:`hjr.commands.rl`).

Needs the ``rl`` extra (``pip install 'hj-envs[rl]'``).
"""

from __future__ import annotations

import csv
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from safety_filter.evaluation.episodes import episode_succeeded

__all__ = ["AgentInterrupted", "EpisodeCostRecorder", "SafeRLReport", "planned_timesteps",
           "train_agent"]

EPISODE_FIELDS = ("episode", "return", "cost", "length", "interventions", "success",
                  "start_certified")

ALGOS = ("PPO", "SAC")


class EpisodeCostRecorder(gym.Wrapper):
    """Records, per finished episode, its return, summed ``info["cost"]``, length, filter
    interventions (``info["filter_active"]``) and, with ``start_in_set`` (``obs -> bool``, e.g.
    :func:`safety_filter.integrations.starts.in_certified_set` of the filter's certificate), whether it
    started
    inside the certified set, in ``self.episodes`` (a list of dicts; ``start_certified`` is None
    without a classifier)."""

    def __init__(self, env: gym.Env, start_in_set=None):
        super().__init__(env)
        self.episodes: list[dict] = []
        self._ret = self._cost = 0.0
        self._len = self._active = 0
        self._start_in_set = start_in_set
        self._start: bool | None = None

    def reset(self, **kwargs):
        self._ret = self._cost = 0.0
        self._len = self._active = 0
        obs, info = self.env.reset(**kwargs)
        self._start = None if self._start_in_set is None else bool(self._start_in_set(obs))
        return obs, info

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        self._ret += float(r)
        self._cost += float(info.get("cost", 0.0))
        self._len += 1
        self._active += int(info.get("filter_active", False))
        if term or trunc:
            self.episodes.append({"return": self._ret, "cost": self._cost, "length": self._len,
                                  "interventions": self._active,
                                  "success": episode_succeeded(info),
                                  "start_certified": self._start})
        return obs, r, term, trunc, info


class AgentInterrupted(KeyboardInterrupt):
    """SIGINT/SIGTERM during :func:`train_agent`; ``report`` holds the model and the episodes so
    far."""

    def __init__(self, report: SafeRLReport):
        super().__init__("agent training interrupted")
        self.report = report


@dataclass
class SafeRLReport:
    env_id: str
    algo: str
    timesteps: int
    filtered: bool
    seed: int
    wall_s: float
    episodes: list[dict] = field(default_factory=list)
    model: Any = field(default=None, repr=False)
    interrupted: bool = False
    n_envs: int = 1
    safety: dict = field(default_factory=dict)
    #: the environment steps SB3 ran (whole rollouts: ``timesteps`` rounded up, see
    #: :func:`planned_timesteps`; fewer when interrupted)
    steps_run: int | None = None

    def write_episodes_csv(self, path: str | os.PathLike) -> Path:
        """One row per training episode (:data:`EPISODE_FIELDS`)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=EPISODE_FIELDS)
            w.writeheader()
            for i, e in enumerate(self.episodes):
                w.writerow({"episode": i, **{k: e.get(k) for k in EPISODE_FIELDS[1:]}})
        return path

    def summary(self, last: int = 20) -> dict:
        eps = self.episodes
        tail = eps[-last:] if eps else []
        return {
            "episodes": len(eps),
            "failed_episodes": int(sum(e["cost"] > 0 for e in eps)),
            "failure_rate": float(np.mean([e["cost"] > 0 for e in eps])) if eps else float("nan"),
            f"return_last{last}": float(np.mean([e["return"] for e in tail])) if tail else float("nan"),
            f"success_last{last}": float(np.mean([e["success"] for e in tail])) if tail else float("nan"),
            "intervention_rate": (sum(e["interventions"] for e in eps)
                                  / max(sum(e["length"] for e in eps), 1)),
            **_by_start(eps),
            "wall_s": self.wall_s,
            "n_envs": self.n_envs,
            **{f"logged_{k}": v for k, v in self.safety.items()},
        }


def _by_start(eps: list[dict]) -> dict:
    """Episodes and failed episodes from starts inside / outside the certified set (empty when the
    starts were not classified): a filter can only keep its promise from inside."""
    known = [e for e in eps if e.get("start_certified") is not None]
    if not known:
        return {}
    inside = [e for e in known if e["start_certified"]]
    outside = [e for e in known if not e["start_certified"]]
    return {"episodes_from_certified_starts": len(inside),
            "failed_from_certified_starts": int(sum(e["cost"] > 0 for e in inside)),
            "episodes_from_other_starts": len(outside),
            "failed_from_other_starts": int(sum(e["cost"] > 0 for e in outside))}


class _OverridePenalty(gym.Wrapper):
    """The learner's reward minus ``penalty * info["filter_active"]`` and minus
    ``cost_penalty * info["cost"]`` (single-env path)."""

    def __init__(self, env: gym.Env, penalty: float, cost_penalty: float = 0.0):
        super().__init__(env)
        self.penalty = float(penalty)
        self.cost_penalty = float(cost_penalty)

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        r = (r - self.penalty * float(info.get("filter_active", False))
             - self.cost_penalty * float(info.get("cost", 0.0)))
        return obs, r, term, trunc, info


REPLAY_ACTIONS = ("agent", "applied")

#: SB3's PPO rollout per update on one env (its default ``n_steps``)
_PPO_ROLLOUT = 2048


def _ppo_n_steps(n_envs: int) -> int:
    """PPO's ``n_steps`` per row: SB3's 2048 steps per update spread over ``n_envs`` rows."""
    return _PPO_ROLLOUT if n_envs == 1 else max(_PPO_ROLLOUT // n_envs, 8)


def planned_timesteps(algo: str, timesteps: int, n_envs: int = 1,
                      algo_kwargs: dict | None = None) -> tuple[int | None, int | None]:
    """``(steps, unit)``: the environment steps SB3 runs for ``train_agent(..., timesteps)``
    and the unit it rounds ``timesteps`` up to a multiple of.

    SB3 learns in whole collection rounds: PPO collects ``n_steps`` steps on each of the
    ``n_envs`` rows before every update (unit ``n_steps * n_envs``), SAC ``train_freq`` steps on
    each row (unit ``train_freq * n_envs``, 1 step by default), and stops at the first round that
    reaches ``timesteps``. ``(None, None)`` when the unit is not a step count (``train_freq`` in
    episodes).
    """
    kwargs = algo_kwargs or {}
    if algo == "PPO":
        unit = int(kwargs.get("n_steps", _ppo_n_steps(n_envs))) * n_envs
    else:
        freq = kwargs.get("train_freq", 1)
        if isinstance(freq, (tuple, list)):
            if len(freq) != 2 or str(freq[1]) != "step":
                return None, None
            freq = freq[0]
        unit = int(freq) * n_envs
    return -(-int(timesteps) // unit) * unit, unit


def train_agent(env_id: str, algo: str = "PPO", timesteps: int = 20_000, seed: int = 0,
                value_function=None, certificate=None, margin: float | None = None,
                device: str = "cpu", tensorboard_log: str | None = None,
                progress_bar: bool | None = None, n_envs: int = 1, replay_action: str = "agent",
                override_penalty: float = 0.0, algo_kwargs: dict | None = None,
                callback: Any = None, tb_log_name: str | None = None,
                cost_penalty: float = 0.0, **filter_kwargs: Any) -> SafeRLReport:
    """Train an SB3 agent on ``env_id``; with ``value_function`` and ``certificate`` behind the
    safety filter. Returns the trained model and every episode's return, cost and interventions
    during training.

    ``n_envs == 1``: one Gymnasium env, wrapped in
    :class:`~safety_filter.integrations.wrapper.SafetyFilterWrapper` when filtered. ``n_envs > 1``: the native
    batched env as an SB3 VecEnv (:class:`~safety_filter.integrations.sb3.NativeVecEnv`, rows seeded
    ``seed + i``) with the batched filter core; PPO then collects ``max(2048 // n_envs, 8)``
    steps per row and update (SB3's 2048 steps per update, as on one env). ``margin`` (default
    None: the derived margin) and ``filter_kwargs`` (``band``, ``mode``, ``trust``, and the
    core's further options) go to the filter unchanged, with the core's defaults (the same on
    both paths and at every other entry point). Every run logs
    :class:`~safety_filter.integrations.sb3.SafetyStatsCallback`'s figures to SB3's logger (its final figures
    are ``report.safety``). ``replay_action``: what an off-policy learner (SAC) stores, the agent's
    proposal (``"agent"``, SB3's default) or the action the env executed (``"applied"``,
    :class:`~safety_filter.integrations.sb3.AppliedActionReplayBuffer`). ``override_penalty >= 0``: the
    learner's
    reward loses ``override_penalty`` on each filtered step, and ``cost_penalty >= 0`` times
    ``info["cost"]`` on every step (the reward-penalty baseline; episode returns stay the env's).
    ``algo_kwargs``: further keyword arguments of the SB3 algorithm (``train_freq``,
    ``gradient_steps``, ``n_steps``, ...; they override the defaults above). ``callback``: an SB3
    callback (or a list of them) run beside the safety callback.
    ``tensorboard_log``: SB3's TensorBoard directory (needs ``tensorboard``); the run is named
    ``tb_log_name`` (default ``"filtered"`` or ``"unfiltered"``, SB3 appends ``_1``, ``_2``, ...).
    SB3 runs whole rollouts, so ``timesteps`` is rounded up (:func:`planned_timesteps`;
    ``report.steps_run`` is what ran). A
    ``KeyboardInterrupt`` (SIGINT, or SIGTERM where the caller maps it so) raises
    :class:`AgentInterrupted` carrying the partial report."""
    try:
        import stable_baselines3 as sb3
    except ImportError as e:
        raise ImportError("hjr rl needs stable-baselines3: pip install 'hj-envs[rl]'") from e
    from safety_filter.integrations.sb3 import (  # noqa: PLC0415
        AppliedActionReplayBuffer,
        NativeVecEnv,
        SafetyStatsCallback,
        filtered_vec_env,
    )

    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; known: {ALGOS}")
    if int(n_envs) < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    if replay_action not in REPLAY_ACTIONS:
        raise ValueError(f"replay_action must be one of {REPLAY_ACTIONS}, got {replay_action!r}")
    for name, value in (("override_penalty", override_penalty), ("cost_penalty", cost_penalty)):
        if not (np.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {value}")
    filtered = value_function is not None
    if replay_action == "applied" and not filtered:
        raise ValueError("replay_action='applied' needs the filter (value_function, certificate)")
    n_envs = int(n_envs)
    kwargs: dict[str, Any] = {}
    if n_envs == 1:
        env: Any = gym.make(env_id)
        if filtered:
            from safety_filter.integrations.wrapper import SafetyFilterWrapper

            env = SafetyFilterWrapper(env, value_function, certificate, margin=margin,
                                      **filter_kwargs)
        from safety_filter.integrations.starts import in_certified_set

        classify = None
        if filtered:  # the wrapper's certified level: the certificate is checked once, above
            def classify(obs, vf=value_function, level=env.certified_delta) -> bool:
                return bool(in_certified_set(vf, level, np.asarray(obs)[None])[0])
        recorder = EpisodeCostRecorder(env, classify)
        env = (_OverridePenalty(recorder, override_penalty, cost_penalty)
               if override_penalty or cost_penalty else recorder)

        def episodes() -> list[dict]:
            return recorder.episodes
    else:
        if filtered:
            env = filtered_vec_env(env_id, n_envs, value_function, certificate, margin, seed=seed,
                                   override_penalty=override_penalty, cost_penalty=cost_penalty,
                                   **filter_kwargs)
        else:
            env = NativeVecEnv(env_id, n_envs, seed=seed, override_penalty=override_penalty,
                               cost_penalty=cost_penalty)

        def episodes() -> list[dict]:
            return env.episodes
    if replay_action == "applied":
        if algo == "PPO":
            raise ValueError("replay_action='applied' is for off-policy algorithms (SAC); PPO "
                             "keeps no replay buffer")
        kwargs.update(replay_buffer_class=AppliedActionReplayBuffer)
    if algo == "PPO" and n_envs > 1:  # SB3's rollout of 2048 steps, spread over the rows
        kwargs.update(n_steps=_ppo_n_steps(n_envs))
    kwargs.update(algo_kwargs or {})
    model = getattr(sb3, algo)("MlpPolicy", env, seed=seed, device=device, verbose=0,
                               tensorboard_log=tensorboard_log, **kwargs)
    stats = SafetyStatsCallback()
    extra = [] if callback is None else list(callback) if isinstance(callback, list) else [callback]
    t0 = time.perf_counter()
    bar = _has_rich() if progress_bar is None else progress_bar

    def report(interrupted: bool) -> SafeRLReport:
        safety = {"intervention_rate": stats.interventions / max(stats.steps, 1),
                  "cost_rate": stats.cost_steps / max(stats.steps, 1),
                  "episode_failures": stats.failures}
        return SafeRLReport(env_id, algo, int(timesteps), filtered, seed,
                            time.perf_counter() - t0, list(episodes()), model,
                            interrupted=interrupted, n_envs=n_envs, safety=safety,
                            steps_run=int(model.num_timesteps))

    try:
        model.learn(total_timesteps=int(timesteps), progress_bar=bar,
                    tb_log_name=tb_log_name or ("filtered" if filtered else "unfiltered"),
                    callback=[stats, *extra] if extra else stats)
    except KeyboardInterrupt:
        raise AgentInterrupted(report(True)) from None
    return report(False)


def _has_rich() -> bool:
    try:
        import rich  # noqa: F401
        import tqdm  # noqa: F401
    except ImportError:
        return False
    return True
