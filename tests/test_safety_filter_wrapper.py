"""SafetyFilterWrapper on exact value functions: the filter must prevent every failure that the
unfiltered agent commits, leave the agent alone far from the boundary, and run under SB3."""

import math
import warnings

import numpy as np
import pytest
import torch

from hj_envs import ReachabilityEnv
from hj_envs.envs import TargetReachTask, Task
from hj_envs.systems import SingleIntegrator, analytic_value_function
from safety_filter.integrations.wrapper import SafetyFilterWrapper, delta_from_certificate


class ThroughTheDisk(Task):
    """Start left of the disk at the origin; the goal is on its right."""

    dt, max_episode_steps = 0.05, 60

    def sample_initial_state(self, rng):
        return np.array([-0.9, rng.uniform(-0.05, 0.05)])

    def success(self, s, ops):
        return s[0] >= 0.9

    def progress(self, s, ops):
        return s[0]


def avoid_env():
    system = SingleIntegrator(dim=2, mode="avoid", speed=1.0, radius=0.25)
    return ReachabilityEnv(system=system, task=ThroughTheDisk(system)), system


def run_episode(env, action, seed=0):
    env.reset(seed=seed)
    costs, active = [], []
    for _ in range(200):
        _, _, term, trunc, info = env.step(action)
        costs.append(info["cost"])
        active.append(info.get("filter_active", False))
        if term or trunc:
            break
    return np.array(costs), np.array(active)


def test_filter_prevents_collision_of_a_greedy_agent():
    right = np.array([1.0, 0.0], dtype=np.float32)
    env, system = avoid_env()
    costs, _ = run_episode(env, right)
    assert costs.sum() >= 1.0  # unfiltered, the greedy agent drives into the disk
    env, system = avoid_env()
    vf = analytic_value_function(system)
    filtered = SafetyFilterWrapper(env, vf, certificate=0.0, margin=0.01)
    for seed in range(5):
        costs, active = run_episode(filtered, right, seed)
        assert costs.sum() == 0.0
        assert active.any() and not active[:5].any()  # far from the disk the agent acts
        # the state never entered the certified set's complement {V <= 0}
    assert filtered.interventions > 0


def test_filter_keeps_reach_guarantee_under_a_random_agent():
    system = SingleIntegrator(dim=2, mode="reach", speed=1.0, radius=0.25)
    task = TargetReachTask(system, (-0.6, -0.6), (0.6, 0.6), dt=0.02)
    vf = analytic_value_function(system)
    rng = np.random.default_rng(0)
    reached_unfiltered = reached_filtered = 0
    for seed in range(10):
        for filtered in (False, True):
            env = ReachabilityEnv(system=system, task=task)
            if filtered:
                env = SafetyFilterWrapper(env, vf, certificate=0.0, margin=0.02)
            env.reset(seed=seed)
            x0 = torch.tensor(env.unwrapped.state[None])
            assert vf.value(x0, system.horizon).item() < 0  # starts inside the reach set
            for _ in range(task.deadline_steps):
                _, _, term, trunc, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
                if term or trunc:
                    break
            if filtered:
                reached_filtered += info["success"]
            else:
                reached_unfiltered += info["success"]
    assert reached_filtered == 10
    assert reached_unfiltered < 10


def test_certificate_forms_and_mismatches():
    env, system = avoid_env()
    vf = analytic_value_function(system)
    assert delta_from_certificate(0.25) == 0.25
    assert delta_from_certificate({"delta": -0.1, "converged": True}) == -0.1
    with pytest.raises(ValueError, match="converge"):
        delta_from_certificate({"delta": 0.1, "converged": False})
    with pytest.raises(ValueError, match="does not belong"):
        delta_from_certificate({"delta": 0.1, "value_function": {"sha256": "00"},
                                "system": system.spec()}, vf)
    other = analytic_value_function(SingleIntegrator(dim=2, mode="reach"))
    with pytest.raises(ValueError, match="value function is for"):
        SafetyFilterWrapper(env, other, 0.0)
    with pytest.raises(ValueError, match="finite"):
        SafetyFilterWrapper(env, vf, float("nan"))


def test_safe_action_is_the_optimal_control():
    env, system = avoid_env()
    vf = analytic_value_function(system)
    filtered = SafetyFilterWrapper(env, vf, 0.0, margin=0.0)
    filtered.reset(options={"state": [0.3, 0.4]})
    a = filtered.safe_action()
    # the avoid-optimal control moves straight away from the disk centre, at full speed
    np.testing.assert_allclose(a, [0.6, 0.8], atol=1e-6)
    assert math.isclose(float(np.hypot(*a)), 1.0, rel_tol=1e-6)


def test_filter_works_with_stable_baselines3():
    sb3 = pytest.importorskip("stable_baselines3")
    env, system = avoid_env()
    filtered = SafetyFilterWrapper(env, analytic_value_function(system), 0.0, margin=0.01)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = sb3.PPO("MlpPolicy", filtered, n_steps=64, batch_size=32, n_epochs=1, seed=0,
                        device="cpu")
        model.learn(total_timesteps=128)
    costs = []
    obs, _ = filtered.reset(seed=1)
    for _ in range(60):
        action, _ = model.predict(obs, deterministic=True)
        obs, _, term, trunc, info = filtered.step(action)
        costs.append(info["cost"])
        if term or trunc:
            break
    assert sum(costs) == 0.0


def test_filter_from_a_verification_certificate_file(tmp_path):
    from safety_filter import RolloutConfig, verify

    env, system = avoid_env()
    vf = analytic_value_function(system)
    result = verify(vf, epsilon=0.05, beta=1e-3, seed=0, rollout_config=RolloutConfig(dt=0.05),
                    progress=False, dt_check_samples=0)
    assert result.certified and abs(result.delta) < 0.05  # exact V: delta-hat ~ 0
    path = tmp_path / "cert.json"
    result.to_json(path)
    filtered = SafetyFilterWrapper(env, vf, str(path), margin=0.01)
    assert filtered.delta == pytest.approx(result.delta)
    costs, active = run_episode(filtered, np.array([1.0, 0.0], dtype=np.float32))
    assert costs.sum() == 0.0 and active.any()
    other = analytic_value_function(SingleIntegrator(dim=2, mode="avoid", radius=0.3))
    with pytest.raises(ValueError):
        delta_from_certificate(str(path), other)


def test_filter_on_dubins3d_ground_truth_stops_every_collision():
    """The pursuit agent drives into the obstacle on every seed; behind the filter driven by the
    grid ground truth (level 0) it never does, and still reaches the goal."""
    import gymnasium as gym

    from hj_envs.ground_truth import load_ground_truth
    from safety_filter.evaluation.demo import pursuit_policy
    from safety_filter.evaluation.episodes import run_episodes

    fixture = __import__("pathlib").Path(__file__).parent / "fixtures" / "dubins3d-avoid-gt.npz"
    vf = load_ground_truth(fixture)
    env = gym.make("hj_envs/Dubins3DAvoid-v0")
    policy = pursuit_policy(env)
    raw = run_episodes(env, policy, 6).summary()
    assert raw["failure_rate"] == 1.0
    filtered_env = SafetyFilterWrapper(gym.make("hj_envs/Dubins3DAvoid-v0"), vf, 0.0, margin=0.02)
    filtered = run_episodes(filtered_env, policy, 6).summary()
    assert filtered["failure_rate"] == 0.0 and filtered["success_rate"] == 1.0
    assert 0.0 < filtered["intervention_rate"] < 0.5


def test_avoid_filter_runs_the_verified_time_varying_backup_plan():
    """While interventions last, the safe control is u*(x, grad V(x, T - s)) with s the time since
    they began (the policy the certificate verified); an accepted agent action ends the plan."""
    from hj_envs.value import AnalyticValueFunction

    env, system = avoid_env()
    # gradient direction (cos tau, sin tau): the avoid-optimal unit-ball control rotates with tau
    vf = AnalyticValueFunction(
        system, lambda x, tau: x[:, 0] * torch.cos(tau) + x[:, 1] * torch.sin(tau) + 50.0,
        name="rotating")
    dt, T = env.task.dt, system.horizon
    # level 100: no action ever passes and no state is certified (V(x, T) is about 50), so the
    # plan runs to its end, then applies tau = T (expired, no restart) on every later step;
    # without plan checks (with them, a plan whose simulation passes restarts instead)
    filtered = SafetyFilterWrapper(env, vf, 100.0, margin=0.0, plan_check=0)
    filtered.reset(seed=0)
    taus = []
    for _ in range(25):
        state = filtered.env.unwrapped.state.copy()
        _, _, term, trunc, info = filtered.step(np.zeros(2, dtype=np.float32))
        tau = info["backup_tau"]
        taus.append(tau)
        assert info["filter_active"]
        # the env moved along the applied action (cos tau, sin tau) for one step
        moved = (filtered.env.unwrapped.state - state) / dt
        np.testing.assert_allclose(moved, [math.cos(tau), math.sin(tau)], atol=1e-5)
        if term or trunc:
            break
    n_plan = round(T / dt)
    expect = [T - k * dt if k < n_plan else T for k in range(len(taus))]
    assert len(taus) > n_plan + 2
    np.testing.assert_allclose(taus, expect, atol=1e-9)
    assert filtered.restarts == 0 and filtered.expired_steps == len(taus) - n_plan
    # level -100: every action passes and no plan is ever started
    filtered = SafetyFilterWrapper(env, vf, -100.0, margin=0.0)
    filtered.reset(seed=0)
    _, _, _, _, info = filtered.step(np.zeros(2, dtype=np.float32))
    assert not info["filter_active"] and info["backup_tau"] is None


@pytest.mark.parametrize("float_path", [True, False])
def test_expired_backup_plan_restarts_from_a_certified_state(float_path):
    """A plan that ran its horizon restarts (tau = T again) when the current state lies in the
    certified set ``V(x, T) > delta``; outside it, tau stays at T and the check repeats each step
    until the state is certified again. The same on the float path and through the core."""
    from hj_envs.value import AnalyticValueFunction
    from safety_filter.filtering.core import SafetyFilter

    env, system = avoid_env()
    dt, T = env.task.dt, system.horizon
    n_plan = round(T / dt)
    # gradient (cos 2 pi tau, sin 2 pi tau): each plan drives the car once round a small circle
    vf = AnalyticValueFunction(
        system, lambda x, tau: (x[:, 0] * torch.cos(2 * math.pi * tau)
                                + x[:, 1] * torch.sin(2 * math.pi * tau) + 50.0),
        name="circling")
    # level 45, margin 20: no action passes (V is about 50 < 65), every state is certified (> 45)
    filtered = SafetyFilterWrapper(env, vf, 45.0, margin=20.0, float_path=float_path,
                                   plan_check=0)  # the restart rule itself, without plan checks
    filtered.reset(seed=0, options={"state": np.array([-0.5, 0.5])})  # the circle stays inside
    taus = []
    for _ in range(2 * n_plan + 3):
        _, _, term, trunc, info = filtered.step(np.zeros(2, dtype=np.float32))
        assert info["filter_active"] and not term and not trunc
        taus.append(info["backup_tau"])
    expect = [T - (k % n_plan) * dt for k in range(len(taus))]
    np.testing.assert_allclose(taus, expect, atol=1e-9)
    assert taus[n_plan] == T and taus[2 * n_plan] == T
    assert filtered.restarts == 2 and filtered.expired_steps == 0
    # the core on given rows: an expired plan (s = T) from a certified state restarts, from an
    # uncertified one it runs tau = T and keeps its elapsed time; a running plan is untouched
    # (without plan checks: with them, a plan whose simulation passes restarts anywhere)
    core = SafetyFilter(vf, 45.0, margin=20.0, dt=dt, plan_check=0)
    x = torch.tensor([[0.0, 0.0], [-20.0, 0.0], [0.0, 0.0]], dtype=torch.float64)
    a = torch.zeros(3, 2)
    elapsed = torch.tensor([T, T, 0.5], dtype=torch.float64)
    _, info = core.filter(x, a, None, elapsed)
    assert info.active.all()
    assert info.restarted.tolist() == [True, False, False]
    assert info.expired.tolist() == [False, True, False]
    assert info.backup_tau.tolist() == pytest.approx([T, T, T - 0.5])
    assert info.plan_elapsed.tolist() == pytest.approx([dt, T + dt, 0.5 + dt])
    assert bool(core.plan_expired(T)) and not bool(core.plan_expired(T - dt))
    # the expired, uncertified row comes back into the set: it restarts on that step
    _, info = core.filter(x[:1], a[:1], None, torch.tensor([T + 7 * dt], dtype=torch.float64))
    assert info.restarted.tolist() == [True] and info.plan_elapsed.tolist() == pytest.approx([dt])


def test_backup_plan_saves_a_state_the_stationary_policy_loses(monkeypatch):
    """Regression: with a 9-D model whose tube has not converged at T, the stationary policy
    u*(x, grad V(x, T)) drives the greedy demo agent (seed 18) from the certified set into a
    collision; the verified time-varying backup plan does not."""
    from pathlib import Path

    import gymnasium as gym

    from safety_filter.evaluation.demo import pursuit_policy
    from safety_filter.evaluation.episodes import run_episodes
    from training import load_value_function

    fix = Path(__file__).parent / "fixtures"
    vf = load_value_function(fix / "multi-vehicle-3x128.json")
    cert = fix / "multi-vehicle-3x128.cert.json"

    def episode():
        env = SafetyFilterWrapper(gym.make("hj_envs/MultiVehicleCollision-v0"), vf, cert,
                                  margin=0.02, plan_check=0)  # the plan alone, unchecked
        return run_episodes(env, pursuit_policy(env), episodes=1, seed=18)

    assert episode().failures == 0
    monkeypatch.setattr(SafetyFilterWrapper, "_backup_tau", lambda self: self.system.horizon)
    assert episode().failures == 1  # the old, stationary rule


def test_shipped_multi_vehicle_filter_stops_every_collision_of_the_demo_agent():
    """The shipped 9-D model and certificate: the greedy agent of ``hjr demo`` never collides."""
    import gymnasium as gym

    from safety_filter.evaluation.demo import pursuit_policy
    from safety_filter.evaluation.episodes import run_episodes
    from safety_filter.trust.shipped import load_verified

    vf, cert = load_verified("multi-vehicle-collision")
    env = SafetyFilterWrapper(gym.make("hj_envs/MultiVehicleCollision-v0"), vf, cert, margin=0.02)
    stats = run_episodes(env, pursuit_policy(env), episodes=20, seed=0)
    assert stats.failures == 0 and stats.summary()["episodes"] == 20
