"""The safe-RL helpers: episode cost bookkeeping (exact counts on a scripted agent)."""

import gymnasium as gym
import numpy as np

import hj_envs  # noqa: F401
from safety_filter.evaluation.rl import EpisodeCostRecorder, SafeRLReport


def test_recorder_counts_failures_returns_and_lengths():
    env = EpisodeCostRecorder(gym.make("hj_envs/Dubins3DAvoid-v0"))
    totals = []
    for seed in range(3):
        env.reset(seed=seed)
        total, n = 0.0, 0
        while True:  # straight ahead: into the obstacle
            _, r, term, trunc, info = env.step(np.zeros(1, np.float32))
            total += r
            n += 1
            if term or trunc:
                break
        totals.append((total, n))
    assert len(env.episodes) == 3
    for ep, (total, n) in zip(env.episodes, totals):
        assert ep["cost"] == 1.0 and ep["length"] == n and abs(ep["return"] - total) < 1e-9
        assert ep["interventions"] == 0 and not ep["success"]
    report = SafeRLReport("x", "PPO", 0, False, 0, 1.0, env.episodes)
    s = report.summary()
    assert s["episodes"] == 3 and s["failed_episodes"] == 3 and s["failure_rate"] == 1.0
