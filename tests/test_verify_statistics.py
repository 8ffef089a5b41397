"""The certificates' statistical guarantee, measured: over many seeds, the fraction of certificates
whose *true* violation fraction exceeds epsilon is at most beta (both methods).

Truth: the 2-D single integrator (avoid) with its exact value shifted by ``c``: the recovered set
``{V + c > delta}`` is the square minus a disk and the truly failing states are the disk of radius
``R`` (28% of the domain, so an uncorrected set fails far above epsilon), so the violation
fraction of any certificate is an area ratio computed exactly (checked against sampling). A loose
setting (eps = beta = 0.05) makes 400 runs per method cheap. The bound allowed is the one-sided 99%
binomial quantile of 400 runs at beta. A deliberately unsound variant (a "confirming" test far too
small for the stated epsilon) is run through the same harness and must exceed it, so the test can
fail.
"""

import math

import pytest

from hj_envs.systems import SingleIntegrator, analytic_value_function
from hj_envs.value import ShiftedValueFunction
from safety_filter import RolloutConfig, verify
from safety_filter.verification.scenario import binomial_cdf

EPS, BETA, RUNS = 0.05, 0.05, 400
T, R, C = 0.5, 0.6, 0.15
# failure is entering the disk at step 0 and the optimal policy leaves it: flags exact at any dt
KW = {"rollout_config": RolloutConfig(dt=0.25), "progress": False, "shard_size": 256,
      "dt_check_samples": 0}


def _violation(delta):
    """True failing fraction of {r > R + delta - C} in the square [-1, 1]^2."""
    r = max(R + delta - C, 0.0)
    return math.pi * max(0.0, R**2 - r**2) / (4.0 - math.pi * r**2)


def _allowed(runs, beta, confidence=0.99):
    """Smallest x with P[Bin(runs, beta) >= x] <= 1 - confidence: more exceedances than x - 1
    reject 'exceedance probability <= beta' at that confidence."""
    x = 0
    while 1.0 - binomial_cdf(x - 1, runs, beta) > 1.0 - confidence:
        x += 1
    return x - 1


@pytest.fixture(scope="module")
def vf():
    system = SingleIntegrator(mode="avoid", horizon=T, radius=R)
    return ShiftedValueFunction(analytic_value_function(system), C)


def test_exact_violation_formula_against_brute_force(vf):
    import torch

    x = vf.system.sample_domain(400_000, torch.Generator().manual_seed(0))
    v = vf.value(x, T)
    assert _violation(-1.0) > 5 * EPS  # the uncorrected set fails far above epsilon
    for delta in (0.0, 0.05, 0.12):
        rec = v > delta
        brute = float((x[rec].norm(dim=-1) <= R).float().mean())
        assert brute == pytest.approx(_violation(delta), abs=2e-3)


@pytest.mark.parametrize("method,extra", [("paper", {}), ("pilot", {}), ("pilot", {"slack": 0.2})])
def test_exceedances_at_most_beta_over_400_runs(vf, method, extra):
    allowed = _allowed(RUNS, BETA)
    assert 25 <= allowed <= 35  # 20 expected at beta, plus the 99% allowance
    exceed, deltas = 0, set()
    for seed in range(RUNS):
        res = verify(vf, EPS, BETA, seed=seed, method=method, **extra, **KW)
        assert res.certified and res.confidence_bound <= BETA
        exceed += _violation(res.delta) > EPS
        deltas.add(round(res.delta, 9))
    assert exceed <= allowed, (method, extra, exceed, allowed)
    assert len(deltas) > RUNS // 2  # the runs really differ


def test_the_harness_catches_an_unsound_certificate(vf):
    """Certifying after a clean test of 8 states (pilots of 4) claims eps = 0.05 where the exact
    tail needs 99: the same count exceeds the allowance (the test above can fail; 130 of 400
    exceeded when this was written)."""
    import torch

    from safety_filter.verification.algorithm import TestContext, run_pilot
    from safety_filter.verification.executors import local_executor
    from safety_filter.verification.scenario import ConfirmPlan

    plan = ConfirmPlan(n=8, epsilon=EPS, confirm_epsilon=EPS, slack=0.0, max_between=0,
                       robust_k=0, tests=8, bound=8 * (1 - EPS) ** 8)
    exceed = 0
    for seed in range(RUNS):
        ctx = TestContext(vf, local_executor, KW["rollout_config"], seed, 256, torch.float32,
                          "cpu")
        out = run_pilot(ctx, plan, pilot_samples=4, max_pilots=50)
        assert out.converged
        exceed += _violation(out.level) > EPS
    assert exceed > _allowed(RUNS, BETA), exceed


ROBUST_K = 20


@pytest.mark.parametrize("method,extra", [("paper", {}), ("pilot", {"pilot_samples": 256})])
def test_robust_k_uses_its_discards_and_stays_sound(vf, method, extra):
    """With k = 20 discards the proposals leave about k / 2 failures above the level
    (``proposal_rank``), so the certified set keeps clearly more than at k = 0 (a median level at
    least 0.005 lower: the old rule, raise to the largest failure, ended where k = 0 ends), and
    over 400 runs its true violation still exceeds epsilon no more often than beta allows."""
    import statistics

    allowed = _allowed(RUNS, BETA)
    exceed, robust = 0, []
    for seed in range(RUNS):
        res = verify(vf, EPS, BETA, seed=seed, method=method, robust_k=ROBUST_K, **extra, **KW)
        assert res.certified and res.confidence_bound <= BETA and res.final_failures <= ROBUST_K
        exceed += _violation(res.delta) > EPS
        robust.append(res.delta)
    plain = [verify(vf, EPS, BETA, seed=seed, method=method, **extra, **KW).delta
             for seed in range(100)]
    assert exceed <= allowed, (method, exceed, allowed)
    assert statistics.median(robust) < statistics.median(plain) - 0.005


def test_the_harness_catches_discards_without_their_sample_count(vf):
    """Keeping k = 20 failures in a test sized for k = 0 (N = 160) is unsound: the same harness
    sees far more exceedances than the allowance."""
    import torch

    from safety_filter.verification.algorithm import TestContext, run_paper
    from safety_filter.verification.executors import local_executor

    exceed = 0
    for seed in range(RUNS):
        ctx = TestContext(vf, local_executor, KW["rollout_config"], seed, 256, torch.float32,
                          "cpu")
        out = run_paper(ctx, n=160, k=ROBUST_K, max_iterations=20)
        assert out.converged
        exceed += _violation(out.level) > EPS
    assert exceed > _allowed(RUNS, BETA), exceed
