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

from safety_filter.episodes import episode_succeeded

__all__ = ["AgentInterrupted", "EpisodeCostRecorder", "SafeRLReport", "train_agent"]

EPISODE_FIELDS = ("episode", "return", "cost", "length", "interventions", "success")

ALGOS = ("PPO", "SAC")


class EpisodeCostRecorder(gym.Wrapper):
    """Records, per finished episode, its return, summed ``info["cost"]``, length, and filter
    interventions (``info["filter_active"]``), in ``self.episodes`` (a list of dicts)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.episodes: list[dict] = []
        self._ret = self._cost = 0.0
        self._len = self._active = 0

    def reset(self, **kwargs):
        self._ret = self._cost = 0.0
        self._len = self._active = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        self._ret += float(r)
        self._cost += float(info.get("cost", 0.0))
        self._len += 1
        self._active += int(info.get("filter_active", False))
        if term or trunc:
            self.episodes.append({"return": self._ret, "cost": self._cost, "length": self._len,
                                  "interventions": self._active,
                                  "success": episode_succeeded(info)})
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

    def write_episodes_csv(self, path: str | os.PathLike) -> Path:
        """One row per training episode (:data:`EPISODE_FIELDS`)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=EPISODE_FIELDS)
            w.writeheader()
            for i, e in enumerate(self.episodes):
                w.writerow({"episode": i, **{k: e[k] for k in EPISODE_FIELDS[1:]}})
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
            "wall_s": self.wall_s,
        }


def train_agent(env_id: str, algo: str = "PPO", timesteps: int = 20_000, seed: int = 0,
                value_function=None, certificate=None, margin: float = 0.02,
                device: str = "cpu", tensorboard_log: str | None = None,
                progress_bar: bool | None = None) -> SafeRLReport:
    """Train an SB3 agent on ``env_id``; with ``value_function`` and ``certificate`` the env is
    wrapped in :class:`~safety_filter.wrapper.SafetyFilterWrapper`. Returns the trained model and
    every episode's return, cost and interventions during training. ``tensorboard_log``: SB3's
    TensorBoard directory (needs ``tensorboard``). A ``KeyboardInterrupt`` (SIGINT, or SIGTERM
    where the caller maps it so) raises :class:`AgentInterrupted` carrying the partial report."""
    try:
        import stable_baselines3 as sb3
    except ImportError as e:
        raise ImportError("hjr rl needs stable-baselines3: pip install 'hj-envs[rl]'") from e
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; known: {ALGOS}")
    env: gym.Env = gym.make(env_id)
    filtered = value_function is not None
    if filtered:
        from safety_filter.wrapper import SafetyFilterWrapper

        env = SafetyFilterWrapper(env, value_function, certificate, margin=margin)
    recorder = EpisodeCostRecorder(env)
    model = getattr(sb3, algo)("MlpPolicy", recorder, seed=seed, device=device, verbose=0,
                               tensorboard_log=tensorboard_log)
    t0 = time.perf_counter()
    bar = _has_rich() if progress_bar is None else progress_bar
    try:
        model.learn(total_timesteps=int(timesteps), progress_bar=bar)
    except KeyboardInterrupt:
        raise AgentInterrupted(SafeRLReport(
            env_id, algo, int(timesteps), filtered, seed, time.perf_counter() - t0,
            recorder.episodes, model, interrupted=True)) from None
    return SafeRLReport(env_id, algo, int(timesteps), filtered, seed, time.perf_counter() - t0,
                        recorder.episodes, model)


def _has_rich() -> bool:
    try:
        import rich  # noqa: F401
        import tqdm  # noqa: F401
    except ImportError:
        return False
    return True
