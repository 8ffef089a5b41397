"""Step-API adapters for safe-RL code (Safety-Gymnasium, OmniSafe).

hj_envs envs (filtered or not) follow Gymnasium's 5-tuple step and report the failure cost in
``info["cost"]`` (1.0 on a step in the failure set). Safety-Gymnasium and OmniSafe expect the cost
as a step output of its own:

* :class:`CostEnv`: ``step(a) -> (obs, reward, cost, terminated, truncated, info)``, ``cost =
  float(info["cost"])`` (``info`` is passed on unchanged, ``"cost"`` included);
* :class:`VectorCostEnv`: the same for a Gymnasium vector env (``cost [N]`` float64 array);
* :class:`CostInfoEnv`: the reverse, a 6-tuple env back to the 5-tuple with ``info["cost"] = cost``
  (single envs; for vector envs :class:`VectorCostInfoEnv`, with the ``"_cost"`` mask).

``CostInfoEnv(CostEnv(env))`` steps exactly as ``env`` does. ``reset`` is passed through unchanged
(``(obs, info)``, the form both Gymnasium and Safety-Gymnasium use).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["CostEnv", "CostInfoEnv", "VectorCostEnv", "VectorCostInfoEnv"]


def _cost_of(info: dict, key: str, where: str) -> Any:
    if key not in info:
        raise KeyError(f"{where}: the env's step info has no {key!r} entry (hj_envs envs report "
                       f"the failure cost there); info keys: {sorted(info)}")
    return info[key]


class CostEnv(gym.Wrapper):
    """A 5-tuple env with ``info[cost_key]`` as a 6-tuple env (module docstring).

    Args:
        env: a Gymnasium env whose step info carries the cost (every hj_envs env, with or without
            :class:`~safety_filter.integrations.wrapper.SafetyFilterWrapper`).
        cost_key: the info entry holding the cost (default ``"cost"``).
    """

    def __init__(self, env: gym.Env, cost_key: str = "cost"):
        super().__init__(env)
        self.cost_key = cost_key

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        cost = float(_cost_of(info, self.cost_key, type(self).__name__))
        return obs, reward, cost, terminated, truncated, info


def _six(out: Any, who: Any) -> tuple:
    """``out`` if it is the 6-tuple ``(obs, reward, cost, terminated, truncated, info)``, else a
    ``ValueError`` naming the wrapper ``who``."""
    if not isinstance(out, tuple) or len(out) != 6:
        got = len(out) if isinstance(out, tuple) else type(out).__name__
        raise ValueError(f"{type(who).__name__} needs a step that returns (obs, reward, cost, "
                         f"terminated, truncated, info), got {got} items")
    return out


class CostInfoEnv(gym.Wrapper):
    """A 6-tuple env (``obs, reward, cost, terminated, truncated, info``) as a Gymnasium 5-tuple
    env with the cost in ``info[cost_key]`` (the info dict is copied, not changed in place)."""

    def __init__(self, env: gym.Env, cost_key: str = "cost"):
        super().__init__(env)
        self.cost_key = cost_key

    def step(self, action):
        obs, reward, cost, terminated, truncated, info = _six(self.env.step(action), self)
        return obs, reward, terminated, truncated, dict(info, **{self.cost_key: cost})


class VectorCostEnv(gym.vector.VectorWrapper):
    """:class:`CostEnv` for a vector env: ``cost`` is ``info[cost_key]`` as a float64 ``[N]``."""

    def __init__(self, env: gym.vector.VectorEnv, cost_key: str = "cost"):
        super().__init__(env)
        self.cost_key = cost_key

    def step(self, actions):
        obs, reward, terminated, truncated, info = self.env.step(actions)
        cost = np.asarray(_cost_of(info, self.cost_key, type(self).__name__), dtype=np.float64)
        if cost.shape != (self.num_envs,):
            raise ValueError(f"info[{self.cost_key!r}] must have shape ({self.num_envs},), got "
                             f"{cost.shape}")
        return obs, reward, cost, terminated, truncated, info


class VectorCostInfoEnv(gym.vector.VectorWrapper):
    """:class:`CostInfoEnv` for a vector env: ``info[cost_key] = cost`` and
    ``info["_" + cost_key]`` all True."""

    def __init__(self, env: gym.vector.VectorEnv, cost_key: str = "cost"):
        super().__init__(env)
        self.cost_key = cost_key

    def step(self, actions):
        obs, reward, cost, terminated, truncated, info = _six(self.env.step(actions), self)
        info = dict(info)
        info[self.cost_key] = np.asarray(cost)
        info["_" + self.cost_key] = np.ones(self.num_envs, dtype=bool)
        return obs, reward, terminated, truncated, info
