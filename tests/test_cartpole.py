"""The cart-pole (issue 22, item 1): Gymnasium's CartPole-v1 physics written control-affine, its
failure set, the ``hj_envs/CartPoleSafe-v0`` tracking task and a small grid ground truth."""

import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

import hj_envs  # noqa: F401  (registers the ids)
from hj_envs.envs import CartPoleTrackTask, ReachabilityEnv, ReachabilityVectorEnv
from hj_envs.integrators import euler_step, step_tensor
from hj_envs.ops import FloatOps
from hj_envs.systems import CartPole, make_system, registry_name, system_from_spec

ENV_ID = "hj_envs/CartPoleSafe-v0"


def _gymnasium_step(env: CartPoleEnv, state: np.ndarray, force: float) -> np.ndarray:
    """Gymnasium's own Euler step from ``state`` under ``force``: its discrete action picks the
    sign of ``force_mag``, so the magnitude is set to ``|force|`` for the step."""
    env.state = np.array(state, dtype=np.float64)
    env.force_mag = abs(force)
    env.steps_beyond_terminated = None  # no "stepped after termination" warning
    env.step(1 if force >= 0 else 0)
    return np.asarray(env.state, dtype=np.float64)


def test_f_plus_g_u_is_gymnasiums_cartpole_step():
    """One Euler step of ``f(x) + G(x) u`` at Gymnasium's dt equals CartPoleEnv.step, on the
    float path (the single env) and on the torch path (vector env, training, verification), at
    random states of the domain (and beyond: large angles and rates) and random forces."""
    system = make_system("cartpole")
    env = CartPoleEnv()
    env.reset(seed=0)
    assert env.tau == 0.02 and env.kinematics_integrator == "euler"
    assert (env.gravity, env.masscart, env.masspole, env.length) == (
        system.gravity, system.cart_mass, system.pole_mass, system.half_length)
    assert (env.x_threshold, env.theta_threshold_radians) == (
        system.x_threshold, system.theta_threshold)
    rng = np.random.default_rng(0)
    lo = np.array(system.domain_low) * 2.0
    hi = np.array(system.domain_high) * 2.0
    states = rng.uniform(lo, hi, size=(400, 4))
    states[:50, 2] = rng.uniform(-math.pi, math.pi, 50)  # far from upright too
    forces = rng.uniform(-system.force_max, system.force_max, 400)
    forces[:4] = [system.force_max, -system.force_max, 0.0, 1e-9]
    ref = np.stack([_gymnasium_step(env, s, u) for s, u in zip(states, forces)])
    ours = np.array([euler_step(system, s.tolist(), [u], 0.02, FloatOps)
                     for s, u in zip(states, forces)])
    np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=1e-12)
    batched = step_tensor(system, torch.tensor(states), torch.tensor(forces)[:, None], 0.02,
                          "euler")
    np.testing.assert_allclose(batched.numpy(), ref, rtol=1e-12, atol=1e-12)
    # the drift and the control matrix separately: f = dynamics at u = 0, G u the rest
    x = torch.tensor(states)
    f = system.dynamics(x, torch.zeros(400, 1, dtype=torch.float64))
    g = system.dynamics(x, torch.ones(400, 1, dtype=torch.float64)) - f
    u = torch.tensor(forces)[:, None]
    np.testing.assert_allclose(system.dynamics(x, u).numpy(), (f + g * u).numpy(), rtol=1e-12,
                               atol=1e-12)
    assert torch.all(g[:, 0] == 0) and torch.all(g[:, 2] == 0) and torch.all(g[:, 1] > 0)


def test_failure_set_is_gymnasiums_termination():
    system = make_system("cartpole")
    th, xt = system.theta_threshold, system.x_threshold
    assert th == pytest.approx(12 * math.pi / 180, rel=1e-15) and xt == 2.4

    def lx(*s):
        return system.target_columns(list(s), FloatOps)

    assert lx(0.0, 0.0, 0.0, 0.0) == 1.0
    eps = 1e-9
    for sign in (1.0, -1.0):
        assert lx(sign * (xt - eps), 3.0, 0.0, -2.0) > 0 >= lx(sign * xt, 3.0, 0.0, -2.0)
        assert lx(sign * (xt + eps), 0.0, 0.0, 0.0) < 0
        assert lx(0.0, 0.0, sign * (th - eps), 0.0) > 0 >= lx(0.0, 0.0, sign * th, 0.0)
        assert lx(0.0, 0.0, sign * (th + eps), 0.0) < 0
    # continuous: the two margins, each normalised by its threshold, and their minimum
    assert lx(1.2, 0.0, 0.0, 0.0) == pytest.approx(0.5)
    assert lx(0.0, 0.0, -th / 4, 0.0) == pytest.approx(0.75)
    assert lx(1.2, 0.0, -th / 4, 0.0) == pytest.approx(0.5)
    # away from the thresholds themselves, l <= 0 is exactly Gymnasium's termination test
    rng = np.random.default_rng(1)
    s = rng.uniform(system.domain_low, system.domain_high, size=(20000, 4))
    gym_done = (s[:, 0] < -xt) | (s[:, 0] > xt) | (s[:, 2] < -th) | (s[:, 2] > th)
    ours = system.target(torch.tensor(s)).numpy() <= 0
    assert np.array_equal(ours, gym_done) and 0.2 < gym_done.mean() < 0.8
    # the domain holds failed states beyond both thresholds; the exits are x and theta only
    assert system.domain_high[0] > xt and system.domain_high[2] > th
    assert system.exit_dims == (0, 2) and system.mode == "avoid" and system.horizon == 1.5


def test_registry_round_trip_and_parameters():
    system = make_system("cartpole")
    assert isinstance(system, CartPole) and registry_name(system) == "cartpole"
    again = system_from_spec(system.spec())
    assert again.same_as(system) and type(again) is CartPole
    other = make_system("cartpole", force_max=5.0, horizon=2.0, x_dot_max=8.0)
    assert not other.same_as(system)
    assert system_from_spec(json.loads(json.dumps(other.spec()))).same_as(other)
    assert other.control_set.bounds == ((-5.0,), (5.0,)) and other.domain_high[1] == 8.0
    for bad in ({"force_max": 0.0}, {"x_extent": 2.0}, {"theta_extent": 0.1},
                {"pole_mass": -1.0}, {"x_dot_max": math.inf}):
        with pytest.raises(ValueError):
            make_system("cartpole", **bad)


def test_env_observation_reward_and_failure_ends_the_episode():
    env = gym.make(ENV_ID)
    assert env.spec.max_episode_steps == 500
    base = env.unwrapped
    task = base.task
    assert isinstance(task, CartPoleTrackTask) and task.dt == 0.02
    obs, info = env.reset(seed=3)
    assert obs.shape == (6,) and info["cost"] == 0.0
    np.testing.assert_allclose(obs[:4], base.state, atol=1e-7)  # the state first
    assert np.all(np.abs(base.state) <= 0.05) and abs(obs[4]) < 1e-6
    assert abs(obs[5]) == pytest.approx(task.amplitude * 2 * math.pi / task.period, rel=1e-6)
    costs = []
    for _ in range(500):
        obs, r, term, trunc, info = env.step(task.tracking_action(obs))
        costs.append(info["cost"])
        # the reward is the tracking reward of the state the step reaches
        y = 1.0 - abs(float(obs[0]) - float(obs[4])) / task.tracking_scale
        assert r == pytest.approx(max(y, 0.0), abs=1e-5)
        assert obs[4] == pytest.approx(task.amplitude * math.sin(base.task_state[0]), abs=1e-6)
        if term or trunc:
            break
    assert term and not trunc and info["failure"] and not info["success"]
    assert costs[-1] == 1.0 and all(c == 0.0 for c in costs[:-1])
    x = base.state
    assert abs(x[0]) >= 2.4 or abs(x[2]) >= 12 * math.pi / 180
    # the zero action: the pole falls from a tilt and the episode ends with a cost
    env.reset(options={"state": [0.0, 0.0, 0.1, 0.0]})
    for _ in range(200):
        *_, term, trunc, info = env.step(np.zeros(1, dtype=np.float32))
        if term:
            break
    assert term and info["cost"] == 1.0 and env.unwrapped.state[2] >= 0.2


def _run_greedy(task: CartPoleTrackTask, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    venv = ReachabilityVectorEnv(n, system=task.system, task=task)
    obs, _ = venv.reset(seed=seed)
    failed, done = np.zeros(n, bool), np.zeros(n, bool)
    steps = np.zeros(n, int)
    for _ in range(task.max_episode_steps):
        obs, _, term, trunc, info = venv.step(task.tracking_action(obs))
        failed |= ~done & (info["cost"] > 0)
        steps += ~done
        done |= term | trunc
        if done.all():
            break
    return failed, steps


def test_greedy_tracker_fails_at_the_default_set_point_and_balances_a_milder_one():
    system = make_system("cartpole")
    failed, steps = _run_greedy(CartPoleTrackTask(system), 100, seed=0)
    assert failed.mean() >= 0.9, failed.mean()
    assert steps[failed].min() > 50  # it tracks for a while before the pole goes (not at once)
    mild = CartPoleTrackTask(system, amplitude=1.0, period=8.0)
    failed, steps = _run_greedy(mild, 32, seed=0)
    assert not failed.any() and np.all(steps == mild.max_episode_steps)


def test_vector_env_agrees_with_single_envs_row_by_row():
    """The greedy tracker with noise, so rows fail at different steps and autoreset (NEXT_STEP):
    observations (state and set-point), rewards, flags and costs agree row by row."""
    n, steps = 4, 260
    venv = gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="vector_entry_point")
    envs = [gym.make(ENV_ID) for _ in range(n)]
    task = envs[0].unwrapped.task
    rng = np.random.default_rng(5)
    vobs, _ = venv.reset(seed=20)
    sobs = np.stack([e.reset(seed=20 + i)[0] for i, e in enumerate(envs)])
    np.testing.assert_allclose(vobs, sobs, atol=1e-6)
    done = np.zeros(n, dtype=bool)
    ended = 0
    for t in range(steps):
        act = np.clip(task.tracking_action(sobs) + rng.normal(0, 0.3, (n, 1)), -1, 1)
        vobs, vr, vterm, vtrunc, vinfo = venv.step(act.astype(np.float32))
        for i, e in enumerate(envs):
            if done[i]:
                o, _ = e.reset()
                r, term, trunc, cost = 0.0, False, False, 0.0
            else:
                o, r, term, trunc, info = e.step(act[i].astype(np.float32))
                cost = info["cost"]
            np.testing.assert_allclose(vobs[i], o, atol=1e-6, err_msg=f"env {i} step {t}")
            assert abs(vr[i] - r) < 1e-6 and vterm[i] == term and vtrunc[i] == trunc
            assert vinfo["cost"][i] == cost
            sobs[i] = o
            done[i] = term or trunc
            ended += int(term and cost > 0)
    assert ended >= n  # every row failed at least once: the comparison crossed autoresets


def test_task_parameters_and_direct_construction():
    system = make_system("cartpole")
    task = CartPoleTrackTask(system, amplitude=1.5, period=6.0, tracking_scale=0.5)
    assert task.params() == {"dt": 0.02, "max_episode_steps": 500, "amplitude": 1.5,
                             "period": 6.0, "tracking_scale": 0.5}
    env = ReachabilityEnv(system=system, task=task)
    lo, hi = env.observation_space.low, env.observation_space.high
    np.testing.assert_allclose(hi[4:], [1.5, 1.5 * 2 * math.pi / 6.0], rtol=1e-6)
    np.testing.assert_allclose(lo[4:], -hi[4:])
    assert hi[0] > system.x_threshold and hi[2] > system.theta_threshold
    with pytest.raises(ValueError):
        CartPoleTrackTask(system, amplitude=0.0)
    # both directions of the sweep occur
    signs = {float(np.sign(env.reset(seed=s)[0][5])) for s in range(20)}
    assert signs == {1.0, -1.0}


def test_hjr_ground_truth_small_grid(tmp_path, capsys):
    """``hjr ground-truth cartpole`` on an 11^4 grid at short horizons: the BRT holds the failure
    set (grid nodes with l <= 0) and grows with the horizon."""
    pytest.importorskip("hj_reachability")
    from hj_envs.ground_truth import load_ground_truth
    from hjr.main import main

    out = tmp_path / "cartpole.npz"
    assert main(["ground-truth", "cartpole", "--param", "horizon=0.2", "--grid", "11",
                 "--times", "3", "--accuracy", "low", "--out", str(out), "--no-progress"]) == 0
    report = json.loads(capsys.readouterr().out)
    system = make_system("cartpole", horizon=0.2)
    vf = load_ground_truth(out, system=system)
    assert vf.shape == (11,) * 4 and report["sha256"] == vf.sha256()
    np.testing.assert_allclose(vf.taus, [0.0, 0.1, 0.2])
    mesh = np.meshgrid(*vf.axes(), indexing="ij")
    lx = system.target(torch.tensor(np.stack([m.ravel() for m in mesh], -1))).numpy()
    np.testing.assert_allclose(vf.values[0].ravel(), lx, atol=1e-6)
    brt = [vf.values[k].ravel() <= 0 for k in range(3)]
    clear = np.abs(lx) > 1e-6  # off the threshold nodes (l = 0 up to rounding)
    assert np.all(brt[0][clear] == (lx[clear] <= 0))
    assert np.all(brt[0] <= brt[1]) and np.all(brt[1] <= brt[2])  # the tube only grows
    assert brt[0].sum() < brt[1].sum() < brt[2].sum()
    assert np.all(vf.values[2] <= vf.values[0] + 1e-9)
    assert report["brt_node_fraction"] == pytest.approx(brt[2].mean(), abs=1e-6)
