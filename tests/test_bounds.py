"""Early-exit bounds: ``lower <= min_k l(x_k) <= upper`` on brute-force trajectories under many inputs."""

import math

import pytest
import torch

from hj_envs.bounds import heading_drift, min_norm_on_segment, straight_line_bounds
from hj_envs.integrators import step_tensor
from hj_envs.systems import make_system


def test_heading_drift_is_the_integral_of_the_clipped_heading_error():
    omega = 1.1
    for t in (0.0, 0.3, 1.0, 2.0 / omega, 2.5, 4.0):
        r = torch.linspace(0, t, 200001, dtype=torch.float64)
        ref = torch.trapezoid(torch.clamp(omega * r, max=2.0), r).item()
        assert heading_drift(t, omega) == pytest.approx(ref, abs=1e-8)
        tt = torch.tensor([t], dtype=torch.float64)
        assert heading_drift(tt, omega).item() == pytest.approx(ref, abs=1e-8)
    assert heading_drift(1.0, omega) == pytest.approx(0.55)


def test_min_norm_on_segment_matches_a_dense_search():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(2, 500, generator=g, dtype=torch.float64)
    w = torch.randn(2, 500, generator=g, dtype=torch.float64)
    w[:, :20] = 0.0  # standing still
    t = 0.7
    s = torch.linspace(0, t, 20001, dtype=torch.float64)[:, None]
    ref = torch.hypot(a[0] + s * w[0], a[1] + s * w[1]).min(0).values
    got = min_norm_on_segment(a[0], a[1], w[0], w[1], t)
    assert torch.all(got <= ref + 1e-12)
    torch.testing.assert_close(got, ref, atol=1e-7, rtol=0)


def _controls(kind: str, K: int, B: int, system, g: torch.Generator) -> torch.Tensor:
    """``[K, B, m]`` admissible control sequences of several shapes (vertices and interior)."""
    lo, hi = system.control_low.double(), system.control_high.double()
    m = lo.shape[0]
    if kind == "constant":
        pick = torch.randint(0, 3, (1, B, m), generator=g).double() / 2  # low, middle or high
        return (lo + pick * (hi - lo)).expand(K, B, m)
    if kind == "bang":  # random switches between vertices, held for a random number of steps
        hold = int(torch.randint(1, 8, (1,), generator=g))
        pick = torch.randint(0, 2, (K // hold + 1, B, m), generator=g).double()
        return (lo + pick * (hi - lo)).repeat_interleave(hold, 0)[:K]
    if kind == "uniform":
        return lo + torch.rand(K, B, m, generator=g, dtype=torch.float64) * (hi - lo)
    raise ValueError(kind)


def _true_min_l(system, x0, u, dt, method):
    x, best = x0, system.target(x0)
    for k in range(u.shape[0]):
        x = step_tensor(system, x, u[k], dt, method)
        best = torch.minimum(best, system.target(x))
    return best


def _steering_toward(system, x):
    """Greedy pursuit input: each car turns at full rate toward the closest thing it can hit; the
    rocket thrusts at the box vertex that accelerates it hardest toward the landing zone."""
    if system.name == "rocket-landing":
        d = torch.stack([-x[:, 0], 10.0 - x[:, 1]], -1)
        c, s = torch.cos(x[:, 2]), torch.sin(x[:, 2])
        body = torch.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)  # R^T d
        return torch.sign(body) * system.torque_max
    omega = system.omega_max
    if system.name == "dubins3d":
        want = torch.atan2(-x[:, 1], -x[:, 0])
        err = torch.remainder(want - x[:, 2] + math.pi, 2 * math.pi) - math.pi
        return (torch.sign(err) * omega).unsqueeze(-1)
    pos = x[:, :6].reshape(-1, 3, 2)
    cols = []
    for i in range(3):
        others = [j for j in range(3) if j != i]
        d = torch.stack([(pos[:, j] - pos[:, i]).norm(dim=-1) for j in others], -1)
        j = torch.tensor(others)[d.argmin(-1)]
        rel = pos[torch.arange(x.shape[0]), j] - pos[:, i]
        want = torch.atan2(rel[:, 1], rel[:, 0])
        err = torch.remainder(want - x[:, 6 + i] + math.pi, 2 * math.pi) - math.pi
        cols.append(torch.sign(err) * omega)
    return torch.stack(cols, -1)


def _true_min_l_pursuit(system, x0, K, dt, method):
    x, best = x0, system.target(x0)
    for _ in range(K):
        x = step_tensor(system, x, _steering_toward(system, x), dt, method)
        best = torch.minimum(best, system.target(x))
    return best


@pytest.mark.parametrize("name", ["dubins3d-avoid", "multi-vehicle-collision", "rocket-landing"])
@pytest.mark.parametrize("method", ["euler", "rk4"])
def test_bounds_hold_on_every_trajectory(name, method):
    # the rocket's ballistic bounds are on the plain target l; the constrained rocket keeps the
    # lower one and drops the upper (tests/test_state_constraint.py)
    system = make_system(name, **({"state_constraint": False} if name == "rocket-landing" else {}))
    g = torch.Generator().manual_seed(1)
    B = 1500
    x0 = system.sample_domain(B, g).double()
    if name == "rocket-landing":  # start near the zone, where reaching it is decided late
        x0[:, :2] = x0[:, :2] * torch.tensor([0.4, 0.4], dtype=torch.float64)
        x0[:, 1] += 10.0
        x0[:, 3:5] *= 0.3
    n_decided_low = n_decided_up = 0
    for dt, time_left in ((0.05, 1.0), (0.0025, 0.1), (0.02, 0.4), (0.1, 0.0), (0.01, 0.3)):
        K = round(time_left / dt)
        lower, upper = system.target_bounds(x0, time_left, dt)
        l0 = system.target(x0)
        assert torch.all(lower <= l0 + 1e-12) and torch.all(upper >= lower)
        runs = [_true_min_l_pursuit(system, x0, K, dt, method)]
        for kind in ("constant", "bang", "uniform"):
            u = _controls(kind, K, B, system, g)
            runs.append(_true_min_l(system, x0, u, dt, method))
        for J in runs:
            assert torch.all(lower <= J + 1e-9), float((lower - J).max())
            assert torch.all(upper >= J - 1e-9), float((J - upper).max())
        n_decided_low += int((lower > 0).sum())
        n_decided_up += int((upper < 0).sum() - (l0 <= 0).sum())
    # the bounds are not vacuous: each decides outcomes the current l alone does not
    assert n_decided_low > 0.2 * B and n_decided_up > 0


@pytest.mark.parametrize("name", ["dubins3d-avoid", "multi-vehicle-collision"])
def test_heading_bound_is_tighter_than_the_rate_bound(name):
    system = make_system(name)
    x0 = system.sample_domain(4000, torch.Generator().manual_seed(2))
    lower, _ = system.target_bounds(x0, 1.0, 0.0025)
    rate = system.target(x0) - system.target_rate_bound * 1.0
    assert torch.all(lower >= rate - 1e-6)
    assert float((lower > 0).float().mean()) > 1.5 * float((rate > 0).float().mean())


def test_straight_line_bounds_are_exact_for_a_vehicle_that_cannot_turn():
    # omega -> 0: the drift allowance vanishes and both bounds tend to the straight-line minimum
    g = torch.Generator().manual_seed(3)
    a = torch.randn(2, 300, generator=g, dtype=torch.float64)
    w = torch.randn(2, 300, generator=g, dtype=torch.float64)
    w = w / w.norm(dim=0).clamp_min(1.0)  # |w| <= drift_scale = 1
    dt, t = 0.001, 0.5
    lo, up = straight_line_bounds(a[0], a[1], w[0], w[1], drift_scale=1.0, omega=1e-9,
                                  time_left=t, dt=dt)
    s = torch.arange(0, round(t / dt) + 1, dtype=torch.float64)[:, None] * dt
    ref = torch.hypot(a[0] + s * w[0], a[1] + s * w[1]).min(0).values
    assert torch.all(lo <= ref + 1e-12) and torch.all(up >= ref - 1e-12)
    torch.testing.assert_close(lo, ref, atol=1e-4, rtol=0)  # continuous vs step-time minimum
    torch.testing.assert_close(up, ref, atol=2 * dt, rtol=0)
