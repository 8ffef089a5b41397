"""Episode-level certificates: the sample count, the Clopper-Pearson bound, filtered vs unfiltered."""

import math

import numpy as np
import pytest
from test_safety_filter_wrapper import avoid_env

from hj_envs.systems import analytic_value_function
from safety_filter.evaluation.episodes import certify_episodes
from safety_filter.integrations.wrapper import SafetyFilterWrapper
from safety_filter.verification.scenario import exact_sample_count

RIGHT = np.array([1.0, 0.0], dtype=np.float32)


def greedy(obs):
    return RIGHT


def test_filtered_greedy_agent_is_certified_and_the_unfiltered_one_is_not():
    env, system = avoid_env()
    filtered = SafetyFilterWrapper(env, analytic_value_function(system), 0.0, margin=0.01)
    cert = certify_episodes(filtered, greedy, epsilon=0.05, beta=1e-3, seed=0, progress=False)
    n = exact_sample_count(0.05, 1e-3)
    assert cert.episodes == n == math.ceil(math.log(1e-3) / math.log(0.95))
    assert cert.failures == 0 and cert.certified
    # no failure in N episodes: the bound is 1 - beta^(1/N), just below epsilon
    assert cert.failure_bound == pytest.approx(1 - 1e-3 ** (1 / n), rel=1e-9)
    assert cert.failure_bound <= 0.05 and cert.successes == n
    assert "at most" in cert.guarantee and cert.to_dict()["failures"] == 0
    raw, _ = avoid_env()
    bad = certify_episodes(raw, greedy, epsilon=0.05, beta=1e-3, progress=False)
    assert bad.failures == bad.episodes and bad.failure_bound == 1.0 and bad.certified is False


def test_fixed_episode_count_gives_the_supported_bound():
    env, system = avoid_env()
    filtered = SafetyFilterWrapper(env, analytic_value_function(system), 0.0, margin=0.01)
    cert = certify_episodes(filtered, greedy, beta=0.01, episodes=30, progress=False)
    assert cert.episodes == 30 and cert.epsilon is None and cert.certified is None
    assert cert.failure_bound == pytest.approx(1 - 0.01 ** (1 / 30), rel=1e-9)


def test_certify_episodes_bad_input():
    env, _ = avoid_env()
    with pytest.raises(ValueError, match="epsilon"):
        certify_episodes(env, greedy, epsilon=1.5, progress=False)
    with pytest.raises(ValueError, match="beta"):
        certify_episodes(env, greedy, epsilon=0.1, beta=0.0, progress=False)
    with pytest.raises(ValueError, match="give epsilon"):
        certify_episodes(env, greedy, progress=False)
    with pytest.raises(ValueError, match="episodes"):
        certify_episodes(env, greedy, episodes=0, progress=False)
    with pytest.raises(RuntimeError, match="max_steps"):
        certify_episodes(env, lambda obs: np.zeros(2, dtype=np.float32), episodes=1, max_steps=3,
                         progress=False)
