"""The value policy with a nominal stabiliser (``ControlAffineSystem.policy_control``): the rule
itself, the two classics' stabilisers, and that verification rollouts and the filter's backup
apply the same rule (brute-force loops written out here)."""

from __future__ import annotations

import math

import pytest
import torch

from hj_envs.integrators import step_tensor
from hj_envs.systems import CartPole, Dubins3D, PlanarQuadrotor, system_from_spec
from hj_envs.systems.cartpole import NOMINAL_GAIN
from hj_envs.value import AnalyticValueFunction
from safety_filter.filtering.core import SafetyFilter
from safety_filter.verification.rollout import RolloutConfig, rollout


def _lqr(x: torch.Tensor) -> torch.Tensor:
    return (-(x @ torch.tensor(NOMINAL_GAIN, dtype=x.dtype))).clamp(-10.0, 10.0)[:, None]


def _cart_states(n: int, seed: int = 0) -> torch.Tensor:
    return CartPole().sample_domain(n, torch.Generator().manual_seed(seed))


def test_without_a_level_the_policy_is_the_optimal_control():
    for system in (Dubins3D(), CartPole(nominal_level=None)):
        x = system.sample_domain(64, torch.Generator().manual_seed(1))
        p = torch.randn(x.shape, generator=torch.Generator().manual_seed(2))
        v = torch.randn(64, generator=torch.Generator().manual_seed(3))
        assert torch.equal(system.policy_control(x, v, p), system.optimal_control(x, p))


def _rule(system, x, v, p):
    """The policy written out: the stabiliser where ``V > kappa`` and its value rate passes the
    gate ``<p, f(x, u_n)> >= -gamma (V - kappa)``, the optimal control elsewhere."""
    u_n = system.nominal_control(x)
    keep = v > system.nominal_level
    if system.nominal_rate is not None:
        keep &= (p * system.dynamics(x, u_n)).sum(-1) >= -system.nominal_rate * (
            v - system.nominal_level)
    return torch.where(keep[:, None], u_n, system.optimal_control(x, p)), keep


def test_the_gate_hands_fast_value_loss_to_the_optimal_control():
    system = CartPole(nominal_level=0.05, nominal_rate=20.0)
    x = _cart_states(2000, seed=8)
    p = torch.randn(x.shape, generator=torch.Generator().manual_seed(9))
    v = torch.rand(2000, generator=torch.Generator().manual_seed(10))
    u = system.policy_control(x, v, p)
    want, keep = _rule(system, x, v, p)
    assert torch.equal(u, want)
    gated = (v > 0.05) & ~keep  # above the level, but the stabiliser loses value too fast
    assert int(gated.sum()) > 100 and int(keep.sum()) > 100
    rate = (p * system.dynamics(x, system.nominal_control(x))).sum(-1)
    assert bool((rate[gated] < -20.0 * (v[gated] - 0.05)).all())
    assert torch.equal(u[gated], system.optimal_control(x[gated], p[gated]))


def test_the_level_splits_rows_between_the_stabiliser_and_the_optimal_control():
    system = CartPole(nominal_level=0.2, nominal_rate=None)
    x = _cart_states(200)
    p = torch.randn(x.shape, generator=torch.Generator().manual_seed(4))
    v = torch.linspace(-0.5, 1.0, 200)
    u = system.policy_control(x, v, p)
    above = v > 0.2
    assert 0 < int(above.sum()) < 200
    assert torch.allclose(u[above], _lqr(x[above]))
    assert torch.equal(u[~above], system.optimal_control(x[~above], p[~above]))
    assert torch.equal(u[v == 0.2], system.optimal_control(x[v == 0.2], p[v == 0.2]))  # strict >


def test_cartpole_lqr_balances_and_stays_within_the_force_bound():
    system = CartPole()
    x = _cart_states(500)
    u = system.nominal_control(x)
    assert u.shape == (500, 1) and bool(system.control_set.contains(u).all())
    # from a small tilt, the pole balances and the cart returns (no failure in 10 s; the gain
    # weighs the cart's position lightly, so the return takes seconds: time constant ~3 s)
    x = torch.tensor([[0.3, 0.0, 0.08, 0.0], [-0.5, 0.2, -0.06, 0.3]], dtype=torch.float64)
    for _ in range(4000):
        x = step_tensor(system, x, system.nominal_control(x), 0.0025, "euler")
        assert bool((system.target(x) > 0).all())
    assert float(x.abs().max()) < 0.05


def test_quadrotor_hover_stabiliser_holds_hover_and_levels_a_tilt():
    system = PlanarQuadrotor()
    hover = torch.tensor([[0.5, 1.5, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    u = system.nominal_control(hover)
    assert torch.allclose(u, torch.full((1, 2), system.mass * system.gravity / 2, dtype=u.dtype))
    x = system.sample_domain(500, torch.Generator().manual_seed(5))
    assert bool(system.control_set.contains(system.nominal_control(x)).all())
    x = torch.tensor([[-1.0, 1.2, 0.3, 0.3, -0.2, 1.0]], dtype=torch.float64)
    for _ in range(800):  # 2 s
        x = step_tensor(system, x, system.nominal_control(x), 0.0025, "euler")
        assert bool((system.target(x) > 0).all())
    assert abs(float(x[0, 2])) < 0.02 and float(x[0, 3:5].abs().max()) < 0.05


@pytest.mark.parametrize("bad", [-0.1, 1.0, math.nan])
def test_cartpole_rejects_a_bad_level(bad):
    with pytest.raises(ValueError, match="nominal_level"):
        CartPole(nominal_level=bad)
    with pytest.raises(ValueError, match="nominal_rate"):
        PlanarQuadrotor(nominal_rate=-abs(bad) if bad == bad else bad)


def test_level_is_a_recorded_parameter():
    for system in (CartPole(nominal_level=None), CartPole(nominal_level=0.1, nominal_rate=None),
                   PlanarQuadrotor(nominal_level=0.2, nominal_rate=7.0)):
        rebuilt = system_from_spec(system.spec())
        assert (rebuilt.nominal_level, rebuilt.nominal_rate) == (system.nominal_level,
                                                                 system.nominal_rate)
    assert (CartPole().nominal_level, CartPole().nominal_rate) == (0.05, 50.0)
    assert (PlanarQuadrotor().nominal_level, PlanarQuadrotor().nominal_rate) == (0.05, None)


def test_cartpole_gain_is_a_policy_parameter_with_a_legacy_value(tmp_path):
    from hj_envs.systems.cartpole import LQR_GAIN
    from training import random_value_function
    from training.io import load_value_function, save_value_function

    gain = (-1.0, -2.0, -30.0, -8.0)
    system = CartPole(nominal_gain=gain)
    x = torch.tensor([[0.1, -0.2, 0.03, 0.4]])
    expect = -(0.1 * -1.0 - 0.2 * -2.0 + 0.03 * -30.0 + 0.4 * -8.0)
    assert float(system.nominal_control(x)) == pytest.approx(expect, rel=1e-6)
    assert system_from_spec(system.spec()).nominal_gain == gain
    assert CartPole().nominal_gain == NOMINAL_GAIN != LQR_GAIN
    spec = CartPole().spec()
    spec["params"].pop("nominal_gain")  # a file from before the gain was a parameter
    assert system_from_spec(spec).nominal_gain == LQR_GAIN
    assert system.same_dynamics_as(CartPole()) and not system.same_as(CartPole())
    assert not system.same_dynamics_as(CartPole(force_max=8.0))
    with pytest.raises(ValueError, match="nominal_gain"):
        CartPole(nominal_gain=(1.0, 2.0, 3.0))
    # a network loads with another stabiliser (its values do not depend on it), not other dynamics
    vf = random_value_function(CartPole(), width=8, depth=1, seed=0)
    save_value_function(vf, tmp_path / "m")
    assert load_value_function(tmp_path / "m", system=system).system.nominal_gain == gain
    with pytest.raises(ValueError, match="checkpoint is for system"):
        load_value_function(tmp_path / "m", system=CartPole(force_max=8.0))


def _margin_value(system):
    """``V(x, tau) = l(x)``: its switching function ``G^T grad l`` is zero on the cart-pole (``l``
    has no velocity component), the degenerate case the stabiliser is for."""
    return AnalyticValueFunction(system, lambda x, tau: system.target(x), name="margin")


def test_verification_rollouts_apply_the_same_rule():
    system = CartPole()
    vf = _margin_value(system)
    x0 = _cart_states(300, seed=6).double()
    config = RolloutConfig(dt=0.01, integrator="euler", shortcuts=False)
    result = rollout(vf, x0, config, full=True)
    x, cost = x0.clone(), system.target(x0)
    for k in range(config.steps(system.horizon)):
        tau = system.horizon - k * config.dt
        v, p = vf.value_and_gradient(x, tau)
        u, _ = _rule(system, x, v, p)
        x = step_tensor(system, x, u, config.dt, "euler")
        cost = torch.minimum(cost, system.target(x))
    assert torch.allclose(result.cost, cost, atol=1e-9)
    assert torch.equal(result.failed, cost <= 0)
    # and it is not the plain optimal control's rollout
    plain = rollout(_margin_value(CartPole(nominal_level=None)), x0, config, full=True)
    assert not torch.allclose(plain.cost, result.cost)


def test_filter_backup_applies_the_stabiliser_above_the_level():
    system = CartPole()
    vf = _margin_value(system)
    f = SafetyFilter(vf, 0.0, margin=0.0, dt=0.02, plan_check=0)
    x = _cart_states(400, seed=7)
    action = f.safe_action(x, system.horizon)
    v = system.target(x)
    want, keep = _rule(system, x, v, vf.value_and_gradient(x, system.horizon)[1])
    want = (2.0 * (want.double() + 10.0) / 20.0 - 1.0).clamp(-1.0, 1.0).float()
    assert torch.allclose(action, want, atol=1e-6)
    assert bool(keep.any()) and bool((~keep).any())
    assert torch.allclose(action[keep], (_lqr(x[keep]).double() / 10.0).clamp(-1, 1).float(),
                          atol=1e-6)


def test_a_certificate_names_the_stabilised_policy():
    """The guarantee's words name the stabiliser and its gate from the recorded system (a
    certified single-integrator result, its system spec swapped for cart-poles')."""
    import dataclasses

    from hj_envs.systems import SingleIntegrator, analytic_value_function
    from hj_envs.value import ShiftedValueFunction
    from safety_filter import verify

    si = SingleIntegrator(mode="avoid", horizon=0.5, radius=0.25)
    res = verify(ShiftedValueFunction(analytic_value_function(si), 0.15), 0.05, 1e-3, seed=0,
                 rollout_config=RolloutConfig(dt=0.05), progress=False, dt_check_samples=0)
    assert res.certified
    gated = dataclasses.replace(res, system_spec=CartPole().spec()).guarantee
    assert ("under the value-induced policy with the system's nominal stabiliser where V > 0.05 "
            "while it keeps dV/dt >= -50 (V - 0.05)") in gated
    level_only = dataclasses.replace(res, system_spec=CartPole(nominal_rate=None).spec())
    assert "stabiliser where V > 0.05 (hj_envs.policy)" in level_only.guarantee
    for spec in (CartPole(nominal_level=None).spec(), si.spec()):
        assert "stabiliser" not in dataclasses.replace(res, system_spec=spec).guarantee
