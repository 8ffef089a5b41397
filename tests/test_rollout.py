"""Rollouts under the value-induced policy: shortcuts are sound, J is the trajectory minimum."""

import pytest
import torch

from hj_envs.integrators import step_tensor
from hj_envs.systems import SingleIntegrator, analytic_value_function, make_system
from hj_envs.value import AnalyticValueFunction, ShiftedValueFunction
from safety_filter.verification.rollout import RolloutConfig, check_dt, rollout


def _brute_cost(vf, x0, dt, method, exits=False):
    """Stored-trajectory reference: per-step autograd gradient, all states to the end. With
    ``exits`` (reach, ``domain_exit="reach-fails"``), a trajectory's cost is the minimum of ``l``
    over the steps before the first one that is outside the domain's exit box and outside
    the target (found by a plain Python scan of the stored states)."""
    system = vf.system
    K = round(system.horizon / dt)
    x = x0.clone()
    xs, ls = [x], [system.target(x)]
    for k in range(K):
        xg = x.clone().requires_grad_(True)
        v = vf.value(xg, system.horizon - k * dt)
        (g,) = torch.autograd.grad(v.sum(), xg)
        u = system.optimal_control(x, g)
        x = step_tensor(system, x, u, dt, method)
        xs.append(x)
        ls.append(system.target(x))
    L = torch.stack(ls)
    if not exits:
        return L.min(0).values
    out = []
    for b in range(x0.shape[0]):
        best = float("inf")
        for k in range(K + 1):
            s = xs[k][b].tolist()
            outside = any(not (system.domain_low[i] <= s[i] <= system.domain_high[i])
                          for i in system.exit_dims)
            if outside and float(L[k, b]) > 0:
                break
            best = min(best, float(L[k, b]))
        out.append(best)
    return torch.tensor(out)


@pytest.mark.parametrize("mode", ["avoid", "reach"])
@pytest.mark.parametrize("method", ["euler", "rk4"])
def test_full_cost_matches_stored_trajectory_reference(mode, method):
    system = make_system(f"dubins3d-{mode}")
    # a smooth non-trivial value function: l(x) plus a heading-dependent term
    vf = AnalyticValueFunction(
        system, lambda x, tau: x[:, :2].norm(dim=-1) - 0.25 + 0.1 * tau * torch.sin(x[:, 2]),
        name="test_smooth")
    x0 = system.sample_domain(300, torch.Generator().manual_seed(0))
    for domain_exit in ("ignore", "reach-fails"):
        cfg = RolloutConfig(dt=0.05, integrator=method, domain_exit=domain_exit)
        res = rollout(vf, x0, cfg, full=True)
        ref = _brute_cost(vf, x0, 0.05, method, exits=domain_exit == "reach-fails" and
                          mode == "reach")
        torch.testing.assert_close(res.cost, ref, atol=1e-5, rtol=0)
        expect = ref <= 0 if mode == "avoid" else ref > 0
        assert torch.equal(res.failed, expect)
        # shortcuts give exactly the same verdicts with fewer evaluations
        fast = rollout(vf, x0, cfg)
        assert torch.equal(fast.failed, res.failed)
        assert fast.state_steps < res.state_steps == 300 * 20


def test_a_reach_rollout_that_leaves_the_domain_first_fails():
    """The plain rocket's zone ``|px| < 20, py < 20`` has no floor while the domain ends at
    py = 10: a rocket falling through the floor beside the zone and drifting under it "lands"
    only when domain exits are ignored; the env (and the default) count it as failed. The
    constrained rocket's target ``max(l, c)`` is positive under the ground, so it fails either
    way."""
    system = make_system("rocket-landing", state_constraint=False)
    vf = AnalyticValueFunction(system, lambda x, tau: system.target(x), name="target_only")
    # py = 12 falling at 150/s, px = 30 moving left at 100/s: below py = 10 long before |px| < 20
    x0 = torch.tensor([[30.0, 12.0, 0.0, -100.0, -150.0, 0.0]])
    ignore = rollout(vf, x0, RolloutConfig(domain_exit="ignore"), full=True)
    assert not bool(ignore.failed[0]) and float(ignore.cost[0]) <= 0
    for full in (True, False):
        res = rollout(vf, x0, RolloutConfig(), full=full)
        assert bool(res.failed[0])
    constrained = make_system("rocket-landing")
    cvf = AnalyticValueFunction(constrained, lambda x, tau: constrained.target(x), name="l")
    for cfg in (RolloutConfig(domain_exit="ignore"), RolloutConfig()):
        assert bool(rollout(cvf, x0, cfg, full=True).failed[0])
    from safety_filter.verification.round_evaluation import trajectory_costs

    tc = trajectory_costs(vf, x0, RolloutConfig(), record_every=50)
    assert bool(tc.failed[0]) and 0 < float(tc.J0[0]) < float("inf")
    assert torch.isfinite(tc.cost).all() and tc.cost.shape[0] < 8  # rows past the exit dropped
    legacy = RolloutConfig.from_record({"dt": 0.0025, "integrator": "euler",
                                        "batch_size": 65536, "shortcuts": True})
    assert legacy.domain_exit == "ignore"
    assert RolloutConfig.from_record(RolloutConfig().to_dict()).domain_exit == "reach-fails"
    with pytest.raises(ValueError, match="domain_exit"):
        RolloutConfig(domain_exit="clip")


@pytest.mark.parametrize("mode", ["avoid", "reach"])
def test_exact_value_function_verdicts_match_the_true_sign(mode):
    system = SingleIntegrator(mode=mode, horizon=0.5)
    vf = analytic_value_function(system)
    x0 = system.sample_domain(4000, torch.Generator().manual_seed(1))
    v = vf.value(x0, system.horizon)
    res = rollout(vf, x0, RolloutConfig(dt=0.01))
    truth = v <= 0 if mode == "avoid" else v > 0
    far = v.abs() > 0.02  # away from the boundary, integration error cannot flip the verdict
    assert torch.equal(res.failed[far], truth[far])
    assert 0 < int(truth.sum()) < 4000


def test_batch_size_and_dtype_do_not_change_verdicts():
    system = SingleIntegrator(mode="reach", horizon=0.5)
    vf = ShiftedValueFunction(analytic_value_function(system), 0.05)
    x0 = system.sample_domain(1000, torch.Generator().manual_seed(2))
    a = rollout(vf, x0, RolloutConfig(dt=0.02, batch_size=1000))
    b = rollout(vf, x0, RolloutConfig(dt=0.02, batch_size=77))
    c = rollout(vf, x0.double(), RolloutConfig(dt=0.02))
    assert torch.equal(a.failed, b.failed) and a.state_steps == b.state_steps
    v = vf.value(x0, 0.5)
    far = (v - 0.05).abs() > 1e-3
    assert torch.equal(a.failed[far], c.failed[far])


def test_dt_check_reports_flags_changed_by_halving_dt():
    system = SingleIntegrator(mode="avoid", horizon=0.5)
    vf = analytic_value_function(system)
    x0 = system.sample_domain(500, torch.Generator().manual_seed(3))
    info = check_dt(vf, x0, RolloutConfig(dt=0.05), tolerance=0.0)
    assert info["states"] == 500 and info["dt"] == 0.05 and info["half_dt"] == 0.025
    assert info["changed"] == 0 and info["passed"]
    assert info["failures_dt"] == int((vf.value(x0, 0.5) <= 0).sum())


def test_bad_rollout_settings():
    with pytest.raises(ValueError, match="dt"):
        RolloutConfig(dt=0.0)
    with pytest.raises(ValueError, match="integrator"):
        RolloutConfig(integrator="leapfrog")
    system = SingleIntegrator(mode="avoid", horizon=0.5)
    vf = analytic_value_function(system)
    with pytest.raises(ValueError, match="divide"):
        rollout(vf, torch.zeros(3, 2), RolloutConfig(dt=0.3))
    nan_vf = AnalyticValueFunction(system, lambda x, tau: x.norm(dim=-1) * torch.nan, name="nan")
    with pytest.raises(ValueError, match="non-finite"):
        rollout(nan_vf, torch.full((4, 2), 0.5), RolloutConfig(dt=0.1))


@pytest.mark.parametrize("name", ["multi-vehicle-collision", "dubins3d-reach", "rocket-landing"])
@pytest.mark.parametrize("method", ["euler", "rk4"])
def test_system_bounds_keep_verdicts_of_a_network_policy(name, method):
    """Under a (random) network policy the systems' early-exit bounds (heading-aware, ballistic)
    change no flag and save work against the rate bound alone (none for the rocket)."""
    from hj_envs.system import ControlAffineSystem
    from training import random_value_function

    system = make_system(name)
    vf = random_value_function(system, width=32, depth=2, seed=3)
    x0 = system.sample_domain(400, torch.Generator().manual_seed(5))
    cfg = RolloutConfig(dt=0.01, integrator=method)
    full = rollout(vf, x0, cfg, full=True)
    fast = rollout(vf, x0, cfg)
    assert torch.equal(fast.failed, full.failed)
    assert 0 < int(full.failed.sum()) < 400

    class RateOnly(type(system)):
        target_bounds = ControlAffineSystem.target_bounds

    slow_system = RateOnly(**system.params())
    vf_rate = random_value_function(slow_system, width=32, depth=2, seed=3)
    rate = rollout(vf_rate, x0, cfg)
    assert torch.equal(rate.failed, full.failed)
    assert fast.state_steps < 0.8 * rate.state_steps
