"""Games and disturbances in the systems and envs: Air3D, the windy car, ``disturbance=``."""

import math

import numpy as np
import pytest
import torch

from hj_envs.envs.core import ReachabilityEnv
from hj_envs.envs.disturbances import (
    AdversarialDisturbance,
    make_disturbance,
    register_default_adversary,
)
from hj_envs.envs.vector import ReachabilityVectorEnv
from hj_envs.integrators import step_tensor
from hj_envs.ops import TorchOps
from hj_envs.systems import Air3D, Dubins3D, make_system
from hj_envs.value import AnalyticValueFunction

WINDY = {"wind": 0.1}


def test_air3d_hamiltonian_is_the_closed_form():
    s = Air3D()
    g = torch.Generator().manual_seed(0)
    x = s.sample_domain(512, generator=g, dtype=torch.float64)
    p = torch.randn(512, 3, generator=g, dtype=torch.float64)
    px, py, pp = p.unbind(-1)
    xx, yy, psi = x.unbind(-1)
    ve, vp, we, wp = 0.75, 0.75, 3.0, 3.0
    closed = (px * (-ve + vp * torch.cos(psi)) + py * vp * torch.sin(psi)
              + we * (px * yy - py * xx - pp).abs() - wp * pp.abs())
    torch.testing.assert_close(s.hamiltonian(x, p), closed, rtol=1e-6, atol=1e-6)
    # the optimal inputs attain it
    u, d = s.optimal_control(x, p), s.optimal_disturbance(x, p)
    f = torch.stack(s.dynamics_columns(list(x.unbind(-1)), list(u.unbind(-1)), TorchOps,
                                       list(d.unbind(-1))), -1)
    torch.testing.assert_close((p * f).sum(-1), closed, rtol=1e-6, atol=1e-6)


def test_air3d_rate_bound_holds_on_rk4_steps():
    """||(x, y)|| changes by at most (v_e + v_p) dt per step, whatever the turn rates."""
    s = Air3D()
    g = torch.Generator().manual_seed(1)
    x = s.sample_domain(4096, generator=g, dtype=torch.float64)
    dt = 0.05
    u = (torch.rand(4096, 1, generator=g, dtype=torch.float64) * 2 - 1) * 3.0
    d = (torch.rand(4096, 1, generator=g, dtype=torch.float64) * 2 - 1) * 3.0
    y = step_tensor(s, x, u, dt, "rk4", d)
    change = (torch.hypot(y[:, 0], y[:, 1]) - torch.hypot(x[:, 0], x[:, 1])).abs()
    assert float(change.max()) <= s.target_rate_bound * dt
    assert float(change.max()) > 0.9 * 1.5 * dt  # the bound is nearly attained: not vacuous


def test_air3d_without_a_turning_pursuer_has_no_disturbance():
    assert Air3D(pursuer_omega=0.0).disturbance_set is None
    with pytest.raises(ValueError, match="avoid"):
        Air3D(mode="reach")


def test_windless_car_keeps_its_spec_and_a_windy_one_records_the_wind():
    plain = Dubins3D().spec()
    assert "wind" not in plain["params"] and Dubins3D(wind=0.0).spec() == plain
    windy = make_system("dubins3d-avoid-wind")
    assert windy.spec()["params"]["wind"] == 0.1 and windy.disturbance_dim == 2
    with pytest.raises(ValueError, match="wind"):
        Dubins3D(wind=-0.1)


@pytest.mark.parametrize("method", ["euler", "rk4"])
def test_windy_car_bounds_hold_under_random_wind(method):
    """lower <= min_k l(x_k) <= upper for random controls and random wind, by brute force."""
    s = Dubins3D(wind=0.15)
    g = torch.Generator().manual_seed(2)
    b, k, dt = 2048, 40, 0.025
    x0 = s.sample_domain(b, generator=g, dtype=torch.float64)
    lower, upper = s.target_bounds(x0, k * dt, dt)
    x, true_min = x0, s.target(x0)
    for _ in range(k):
        u = (torch.rand(b, 1, generator=g, dtype=torch.float64) * 2 - 1) * s.omega_max
        sign = torch.randint(0, 2, (b, 2), generator=g).double() * 2 - 1  # bang-bang wind
        x = step_tensor(s, x, u, dt, method, sign * s.wind)
        true_min = torch.minimum(true_min, s.target(x))
    assert bool((lower <= true_min + 1e-9).all())
    assert bool((true_min <= upper + 1e-9).all())
    # and the widened bounds are still informative: most rows decided one way or the other
    plain_lo, _ = Dubins3D().target_bounds(x0, k * dt, dt)
    torch.testing.assert_close(lower, plain_lo - math.sqrt(2) * 0.15 * k * dt)


def _windy(**kw):
    return ReachabilityEnv("dubins3d-avoid", system_params=WINDY, **kw)


def test_random_wind_is_seeded_piecewise_constant_and_inside_the_box():
    runs = []
    for _ in range(2):
        env = _windy(disturbance="random", disturbance_period=0.25)  # 5 steps of 0.05 s
        env.reset(seed=7)
        runs.append(np.array([env.step(np.zeros(1))[-1]["disturbance"] for _ in range(20)]))
    np.testing.assert_array_equal(runs[0], runs[1])
    d = runs[0]
    assert np.all(np.abs(d) <= 0.1)
    for block in range(4):
        assert np.all(d[5 * block:5 * block + 5] == d[5 * block])  # held for the period
    assert len({tuple(r) for r in d}) == 4  # redrawn every period


def test_initial_states_do_not_depend_on_the_disturbance():
    a, b = _windy(disturbance="random"), _windy()
    for seed in (0, 1, 2):
        np.testing.assert_array_equal(a.reset(seed=seed)[0], b.reset(seed=seed)[0])
    assert np.all(b.step(np.zeros(1))[-1]["disturbance"] == 0.0)


def test_a_callable_disturbance_is_applied_and_checked():
    env = _windy(disturbance=lambda x, t: np.array([0.1, -0.05]))
    env.reset(seed=0)
    x0 = env.state
    env.step(np.zeros(1))
    s = env.unwrapped.system
    want = step_tensor(s, torch.tensor(x0[None]), torch.zeros(1, 1, dtype=torch.float64), 0.05,
                       "rk4", torch.tensor([[0.1, -0.05]], dtype=torch.float64))[0].numpy()
    np.testing.assert_allclose(env.state, want, rtol=0, atol=1e-12)
    bad = _windy(disturbance=lambda x, t: np.array([0.2, 0.0]))
    bad.reset(seed=0)
    with pytest.raises(ValueError, match="outside the disturbance box"):
        bad.step(np.zeros(1))


def test_adversarial_wind_is_the_best_response_of_the_value():
    """With V = l (distance to the disk minus R), the wind that minimises dV/dt blows straight at
    the obstacle: d = -w sign(p)."""
    s = make_system("dubins3d-avoid-wind")
    vf = AnalyticValueFunction(s, lambda x, tau: s.target(x), name="target")
    env = ReachabilityEnv("dubins3d-avoid", system_params=WINDY, disturbance="adversarial",
                          disturbance_value_function=vf)
    env.reset(seed=4)
    x0 = env.state
    d = env.step(np.zeros(1))[-1]["disturbance"]
    np.testing.assert_allclose(d, -0.1 * np.sign(x0[:2]))


def test_the_default_adversary_comes_from_the_registry():
    s = make_system("air3d")
    with pytest.raises(ValueError, match="needs a value function"):
        make_disturbance(make_system("air3d", radius=0.3), "adversarial")
    calls = []

    class Zero:
        system = s

        def value_and_gradient(self, x, tau):
            calls.append(x.shape)
            return torch.zeros(x.shape[0]), torch.ones_like(x)

    register_default_adversary(s, Zero)
    sig = make_disturbance(s, "adversarial")
    assert isinstance(sig, AdversarialDisturbance)
    d = sig(np.zeros((3, 3)), np.zeros(3), np.ones(3))
    np.testing.assert_array_equal(d, -3.0 * np.ones((3, 1)))  # p_psi = 1 > 0: d minimises
    assert calls == [(3, 3)]


def test_systems_without_a_disturbance_refuse_one():
    with pytest.raises(ValueError, match="no disturbance input"):
        ReachabilityEnv("dubins3d-avoid", disturbance="random")
    with pytest.raises(ValueError, match="disturbance must be one of"):
        _windy(disturbance="gusty")


def test_vector_rows_match_single_envs_with_random_wind():
    n = 4
    vec = ReachabilityVectorEnv(n, "dubins3d-avoid", system_params=WINDY, disturbance="random",
                                disturbance_period=0.15)
    vec.reset(seed=10)
    singles = [_windy(disturbance="random", disturbance_period=0.15) for _ in range(n)]
    for i, e in enumerate(singles):
        e.reset(seed=10 + i)
    rng = np.random.default_rng(0)
    for _ in range(10):
        a = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
        obs, _, term, _, info = vec.step(a)
        assert not term.any()
        for i, e in enumerate(singles):
            o, *_, inf = e.step(a[i])
            np.testing.assert_array_equal(inf["disturbance"], info["disturbance"][i])
            np.testing.assert_allclose(o, obs[i], rtol=0, atol=1e-6)


def test_registry_names_prefer_the_factory_whose_own_choices_match():
    from hj_envs.systems import registry_name

    for name in ("dubins3d-avoid", "dubins3d-reach", "dubins3d-avoid-wind", "air3d"):
        assert registry_name(make_system(name)) == name
    assert registry_name(Dubins3D(wind=0.05)) == "dubins3d-avoid"  # a wind of its own
    assert registry_name(Dubins3D(mode="reach", wind=0.05)) == "dubins3d-reach"


def _greedy_evader(obs):
    """Steer at the waypoint (obs[3:5], in the evader's frame), ignoring the pursuer."""
    return np.array([np.clip(3.0 * math.atan2(obs[4], obs[3]), -1.0, 1.0)], dtype=np.float32)


def test_air3d_env_frames_agree_and_the_chased_greedy_evader_is_caught():
    import gymnasium as gym

    env = gym.make("hj_envs/Air3D-v0")  # default: a pure-pursuit pursuer
    base = env.unwrapped
    assert base.observation_space.shape == (5,) and base.task.extra_names == ("X", "Y", "Theta")
    caught = 0
    for ep in range(20):
        obs, _ = env.reset(seed=ep)
        while True:
            obs, _, term, trunc, info = env.step(_greedy_evader(obs))
            # the observation starts with the relative state, the filter's state
            np.testing.assert_allclose(obs[:3], base.state, atol=1e-6)
            ex, ey, th = base.task_state
            wx, wy = 2.0 - ex, -ey
            np.testing.assert_allclose(
                obs[3:], [math.cos(th) * wx + math.sin(th) * wy,
                          -math.sin(th) * wx + math.cos(th) * wy], atol=1e-5)
            if term or trunc:
                caught += info["cost"] > 0
                break
    assert caught == 20  # the straight path meets the pursuer


def test_air3d_vector_env_matches_single_envs():
    import gymnasium as gym

    n = 4
    vec = gym.make_vec("hj_envs/Air3D-v0", num_envs=n, vectorization_mode="vector_entry_point",
                       disturbance="random")
    singles = [gym.make("hj_envs/Air3D-v0", disturbance="random") for _ in range(n)]
    vobs, _ = vec.reset(seed=3)
    sobs = np.stack([e.reset(seed=3 + i)[0] for i, e in enumerate(singles)])
    np.testing.assert_allclose(vobs, sobs, atol=1e-6)
    rng = np.random.default_rng(0)
    for _ in range(6):
        a = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
        vobs, vr, vterm, _, vinfo = vec.step(a)
        for i, e in enumerate(singles):
            if vterm[i]:
                continue
            o, r, *_ = e.step(a[i])
            np.testing.assert_allclose(vobs[i], o, atol=1e-5)
            assert abs(vr[i] - r) < 1e-5


def test_the_filters_worst_corner_lookahead_against_a_dense_search():
    """The look-ahead value is the minimum over the disturbance box's corners. Against a dense
    21 x 21 search of the box (which contains the corners) it can only be larger, by at most the
    second-order term (w dt)^2 / r of a value that curves like the distance to the obstacle."""
    from safety_filter import SafetyFilter

    s = Dubins3D(wind=0.15)
    vf = AnalyticValueFunction(
        s, lambda x, tau: torch.hypot(x[:, 0], x[:, 1]) - 0.25 + 0.05 * torch.sin(x[:, 2]),
        name="smooth")
    f = SafetyFilter(vf, 0.0, margin=0.0, dt=0.05)
    g = torch.Generator().manual_seed(0)
    x = s.sample_domain(256, generator=g, dtype=torch.float64)
    x = x[torch.hypot(x[:, 0], x[:, 1]) > 0.3]
    u = f.control_of(torch.rand(x.shape[0], 1, generator=g, dtype=torch.float64) * 2 - 1)
    v_corner, x_worst = f.lookahead_value(x, u, 1.0)
    grid = torch.linspace(-0.15, 0.15, 21, dtype=torch.float64)
    dense = torch.full((x.shape[0],), float("inf"), dtype=torch.float64)
    for dx in grid:
        for dy in grid:
            d = torch.tensor([dx, dy], dtype=torch.float64).expand(x.shape[0], -1)
            v = vf.value(f.lookahead(x, u, d).float(), 1.0).double()
            dense = torch.minimum(dense, v)
    gap = v_corner.double() - dense
    assert float(gap.min()) >= -1e-6  # the corners are among the searched points
    assert float(gap.max()) <= (0.15 * 0.05) ** 2 / 0.3 * 2
    # and the worst corner is worse than no wind at all
    calm = vf.value(f.lookahead(x, u, torch.zeros(x.shape[0], 2, dtype=torch.float64)).float(), 1.0)
    assert bool((v_corner <= calm + 1e-7).all()) and bool((v_corner < calm - 1e-4).any())
    assert x_worst.shape == x.shape
