"""Properties every registered system must have (acceptance 3 of the foundation issue)."""

import itertools
import math

import numpy as np
import pytest
import torch

import hj_envs
from hj_envs.integrators import step_tensor
from hj_envs.sets import Ball, Box

SYSTEM_NAMES = ["dubins3d-avoid", "dubins3d-reach", "multi-vehicle-collision", "rocket-landing",
                "single-integrator", "cartpole", "quadrotor2d"]


def dense_controls(control_set, per_dim: int) -> torch.Tensor:
    """A dense sample of the control set, [K, m] (grid including vertices; on the circle for balls)."""
    if isinstance(control_set, Box):
        axes = [np.linspace(lo, hi, per_dim) for lo, hi in zip(control_set.low, control_set.high)]
        pts = np.array(list(itertools.product(*axes)))
    else:
        assert isinstance(control_set, Ball) and control_set.dim == 2
        a = np.linspace(0, 2 * math.pi, 20000, endpoint=False)
        pts = np.asarray(control_set.center) + control_set.radius * np.stack([np.cos(a), np.sin(a)], 1)
    return torch.tensor(pts, dtype=torch.float64)


def random_batch(system, b=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = system.sample_domain(b, generator=g, dtype=torch.float64)
    p = torch.randn(b, system.state_dim, generator=g, dtype=torch.float64)
    return x, p


@pytest.mark.parametrize("name", SYSTEM_NAMES)
def test_hamiltonian_is_extremum_over_dense_control_sample(name):
    system = hj_envs.make_system(name)
    x, p = random_batch(system)
    per_dim = {1: 2001, 2: 201, 3: 21}[system.control_dim]
    us = dense_controls(system.control_set, per_dim)  # [K, m]
    b, k = x.shape[0], us.shape[0]
    xs = x.repeat_interleave(k, 0)
    uu = us.repeat(b, 1)
    inner = (p.repeat_interleave(k, 0) * system.dynamics(xs, uu)).sum(-1).view(b, k)
    brute = inner.max(1).values if system.mode == "avoid" else inner.min(1).values
    h = system.hamiltonian(x, p)
    scale = brute.abs().clamp_min(1.0)
    # ball sets are sampled on a circle, whose max misses the true one by O(1/K^2)
    assert torch.all((h - brute).abs() / scale <= 1e-5), (h - brute).abs().max()


@pytest.mark.parametrize("name", SYSTEM_NAMES)
def test_optimal_control_in_set_and_attains_hamiltonian(name):
    system = hj_envs.make_system(name)
    x, p = random_batch(system, seed=1)
    u = system.optimal_control(x, p)
    assert u.shape == (x.shape[0], system.control_dim)
    assert system.control_set.contains(u, atol=1e-12).all()
    attained = (p * system.dynamics(x, u)).sum(-1)
    torch.testing.assert_close(attained, system.hamiltonian(x, p), rtol=1e-12, atol=1e-12)
    # the sign convention: avoid maximises, so no sampled control does better (reach: worse)
    other = system.control_set.extreme_point(torch.randn_like(u))
    alt = (p * system.dynamics(x, other)).sum(-1)
    assert torch.all(system.sign * (attained - alt) >= -1e-12)


@pytest.mark.parametrize("name", SYSTEM_NAMES)
def test_rk4_is_fourth_order(name):
    """On a smooth segment (fixed control), one step at dt vs ten at dt/10 differ by O(dt^5); the
    error ratio between dt and dt/2 is therefore about 2^4 = 16 for the global error."""
    system = hj_envs.make_system(name)
    g = torch.Generator().manual_seed(2)
    x0 = system.sample_domain(16, generator=g, dtype=torch.float64)
    lo, hi = system.control_low.double(), system.control_high.double()
    u = lo + (hi - lo) * torch.rand(16, system.control_dim, generator=g, dtype=torch.float64)
    u = torch.tensor(system.control_set.project(u.numpy()))
    # the rocket and the quadrotor (597 rad/s^2 of pitch authority) need a shorter segment to be
    # in RK4's asymptotic regime at 8 steps
    horizon = {"rocket-landing": 0.2, "quadrotor2d": 0.05}.get(system.name, 0.4)

    def run(n):
        x = x0.clone()
        for _ in range(n):
            x = step_tensor(system, x, u, horizon / n, "rk4")
        return x

    ref = run(640)

    def err(n):
        d = run(n) - ref
        for i in system.periodic_dims:  # compare angles modulo 2 pi
            d[:, i] = torch.remainder(d[:, i] + math.pi, 2 * math.pi) - math.pi
        return d.abs().max().item()

    e1, e2 = err(8), err(16)
    if e1 < 1e-12:  # linear dynamics (single integrator): RK4 is exact
        assert e2 < 1e-12
        return
    ratio = e1 / e2
    assert 12.0 < ratio < 20.0, (e1, e2, ratio)


@pytest.mark.parametrize("name", SYSTEM_NAMES)
def test_angles_stay_wrapped(name):
    system = hj_envs.make_system(name)
    x = system.sample_domain(256, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    u = system.control_high.double().expand(256, -1)
    for _ in range(200):
        x = step_tensor(system, x, u, 0.05, "rk4")
        for i in system.periodic_dims:
            assert torch.all(x[:, i] >= -math.pi) and torch.all(x[:, i] < math.pi)
    # the float path wraps the same way
    s = system.wrap_columns([4.0 * math.pi] * system.state_dim)
    for i in system.periodic_dims:
        assert -math.pi <= s[i] < math.pi
        assert abs(s[i]) < 1e-12


def test_wrap_edge_cases():
    system = hj_envs.make_system("dubins3d-avoid")
    for v in (math.pi, -math.pi, -1e-20, 3 * math.pi, -3 * math.pi + 1e-15):
        w = system.wrap_columns([0.0, 0.0, v])[2]
        assert -math.pi <= w < math.pi
        assert abs(math.sin(w) - math.sin(v)) < 1e-9 and abs(math.cos(w) - math.cos(v)) < 1e-9
    t = system.wrap(torch.tensor([[0.0, 0.0, math.pi], [0.0, 0.0, -math.pi]], dtype=torch.float64))
    assert torch.all(t[:, 2] == -math.pi)


def test_paper_parameters_and_targets():
    d = hj_envs.make_system("dubins3d-avoid")
    assert (d.velocity, d.omega_max, d.radius, d.horizon) == (0.6, 1.1, 0.25, 1.0)
    x = torch.tensor([[0.0, 0.25, 0.0], [0.3, 0.4, 1.0]], dtype=torch.float64)
    torch.testing.assert_close(d.target(x), torch.tensor([0.0, 0.25], dtype=torch.float64))
    mv = hj_envs.make_system("multi-vehicle-collision")
    x = torch.zeros(1, 9, dtype=torch.float64)
    x[0, :6] = torch.tensor([0.0, 0.0, 0.2, 0.0, -0.9, 0.0])
    torch.testing.assert_close(mv.target(x), torch.tensor([0.2 - 0.25], dtype=torch.float64))
    r = hj_envs.make_system("rocket-landing")
    assert r.mode == "reach" and r.gravity == 9.81 and r.torque_max == 250.0
    x = torch.tensor([[19.0, 19.0, 0, 0, 0, 0], [25.0, 5.0, 0, 0, 0, 0]], dtype=torch.float64)
    torch.testing.assert_close(r.target(x), torch.tensor([-1.0, 5.0], dtype=torch.float64))
    # rocket dynamics at theta = 0: vx' = tau1, vy' = tau2 - g, omega' = 0.3 tau1
    f = r.dynamics(x[:1], torch.tensor([[100.0, 50.0]], dtype=torch.float64))
    torch.testing.assert_close(f[0, 3:], torch.tensor([100.0, 50.0 - 9.81, 30.0], dtype=torch.float64))


def test_float_and_torch_paths_agree():
    for name in SYSTEM_NAMES:
        system = hj_envs.make_system(name)
        x, p = random_batch(system, b=8, seed=4)
        u = system.optimal_control(x, p)
        batched = system.dynamics(x, u)
        for i in range(8):
            cols = system.dynamics_columns(x[i].tolist(), u[i].tolist(), hj_envs.ops.FloatOps)
            np.testing.assert_allclose(cols, batched[i].numpy(), rtol=1e-12, atol=1e-12)


def test_bad_inputs_raise():
    d = hj_envs.make_system("dubins3d-avoid")
    with pytest.raises(ValueError, match="shape"):
        d.dynamics(torch.zeros(3), torch.zeros(1, 1))
    with pytest.raises(ValueError, match="shape"):
        d.hamiltonian(torch.zeros(2, 3), torch.zeros(2, 4))
    with pytest.raises(TypeError):
        d.target(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="unknown system"):
        hj_envs.make_system("dubins4d")
    with pytest.raises(ValueError, match="bad parameters"):
        hj_envs.make_system("dubins3d-avoid", speed=1.0)
    with pytest.raises(ValueError, match="mode"):
        hj_envs.make_system("dubins3d-avoid", mode="evade")
    with pytest.raises(ValueError):
        Box([1.0], [0.0])


def test_spec_round_trip():
    for name in SYSTEM_NAMES:
        s = hj_envs.make_system(name)
        again = hj_envs.system_from_spec(s.spec())
        assert again.same_as(s) and type(again) is type(s)
    assert not hj_envs.make_system("dubins3d-avoid").same_as(hj_envs.make_system("dubins3d-reach"))


def test_ball_extreme_point_zero_direction_has_finite_gradient():
    for dtype in (torch.float32, torch.float64):
        ball = Ball([0.0, 0.0], 1.0)
        d = torch.zeros(2, 2, dtype=dtype, requires_grad=True)
        u = ball.extreme_point(d)
        assert torch.all(u == 0)
        u.sum().backward()
        assert torch.isfinite(d.grad).all()
        e = torch.tensor([[3.0, 4.0]], dtype=dtype)
        torch.testing.assert_close(ball.extreme_point(e), torch.tensor([[0.6, 0.8]], dtype=dtype))


@pytest.mark.parametrize("name", SYSTEM_NAMES)
def test_target_gradient_matches_central_differences(name):
    system = hj_envs.make_system(name)
    x, _ = random_batch(system, b=200, seed=4)
    lx, gl = system.target_and_gradient(x)
    torch.testing.assert_close(lx, system.target(x))
    h = 1e-6
    for i in range(system.state_dim):
        e = torch.zeros_like(x)
        e[:, i] = h
        fd = (system.target(x + e) - system.target(x - e)) / (2 * h)
        torch.testing.assert_close(gl[:, i], fd, atol=1e-6, rtol=1e-6)
