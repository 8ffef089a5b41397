"""Starts inside the certified set: sampled, classified, and reported apart; a reach agent behind
the filter meets its deadline from there."""

import gymnasium as gym
import numpy as np
import pytest

from safety_filter import SafetyFilterWrapper
from safety_filter.integrations.starts import in_certified_set, sample_certified_starts
from safety_filter.trust.shipped import load_verified


@pytest.fixture(scope="module")
def reach():
    return load_verified("dubins3d-reach")


def test_sampled_starts_are_inside_and_task_starts_mostly_not(reach):
    vf, cert = reach
    x = sample_certified_starts(vf, cert, 200, seed=1)
    assert x.shape == (200, 3) and in_certified_set(vf, cert, x).all()
    env = gym.make("hj_envs/Dubins3DReach-v0")
    task = np.array([env.reset(seed=i)[0] for i in range(400)])
    frac = in_certified_set(vf, cert, task).mean()
    assert 0.05 < frac < 0.6  # the task's own starts: mostly outside any reach set


def test_filtered_random_agent_meets_the_deadline_from_certified_starts(reach):
    vf, cert = reach
    starts = sample_certified_starts(vf, cert, 48, seed=2)
    results = {}
    for filtered in (False, True):
        env = gym.make("hj_envs/Dubins3DReach-v0")
        if filtered:
            env = SafetyFilterWrapper(env, vf, cert, margin=0.02)
        rng = np.random.default_rng(0)
        reached = 0
        for i, x in enumerate(starts):
            env.reset(seed=i, options={"state": x})
            while True:
                _, _, term, trunc, info = env.step(rng.uniform(-1, 1, 1).astype(np.float32))
                if term or trunc:
                    break
            reached += bool(info["success"])
        results[filtered] = reached
    assert results[True] == 48 and results[False] < 44


def test_rl_report_splits_failures_by_start(reach, tmp_path):
    pytest.importorskip("stable_baselines3")
    from safety_filter.evaluation.rl import train_agent

    vf, cert = reach
    rep = train_agent("hj_envs/Dubins3DReach-v0", "PPO", 256, 0, vf, cert, 0.02,
                      progress_bar=False)
    s = rep.summary()
    assert s["episodes_from_certified_starts"] + s["episodes_from_other_starts"] == s["episodes"]
    assert s["episodes_from_certified_starts"] >= 1 and s["episodes_from_other_starts"] >= 1
    assert s["failed_from_certified_starts"] <= s["failed_from_other_starts"]
    csv = rep.write_episodes_csv(tmp_path / "e.csv").read_text().splitlines()
    assert csv[0].endswith(",start_certified") and csv[1].split(",")[-1] in ("True", "False")


def test_batched_sb3_env_classifies_starts(reach):
    pytest.importorskip("stable_baselines3")
    from safety_filter.integrations.sb3 import filtered_vec_env

    vf, cert = reach
    venv = filtered_vec_env("hj_envs/Dubins3DReach-v0", 16, vf, cert, margin=0.02, seed=0)
    obs = venv.reset()
    assert [bool(v) for v in venv._start_certified] == list(in_certified_set(vf, cert, obs))
    rng = np.random.default_rng(0)
    for _ in range(120):  # past the 50-step deadline twice: every row ends and restarts
        venv.step(rng.uniform(-1, 1, (16, 1)).astype(np.float32))
    eps = venv.episodes
    assert len(eps) >= 32 and all(isinstance(e["start_certified"], bool) for e in eps)
    inside = [e for e in eps if e["start_certified"]]
    assert inside and all(e["cost"] == 0 for e in inside)  # the filter delivers from inside
