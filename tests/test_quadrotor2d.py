"""The planar quadrotor (safe-control-gym's quadrotor_2D): its dynamics against safe-control-gym's
equations written in their own state order, its thrust limits, its failure set and the wind
game's Hamiltonian against a brute-force max-min."""

import itertools
import math

import numpy as np
import pytest
import torch

import hj_envs
from hj_envs.systems import PlanarQuadrotor, system_from_spec
from hj_envs.systems.quadrotor2d import CRAZYFLIE


def scg_rhs(state_scg, t1, t2, m, g, arm, iyy):
    """safe-control-gym's symbolic 2-D model, state ``(x, x_dot, z, z_dot, theta, theta_dot)``."""
    x, xd, z, zd, th, thd = state_scg
    return np.array([xd, math.sin(th) * (t1 + t2) / m, zd, math.cos(th) * (t1 + t2) / m - g, thd,
                     arm * (t2 - t1) / iyy / math.sqrt(2)])


def test_dynamics_are_safe_control_gyms_in_its_state_order():
    q = hj_envs.make_system("quadrotor2d")
    rng = np.random.default_rng(0)
    perm = [0, 2, 4, 1, 3, 5]  # ours (x, z, theta, vx, vz, omega) -> theirs' index of each
    for _ in range(50):
        ours = rng.uniform(np.asarray(q.domain_low), np.asarray(q.domain_high))
        theirs = np.empty(6)
        theirs[perm] = ours
        u = rng.uniform(q.thrust_min, q.thrust_max, size=2)
        want = scg_rhs(theirs, *u, CRAZYFLIE["mass"], CRAZYFLIE["gravity"], CRAZYFLIE["arm"],
                       CRAZYFLIE["inertia"])[perm]
        got = q.dynamics(torch.tensor(ours)[None], torch.tensor(u)[None])[0].numpy()
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_thrust_limits_hover_and_authority():
    """Default thrusts: safe-control-gym's normalised RL action space, each rotor within 10% of
    hover; the full motor range (thrust-to-weight 2.25) is a parameter away."""
    q = hj_envs.make_system("quadrotor2d")
    m, g = CRAZYFLIE["mass"], CRAZYFLIE["gravity"]
    assert (q.thrust_min, q.thrust_max) == pytest.approx((0.9 * m * g / 2, 1.1 * m * g / 2))
    upright = torch.zeros(1, 6, dtype=torch.float64)
    upright[0, 1] = 1.0
    hover = q.dynamics(upright, torch.full((1, 2), m * g / 2, dtype=torch.float64))[0]
    assert hover.abs().max().item() < 1e-12  # the hover thrust balances gravity exactly
    full = q.dynamics(upright, torch.full((1, 2), q.thrust_max, dtype=torch.float64))[0]
    assert full[4].item() == pytest.approx(0.1 * g)
    spin = q.dynamics(upright, torch.tensor([[q.thrust_min, q.thrust_max]], dtype=torch.float64))[0]
    assert spin[5].item() == pytest.approx(0.0397 * 0.2 * m * g / 2 / (1.4e-5 * math.sqrt(2)))
    assert 52 < spin[5].item() < 54  # rad/s^2
    motors = PlanarQuadrotor(thrust_min=0.0, thrust_max=2.25 * m * g / 2)
    top = motors.dynamics(upright, torch.full((1, 2), motors.thrust_max, dtype=torch.float64))[0]
    assert top[4].item() == pytest.approx(1.25 * g)
    with pytest.raises(ValueError, match="cannot lift"):
        PlanarQuadrotor(thrust_min=0.0, thrust_max=0.1)
    with pytest.raises(ValueError, match="thrust_min < thrust_max"):
        PlanarQuadrotor(thrust_min=0.2, thrust_max=0.15)


def test_failure_set_is_ground_ceiling_and_obstacle():
    q = hj_envs.make_system("quadrotor2d")
    pts = torch.tensor([[1.5, 0.5], [1.5, 1.9], [1.5, -0.1], [1.5, 2.1], [0.0, 1.0], [0.2, 1.0],
                        [0.4, 1.0], [-1.0, 0.05]], dtype=torch.float64)
    x = torch.zeros(len(pts), 6, dtype=torch.float64)
    x[:, :2] = pts
    want = [0.5, 0.1, -0.1, -0.1, -0.3, -0.1, 0.1, 0.05]
    torch.testing.assert_close(q.target(x), torch.tensor(want, dtype=torch.float64))
    assert q.exit_dims == (0, 1) and q.periodic_dims == ()


def test_wind_hamiltonian_is_max_over_thrusts_of_min_over_gusts():
    w = hj_envs.make_system("quadrotor2d-wind")
    assert w.disturbance_dim == 2 and hj_envs.make_system("quadrotor2d").disturbance_dim == 0
    g = torch.Generator().manual_seed(4)
    x = w.sample_domain(32, g, dtype=torch.float64)
    p = torch.randn(32, 6, generator=g, dtype=torch.float64)
    us = torch.tensor(list(itertools.product(np.linspace(w.thrust_min, w.thrust_max, 41),
                                             repeat=2)))
    ds = torch.tensor(list(itertools.product(np.linspace(-w.wind, w.wind, 11), repeat=2)))
    brute = torch.empty(32, dtype=torch.float64)
    for i in range(32):
        xi = x[i:i + 1].expand(len(us) * len(ds), 6)
        uu = us.repeat_interleave(len(ds), 0)
        dd = ds.repeat(len(us), 1)
        inner = (w.dynamics(xi, uu, dd) @ p[i]).view(len(us), len(ds))
        brute[i] = inner.min(1).values.max()
    torch.testing.assert_close(w.hamiltonian(x, p), brute, rtol=1e-10, atol=1e-10)
    d = w.optimal_disturbance(x, p)
    assert d.abs().max().item() == pytest.approx(w.wind)


def test_registry_round_trip_and_bad_parameters():
    for name in ("quadrotor2d", "quadrotor2d-wind"):
        q = hj_envs.make_system(name)
        assert system_from_spec(q.spec()).same_as(q)
    with pytest.raises(ValueError, match="finite"):
        PlanarQuadrotor(mass=float("nan"))
    with pytest.raises(ValueError, match="wind >= 0"):
        PlanarQuadrotor(wind=-1.0)


def _greedy_episodes(system_params: dict, seeds: range) -> list[dict]:
    import gymnasium as gym

    env = gym.make("hj_envs/Quadrotor2DAvoid-v0", system_params=system_params)
    task = env.unwrapped.task
    out = []
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        for _ in range(task.max_episode_steps):
            obs, _, term, trunc, info = env.step(task.tracking_action(obs))
            if term or trunc:
                break
        out.append(info)
    return out


def test_greedy_agent_hits_the_obstacle_and_reaches_the_goal_without_it():
    """The task's point: the straight path meets the obstacle. The same controller reaches the
    goal once the obstacle stands aside (so it is a competent controller, not a crashing one)."""
    hit = _greedy_episodes({}, range(10))
    assert all(i["failure"] and not i["success"] for i in hit)
    clear = _greedy_episodes({"obstacle": (0.0, 1.7)}, range(10))
    assert all(i["success"] and not i["failure"] for i in clear)


def test_tracking_action_batches_and_hover_is_the_midpoint_thrust():
    import gymnasium as gym

    env = gym.make("hj_envs/Quadrotor2DAvoid-v0")
    task, q = env.unwrapped.task, env.unwrapped.system
    obs = np.zeros((3, 6))
    obs[:, :2] = task.goal  # at the goal, at rest: hover
    a = task.tracking_action(obs)
    assert a.shape == (3, 2) and task.tracking_action(obs[0]).shape == (2,)
    hover = q.mass * q.gravity / 2
    np.testing.assert_allclose(env.unwrapped.control_of(a[0]), [hover, hover], rtol=1e-6)
