"""Algorithm 1 on value functions with known truth (acceptance 2, 3, 4, 7 and the robust variant).

Truth: the 2-D single integrator's closed-form value (reach: ``max(||x|| - T, 0) - R``; avoid:
``||x|| - R``), whose level sets are disks, so the truly unsafe fraction of a recovered set is an
area ratio computed exactly; and the Dubins3D grid ground truth (tests/fixtures).
"""

import math
from pathlib import Path

import pytest
import torch

from hj_envs.systems import SingleIntegrator, analytic_value_function, make_system
from hj_envs.value import AnalyticValueFunction, ShiftedValueFunction, ValueFunction
from safety_filter import RolloutConfig, verify

FIX = Path(__file__).parent / "fixtures"
EPS, BETA = 0.02, 1e-3  # N = 791 (paper bound)
FAST = {"rollout_config": RolloutConfig(dt=0.01), "progress": False, "shard_size": 256,
        "dt_check_samples": 300}
T, R = 0.5, 0.25


def _si(mode):
    system = SingleIntegrator(mode=mode, horizon=T, radius=R)
    return system, analytic_value_function(system)


def _unsafe_fraction_reach(c, delta):
    """Recovered reach set {V + c < delta} = {r < T + R + delta - c}; truly unreachable: r > T+R."""
    r_rec = T + R + delta - c
    assert r_rec <= 1.0  # the disk lies inside the domain square
    r_true = T + R
    return max(0.0, r_rec**2 - r_true**2) / r_rec**2


def _unsafe_fraction_avoid(c, delta):
    """Recovered safe set {V + c > delta} = {r > R + delta - c}; truly unsafe: r <= R."""
    r_rec = max(R + delta - c, 0.0)
    bad = math.pi * max(0.0, R**2 - r_rec**2)
    return bad / (4.0 - math.pi * r_rec**2)


@pytest.mark.parametrize("method", ["paper", "pilot"])
@pytest.mark.parametrize("c", [0.0, 0.15, -0.1])
def test_exact_and_shifted_analytic_avoid(c, method):
    from safety_filter.verification.scenario import confirm_plan

    _, vf = _si("avoid")
    res = verify(ShiftedValueFunction(vf, c) if c else vf, EPS, BETA, seed=0, method=method,
                 **FAST)
    assert res.certified and res.status == "converged" and res.method == method
    assert res.n_samples == (791 if method == "paper" else confirm_plan(EPS, BETA, 0, 8).n)
    # failing states are exactly {V_true <= 0} = {V <= c}: delta_hat sits just below c
    assert c - 0.02 <= res.delta <= c + 1e-6


@pytest.mark.parametrize("method", ["paper", "pilot"])
@pytest.mark.parametrize("c", [0.0, 0.1, -0.1])
def test_exact_and_shifted_analytic_reach(c, method):
    _, vf = _si("reach")
    res = verify(ShiftedValueFunction(vf, c) if c else vf, EPS, BETA, seed=0, method=method,
                 **FAST)
    assert res.certified
    # failing states are {V_true > 0} = {V > c} (up to dt error): delta_hat just above c
    assert c - 0.01 <= res.delta <= c + 0.02


@pytest.mark.parametrize("mode", ["avoid", "reach"])
def test_dubins3d_ground_truth_exact_and_shifted(mode):
    from hj_envs.ground_truth import load_ground_truth

    gt = load_ground_truth(FIX / f"dubins3d-{mode}-gt.npz")
    cfg = dict(FAST, rollout_config=RolloutConfig(dt=0.05), dt_check_samples=0)
    for c in (0.0, 0.1):
        res = verify(ShiftedValueFunction(gt, c) if c else gt, EPS, BETA, seed=1, **cfg)
        assert res.certified
        # within grid (spacing 0.04) and integration (dt = 0.05) error of c
        assert abs(res.delta - c) < 0.04, (mode, c, res.delta)


@pytest.mark.parametrize("method", ["paper", "pilot"])
@pytest.mark.parametrize("mode,c", [("avoid", 0.15), ("reach", -0.1)])
def test_truly_unsafe_fraction_at_most_epsilon_over_20_seeds(mode, c, method):
    _, vf = _si(mode)
    shifted = ShiftedValueFunction(vf, c)  # wrongly safe (avoid) / wrongly reachable (reach)
    frac = _unsafe_fraction_avoid if mode == "avoid" else _unsafe_fraction_reach
    uncorrected = frac(c, 0.0)
    assert uncorrected > 2 * EPS  # the learned set itself is badly wrong
    fractions = []
    # one shard per test (paper N = 791, pilot confirm N = 445, both <= 1024): the same algorithm
    # and statistics with a quarter of the batched rollout steps of 256-state shards (the shards'
    # aggregation is pinned by the exact tests above, which keep FAST's 256)
    for seed in range(20):
        res = verify(shifted, EPS, BETA, seed=seed, method=method,
                     **dict(FAST, dt_check_samples=0, shard_size=1024))
        assert res.certified
        fractions.append(frac(c, res.delta))
    assert max(fractions) <= EPS, fractions
    assert len({round(f, 12) for f in fractions}) > 1  # the seeds really differ


def test_dubins3d_truly_unsafe_fraction_over_seeds():
    from hj_envs.ground_truth import load_ground_truth

    gt = load_ground_truth(FIX / "dubins3d-avoid-gt.npz")
    vf = ShiftedValueFunction(gt, 0.1)
    x = gt.system.sample_domain(100_000, torch.Generator().manual_seed(99))
    v_true = gt.value(x, 1.0)
    cfg = dict(FAST, rollout_config=RolloutConfig(dt=0.05), dt_check_samples=0)
    for seed in range(4):
        res = verify(vf, EPS, BETA, seed=seed, **cfg)
        rec = v_true + 0.1 > res.delta
        assert float((v_true[rec] <= 0).float().mean()) <= EPS


class _Bump(ValueFunction):
    """``V_true + h exp(-||p - c||^2 / (2 s^2))`` on the position: wrongly safe near ``c``."""

    def __init__(self, base, center, height, width):
        self.base, self.system = base, base.system
        self.center, self.height, self.width = torch.tensor(center), height, width

    def bump(self, x):
        d2 = ((x[:, :2] - self.center.to(x)) ** 2).sum(-1)
        return self.height * torch.exp(-d2 / (2 * self.width**2))

    def value(self, x, tau):
        return self.base.value(x, tau) + self.bump(x)

    def fingerprint(self):
        return {"kind": "test-bump", "sha256": "0" * 64}


@pytest.mark.parametrize("which", ["analytic", "dubins3d"])
def test_poor_value_function_gets_positive_delta_excluding_wrongly_safe(which):
    if which == "analytic":
        _, truth = _si("avoid")
        tau, cfg = T, FAST
    else:
        from hj_envs.ground_truth import load_ground_truth

        truth = load_ground_truth(FIX / "dubins3d-avoid-gt.npz")
        tau, cfg = 1.0, dict(FAST, rollout_config=RolloutConfig(dt=0.05))
    poor = _Bump(truth, (0.05, 0.0), 0.45, 0.08)
    x = truth.system.sample_domain(200_000, torch.Generator().manual_seed(5))
    v_true, v_poor = truth.value(x, tau), poor.value(x, tau)
    wrongly_safe = (v_true <= 0) & (v_poor > 0)
    assert int(wrongly_safe.sum()) > 1000  # the bump does call unsafe states safe
    res = verify(poor, EPS, BETA, seed=0, **cfg)
    assert res.certified and res.delta > 0.05
    recovered = v_poor > res.delta
    # the recovered set keeps (almost) none of the wrongly-safe states
    assert float(recovered[wrongly_safe].float().mean()) < 0.05
    assert float((v_true[recovered] <= 0).float().mean()) <= EPS


def test_non_convergence_is_never_a_guarantee_and_has_a_fallback():
    _, vf = _si("avoid")
    res = verify(ShiftedValueFunction(vf, 0.2), EPS, BETA, seed=0, max_iterations=1,
                 method="paper", **FAST)
    assert not res.converged and not res.certified and res.status == "not_converged"
    assert res.guarantee.startswith("NOT CONVERGED")
    x = vf.system.sample_domain(100, torch.Generator().manual_seed(0))
    assert not res.recovered_mask(vf, x).any()
    fb = res.fallback
    assert fb["failures"] == res.history[0]["failures"] > 0 and fb["level"] == -math.inf
    assert EPS < fb["epsilon"] < 1  # a weaker, but certified, level for the tested set
    cert = res.to_dict()
    assert cert["certified"] is False


def test_robust_k_accepts_k_failures_and_states_its_tail():
    _, vf = _si("reach")
    res = verify(ShiftedValueFunction(vf, -0.1), EPS, BETA, seed=4, robust_k=3, method="paper",
                 **FAST)
    from safety_filter.verification.scenario import binomial_cdf, exact_sample_count

    assert res.sample_method == "exact" and res.robust_k == 3
    assert res.n_samples == exact_sample_count(EPS, BETA, k=3, iterations=20)
    assert res.certified and res.final_failures <= 3
    assert res.confidence_bound == pytest.approx(20 * binomial_cdf(3, res.n_samples, EPS))
    assert res.confidence_bound <= BETA
    assert "at most k=3" in res.guarantee
    assert _unsafe_fraction_reach(-0.1, res.delta) <= EPS


def test_exact_n_uses_the_binomial_count():
    _, vf = _si("avoid")
    res = verify(vf, EPS, BETA, seed=0, exact_n=True, method="paper", **FAST)
    assert res.sample_method == "exact"
    n = res.n_samples  # smallest N with M (1 - eps)^N <= beta, union over M = 20 iterations
    assert n == 491 and 20 * (1 - EPS) ** n <= BETA < 20 * (1 - EPS) ** (n - 1)


def test_same_seed_same_result_other_seed_other_samples():
    _, vf = _si("reach")
    shifted = ShiftedValueFunction(vf, -0.1)
    a = verify(shifted, EPS, BETA, seed=7, **FAST)
    b = verify(shifted, EPS, BETA, seed=7, **FAST)
    c = verify(shifted, EPS, BETA, seed=8, **FAST)
    assert a.delta == b.delta and [h["failures"] for h in a.history] == \
        [h["failures"] for h in b.history]
    assert a.delta != c.delta


def test_bad_inputs_give_clear_errors():
    system, vf = _si("avoid")
    with pytest.raises(ValueError, match="epsilon"):
        verify(vf, 0.0, BETA, **FAST)
    with pytest.raises(ValueError, match="beta"):
        verify(vf, EPS, 1.0, **FAST)
    with pytest.raises(ValueError, match="too small"):
        verify(vf, EPS, BETA, n_samples=100, method="paper", **FAST)
    with pytest.raises(ValueError, match="too small"):
        verify(vf, EPS, BETA, n_samples=100, **FAST)
    with pytest.raises(ValueError, match="method"):
        verify(vf, EPS, BETA, method="fast", **FAST)
    with pytest.raises(ValueError, match="system"):
        verify(vf, EPS, BETA, system=make_system("dubins3d-avoid"), **FAST)
    with pytest.raises(ValueError, match="system"):
        verify(vf, EPS, BETA, system=SingleIntegrator(mode="avoid", horizon=0.5, radius=0.3),
               **FAST)
    nan_vf = AnalyticValueFunction(system, lambda x, tau: torch.where(
        x[:, 0] > 0.9, torch.nan, x.norm(dim=-1) - R), name="nan_corner")
    with pytest.raises(ValueError, match="NaN"):
        verify(nan_vf, EPS, BETA, **FAST)
    with pytest.raises(TypeError, match="value"):
        verify(object(), EPS, BETA, **FAST)
    with pytest.raises(ValueError, match="max_iterations"):
        verify(vf, EPS, BETA, max_iterations=0, **FAST)
    with pytest.raises(ValueError, match="divide"):
        verify(vf, EPS, BETA, **dict(FAST, rollout_config=RolloutConfig(dt=0.3)))


def test_failed_dt_check_is_recorded_and_flagged():
    from hj_envs.ground_truth import load_ground_truth

    gt = load_ground_truth(FIX / "dubins3d-avoid-gt.npz")
    with pytest.warns(UserWarning, match="dt check failed"):
        res = verify(gt, EPS, BETA, seed=0, rollout_config=RolloutConfig(dt=1.0),
                     progress=False, shard_size=400, dt_check_samples=2000, dt_tolerance=0.0)
    d = res.dt_check
    assert d["dt"] == 1.0 and d["half_dt"] == 0.5 and d["changed"] > 0 and not d["passed"]
    assert "WARNING: the dt check failed" in res.guarantee
    assert res.to_dict()["dt_check"]["passed"] is False


def test_proposal_rank_leaves_half_the_discards_for_the_final_test():
    from safety_filter.verification.algorithm import proposal_rank

    assert proposal_rank(0, 10_000, 500) == 0  # k = 0: the published rule, the largest failure
    assert proposal_rank(100, 213_280, 213_280) == 50  # a full test: k / 2
    assert proposal_rank(100, 13_330, 213_280) == 3  # a pilot of N / 16: 3.125 failures
    assert proposal_rank(5, 64, 272) == 0  # too small a pilot to resolve k / 2
    with pytest.raises(ValueError):
        proposal_rank(1, 10, 0)
