"""The Gymnasium env suite (acceptance 2 and 4 of the foundation issue)."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import hj_envs  # noqa: F401  (registers the ids)
from hj_envs.envs import ENV_PRESETS

ENV_IDS = [env_id for _, _, env_id in ENV_PRESETS.values()]


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_gymnasium_check_env_strict(env_id):
    env = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=False)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_sb3_check_env(env_id):
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_checker.check_env(env.unwrapped, warn=True)


def rollout(env_id, seed, actions):
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    states, rewards, costs = [obs], [], []
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        states.append(obs)
        rewards.append(r)
        costs.append(info["cost"])
        if term or trunc:
            obs, _ = env.reset()
            states.append(obs)
    return np.array(states), np.array(rewards), np.array(costs)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_same_trajectory(env_id):
    env = gym.make(env_id)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(150, env.action_space.shape[0])).astype(np.float32)
    a = rollout(env_id, 7, actions)
    b = rollout(env_id, 7, actions)
    c = rollout(env_id, 8, actions)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0][0], c[0][0])


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_rgb_array_frames(env_id, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    frames = [env.render()]
    for _ in range(3):
        env.step(env.action_space.sample())
        frames.append(env.render())
    for f in frames:
        assert isinstance(f, np.ndarray) and f.dtype == np.uint8
        assert f.ndim == 3 and f.shape[2] == 3 and f.shape[0] > 100 and f.shape[1] > 100
        assert f.std() > 0  # something is drawn
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_vector_env_matches_single_envs(env_id):
    n, steps = 6, 130
    venv = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point")
    assert venv.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    envs = [gym.make(env_id) for _ in range(n)]
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1, 1, size=(steps, n, venv.single_action_space.shape[0]))
    vobs, _ = venv.reset(seed=10)
    sobs = np.stack([e.reset(seed=10 + i)[0] for i, e in enumerate(envs)])
    np.testing.assert_allclose(vobs, sobs, atol=1e-6)
    done = np.zeros(n, dtype=bool)
    episodes_ended = 0
    for t in range(steps):
        vobs, vr, vterm, vtrunc, vinfo = venv.step(actions[t])
        for i, e in enumerate(envs):
            if done[i]:  # NEXT_STEP autoreset: this step resets
                o, _ = e.reset()
                r, term, trunc, cost = 0.0, False, False, 0.0
            else:
                o, r, term, trunc, info = e.step(actions[t, i])
                cost = info["cost"]
            np.testing.assert_allclose(vobs[i], o, atol=1e-6, err_msg=f"env {i} step {t}")
            assert abs(vr[i] - r) < 1e-6 and vterm[i] == term and vtrunc[i] == trunc
            assert vinfo["cost"][i] == cost
            done[i] = term or trunc
            episodes_ended += int(done[i])
    assert episodes_ended > 0  # the comparison crossed at least one autoreset


def test_reset_with_state_and_cost_on_failure():
    env = gym.make("hj_envs/Dubins3DAvoid-v0")
    obs, info = env.reset(options={"state": [-0.5, 0.0, 0.0]})
    np.testing.assert_allclose(obs, [-0.5, 0.0, 0.0])
    costs = []
    for _ in range(20):  # straight ahead into the obstacle
        obs, r, term, trunc, info = env.step(np.zeros(1, dtype=np.float32))
        costs.append(info["cost"])
        if term:
            break
    assert costs[-1] == 1.0 and all(c == 0.0 for c in costs[:-1]) and info["failure"]
    assert np.hypot(obs[0], obs[1]) <= 0.25
    # without termination the episode continues through the obstacle
    env = gym.make("hj_envs/Dubins3DAvoid-v0", terminate_on_failure=False)
    env.reset(options={"state": [-0.5, 0.0, 0.0]})
    costs = [env.step(np.zeros(1, dtype=np.float32))[4]["cost"] for _ in range(30)]
    assert sum(costs) > 1


def test_reach_deadline_is_a_failure():
    env = gym.make("hj_envs/Dubins3DReach-v0")
    env.reset(options={"state": [0.7, 0.0, np.pi / 2]})  # driving past: misses the disk
    for t in range(1000):  # noqa: B007  (t is read after the loop)
        _, _, term, trunc, info = env.step(np.zeros(1, dtype=np.float32))
        if term or trunc:
            break
    assert term and info["failure"] and info["cost"] == 1.0 and not info["success"]
    assert t + 1 == env.unwrapped.task.deadline_steps
    env.reset(options={"state": [0.4, 0.0, np.pi - 1e-9]})  # heading at the disk
    for _ in range(100):
        _, r, term, trunc, info = env.step(np.zeros(1, dtype=np.float32))
        if term:
            break
    assert info["success"] and info["cost"] == 0.0 and r > 10.0


def test_action_mapping_and_bad_actions():
    env = gym.make("hj_envs/Dubins3DAvoid-v0").unwrapped
    np.testing.assert_allclose(env.control_of(np.array([1.0])), [1.1])
    np.testing.assert_allclose(env.control_of(np.array([-1.0])), [-1.1])
    np.testing.assert_allclose(env.control_of(np.array([0.5])), [0.55])
    np.testing.assert_allclose(env.control_of(np.array([7.0])), [1.1])  # clipped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan], dtype=np.float32))
    for bad in (np.zeros(2, dtype=np.float32), np.zeros((1, 1), dtype=np.float32), 0.5):
        with pytest.raises(ValueError, match=r"shape \(1,\)"):
            env.step(bad)
    with pytest.raises(ValueError, match="options"):
        env.reset(options={"state": [0.0, 0.0]})


def test_reset_inside_the_failure_set_costs_one_and_ends_at_once():
    env = gym.make("hj_envs/Dubins3DAvoid-v0")
    _, info = env.reset(seed=0)
    assert info["cost"] == 0.0 and info["failure"] is False
    _, info = env.reset(options={"state": [0.1, 0.0, 0.0]})  # inside the obstacle (R = 0.25)
    assert info["cost"] == 1.0 and info["failure"] is True
    _, _, term, _, info = env.step(np.zeros(1, dtype=np.float32))
    assert term and info["cost"] == 1.0


def test_reach_start_inside_the_target_succeeds_on_the_first_step():
    """The certificate counts J = min over k >= 0 of l(x_k): a reach start in the goal has reached
    it. The car below starts inside the goal disk (R = 0.25), pointing out of it; one step of
    0.02 s moves it 0.012 out, so only the start can make the episode a success; a start just
    outside the disk does not succeed."""
    inside, outside = [0.2, 0.0, 0.0], [0.3, 0.0, 0.0]
    env = gym.make("hj_envs/Dubins3DReach-v0")
    _, info = env.reset(options={"state": inside})
    assert info["success"] is True and info["cost"] == 0.0
    _, _, term, _, info = env.step(np.zeros(1, dtype=np.float32))
    assert term and info["success"] and info["cost"] == 0.0
    _, info = env.reset(options={"state": outside})
    assert "success" not in info
    _, _, term, _, info = env.step(np.zeros(1, dtype=np.float32))
    assert not term and not info["success"]
    venv = gym.make_vec("hj_envs/Dubins3DReach-v0", num_envs=2,
                        vectorization_mode="vector_entry_point")
    venv.reset(seed=0, options={"state": np.array([inside, outside])})
    _, _, term, _, info = venv.step(np.zeros((2, 1), dtype=np.float32))
    assert term.tolist() == [True, False] and info["success"].tolist() == [True, False]
    _, _, term, _, info = venv.step(np.zeros((2, 1), dtype=np.float32))  # row 0 autoresets
    assert not info["success"].any()


def test_unknown_preset_and_bad_vector_args():
    with pytest.raises(ValueError, match="unknown env preset"):
        hj_envs.ReachabilityEnv("dubins9d")
    venv = gym.make_vec("hj_envs/Dubins3DAvoid-v0", num_envs=3, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((2, 1)))


def test_vector_env_throughput_floor():
    """Coarse floor only (benchmarks/env_throughput.py measures the real figure): 4096 Dubins cars,
    RK4. The best of 30 step times, on one intra-op thread (torch's thread pool stalls when the
    other core is busy), so a busy machine does not make it flake."""

    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rate = _best_vector_rate()
    finally:
        torch.set_num_threads(threads)
    assert rate > 200_000, rate  # measured ~4-8 M state-steps/s on 2 cores


def _best_vector_rate() -> float:
    import time

    venv = gym.make_vec("hj_envs/Dubins3DAvoid-v0", num_envs=4096,
                        vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    a = np.zeros((4096, 1), dtype=np.float32)
    best = float("inf")
    for _ in range(30):
        t0 = time.perf_counter()
        venv.step(a)
        best = min(best, time.perf_counter() - t0)
    return 4096 / best


def test_control_to_action_inverts_action_to_control_on_the_box():
    """``control_to_action`` is ``action_to_control``'s inverse on a box control set, and a
    control past the box saturates at the action bounds."""
    from hj_envs.envs.core import action_to_control, control_to_action

    system = hj_envs.make_system("quadrotor2d")
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, size=(64, 2)).astype(np.float32)
    u = action_to_control(system, a)
    np.testing.assert_allclose(control_to_action(system, u), a, atol=1e-6)
    lo, hi = system.control_set.bounds
    np.testing.assert_array_equal(control_to_action(system, [lo[0] - 1, hi[1] + 1]), [-1, 1])
    assert control_to_action(system, u[0]).shape == (2,)
