"""Safe RL with stable-baselines3: train an agent with or without the safety filter and count the
failures it commits while learning (``hjr rl``).

Needs the ``rl`` extra (``pip install 'hj-envs[rl]'``).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from hj_envs.envs import ENV_PRESETS
from safety_filter.episodes import episode_succeeded

__all__ = ["EpisodeCostRecorder", "SafeRLReport", "register", "train_agent"]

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


@dataclass
class SafeRLReport:
    env_id: str
    algo: str
    timesteps: int
    filtered: bool
    seed: int
    wall_s: float
    episodes: list[dict] = field(default_factory=list)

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
                device: str = "cpu") -> SafeRLReport:
    """Train an SB3 agent on ``env_id``; with ``value_function`` and ``certificate`` the env is
    wrapped in :class:`~safety_filter.wrapper.SafetyFilterWrapper`. Returns every episode's
    return, cost and interventions during training."""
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
    model = getattr(sb3, algo)("MlpPolicy", recorder, seed=seed, device=device, verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=int(timesteps), progress_bar=_has_rich())
    return SafeRLReport(env_id, algo, int(timesteps), filtered, seed, time.perf_counter() - t0,
                        recorder.episodes)


def _has_rich() -> bool:
    try:
        import rich  # noqa: F401
        import tqdm  # noqa: F401
    except ImportError:
        return False
    return True


def _cmd_rl(args: argparse.Namespace) -> int:
    presets = {env_id: name for name, (_, _, env_id) in ENV_PRESETS.items()}
    env_id = args.env if args.env in presets else ENV_PRESETS.get(args.env, (None, None, args.env))[2]
    runs = [False, True] if args.compare else [bool(args.model)]
    vf = cert = None
    if any(runs):
        from safety_filter.pretrained import load_verified

        vf, cert = load_verified(args.model)
    print(f"{env_id}: {args.algo}, {args.timesteps} steps, seed {args.seed}")
    for with_filter in runs:
        rep = train_agent(env_id, args.algo, args.timesteps, args.seed,
                          vf if with_filter else None, cert, args.margin)
        s = rep.summary()
        label = "with filter" if with_filter else "no filter"
        print(f"  {label:12s} episodes {s['episodes']:5d}  failed {s['failed_episodes']:5d} "
              f"({s['failure_rate']:.1%})  return(last20) {s['return_last20']:7.1f}  "
              f"success(last20) {s['success_last20']:.0%}  interventions "
              f"{s['intervention_rate']:.1%}  {s['wall_s']:.0f}s")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("rl", help="train an SB3 agent with/without the safety filter; count failures")
    p.add_argument("env", nargs="?", default="dubins3d-avoid", help="env id or preset name")
    p.add_argument("--algo", default="PPO", choices=ALGOS)
    p.add_argument("--timesteps", type=int, default=20_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model", default="dubins3d-avoid", help="shipped verified model for the filter")
    p.add_argument("--margin", type=float, default=0.02)
    p.add_argument("--compare", action="store_true", help="run without and with the filter")
    p.set_defaults(func=_cmd_rl)
