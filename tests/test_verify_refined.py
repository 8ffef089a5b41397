"""The refined (binned) correction recovers more volume than the uniform one, still safely."""

import pytest
import torch

from hj_envs.systems import SingleIntegrator, analytic_value_function
from hj_envs.value import ValueFunction
from safety_filter import RolloutConfig, refined_verify

T = 0.5


class _Bump(ValueFunction):
    """Exact avoid value ``||x|| - R`` plus a bump inside the target: errors in one region only."""

    def __init__(self, base):
        self.base, self.system = base, base.system

    def value(self, x, tau):
        d2 = ((x - torch.tensor([0.05, 0.0]).to(x)) ** 2).sum(-1)
        return self.base.value(x, tau) + 0.45 * torch.exp(-d2 / (2 * 0.08**2))

    def fingerprint(self):
        return {"kind": "test-bump", "sha256": "1" * 64}


@pytest.fixture(scope="module")
def refined():
    system = SingleIntegrator(mode="avoid", horizon=T)
    truth = analytic_value_function(system)
    poor = _Bump(truth)
    res = refined_verify(poor, 0.02, 1e-3, seed=0, bins=10, n_train=4000, epochs=300, target="cost",
                         volume_samples=100_000, rollout_config=RolloutConfig(dt=0.05),
                         progress=False, shard_size=400, dt_check_samples=0,
                         min_acceptance=0.01)
    return truth, poor, res


def test_refined_recovers_more_volume_than_uniform(refined):
    truth, poor, res = refined
    assert res.uniform.certified and res.uniform.delta > 0.1  # the bump forces a big shift
    assert len(res.bins) == 10
    # a bin whose corrected level set is (numerically) empty is dropped, never certified
    assert all(r.status in ("converged", "empty") for r in res.bins)
    assert sum(r.certified for r in res.bins) >= 8
    assert sum(res.bin_fractions) == pytest.approx(1.0)
    assert all(0.07 < f < 0.13 for f in res.bin_fractions)  # quantile bins: about 1/10 each
    # bins far from the bump need no correction at all
    assert min(r.delta for r in res.bins if r.certified) < 0
    assert res.refined_fraction > res.uniform_fraction
    assert res.volume_gain > 0.05
    d = res.to_dict()
    assert d["deltas"] == res.deltas and len(d["predictor_sha256"]) == 64


def test_refined_recovered_set_is_still_safe(refined):
    truth, poor, res = refined
    x = truth.system.sample_domain(100_000, torch.Generator().manual_seed(11))
    rec = res.recovered_mask(poor, x)
    assert rec.float().mean().item() == pytest.approx(res.refined_fraction, abs=0.01)
    unsafe = truth.value(x, T) <= 0
    assert float(unsafe[rec].float().mean()) <= 0.02
    assert "bins converged" in res.guarantee


def test_error_target_bins_separate_the_bump():
    """Bins of the predicted value error V - J put the bump's states in one bin."""
    system = SingleIntegrator(mode="avoid", horizon=T)
    poor = _Bump(analytic_value_function(system))
    res = refined_verify(poor, 0.02, 1e-3, seed=0, bins=10, n_train=4000, epochs=300,
                         target="error", volume_samples=100_000,
                         rollout_config=RolloutConfig(dt=0.05), progress=False, shard_size=400,
                         dt_check_samples=0, min_acceptance=0.01)
    assert res.train["target"] == "error"
    certified = [r for r in res.bins if r.certified]
    assert len(certified) >= 9
    # only the top-error bin needs the bump's large shift; the others need (almost) none
    big = [r for r in certified if r.delta > 0.1]
    assert len(big) == 1 and res.bins[-1].delta > 0.1
    assert res.volume_gain > 0.1
    x = system.sample_domain(100_000, torch.Generator().manual_seed(12))
    rec = res.recovered_mask(poor, x)
    assert float((analytic_value_function(system).value(x, T)[rec] <= 0).float().mean()) <= 0.02


def test_refined_bad_input():
    system = SingleIntegrator(mode="avoid", horizon=T)
    with pytest.raises(ValueError, match="bins"):
        refined_verify(analytic_value_function(system), 0.02, 1e-3, bins=0)
    with pytest.raises(ValueError, match="n_train"):
        refined_verify(analytic_value_function(system), 0.02, 1e-3, bins=10, n_train=50)
    with pytest.raises(ValueError, match="target"):
        refined_verify(analytic_value_function(system), 0.02, 1e-3, target="luck")


def test_validate_refined_measures_the_failure_rate_of_the_refined_set(refined):
    import copy
    import math

    from safety_filter import rollout
    from safety_filter.verification.validate import validate_refined

    truth, poor, res = refined
    cfg = RolloutConfig(dt=0.05)
    rep = validate_refined(poor, res, 20_000, seed=1, rollout_config=cfg, progress=False)
    assert rep.samples == sum(rep.bin_samples) == 20_000 and rep.failures == sum(rep.bin_failures)
    assert all(n == 0 for n, r in zip(rep.bin_samples, res.bins) if not r.certified)
    assert rep.failure_rate <= 0.02 and rep.failure_rate_upper <= 0.03
    assert rep.acceptance == pytest.approx(res.refined_fraction, abs=0.02)
    # no correction at all: the "recovered" set is the whole domain, where the poor policy fails
    # on a known fraction (brute force on independent samples)
    loose = copy.deepcopy(res)
    for r in loose.bins:  # every bin "converged" at delta = -inf
        r.delta, r.status, r.converged = -math.inf, "converged", True
    x = truth.system.sample_domain(40_000, torch.Generator().manual_seed(13))
    frac = float(rollout(poor, x, cfg).failed.float().mean())
    assert frac > 0.04
    rep2 = validate_refined(poor, loose, 20_000, seed=2, rollout_config=cfg, progress=False)
    sd = math.sqrt(frac * (1 - frac) * (1 / 20_000 + 1 / 40_000))
    assert abs(rep2.failure_rate - frac) < 4 * sd
    assert rep2.acceptance == pytest.approx(1.0)
