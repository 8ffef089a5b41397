"""The pilot-and-confirm method: its mechanics (pilots only propose, confirming tests on fresh
samples, monotone levels, a failing confirmation continues), its scenario solution and volume
statement, the exact plan sizes, and the journal; certificates record the method."""

import math

import pytest

from hj_envs.systems import SingleIntegrator, analytic_value_function
from hj_envs.value import ShiftedValueFunction
from safety_filter import RolloutConfig, load_certificate, verify
from safety_filter.verification.scenario import binomial_cdf, confirm_plan

EPS, BETA = 0.02, 1e-3
FAST = {"rollout_config": RolloutConfig(dt=0.05), "progress": False, "shard_size": 128,
        "dt_check_samples": 0}


def _vf(mode="avoid", c=0.15, radius=0.25):
    system = SingleIntegrator(mode=mode, horizon=0.5, radius=radius)
    return ShiftedValueFunction(analytic_value_function(system), c)


def test_confirm_plan_is_exact_and_minimal():
    p = confirm_plan(1e-3, 1e-16, 0, 8)
    assert p.confirm_epsilon == pytest.approx(1e-3 * 0.99)
    first = 8 * (1 - p.confirm_epsilon) ** p.n
    assert first <= 0.9e-16 < 8 * (1 - p.confirm_epsilon) ** (p.n - 1)  # smallest such N
    second = 8 * binomial_cdf(p.max_between - 1, p.n, 0.01)
    assert p.bound == pytest.approx(first + second) and p.bound <= 1e-16
    assert first + 8 * binomial_cdf(p.max_between, p.n, 0.01) > 1e-16  # c_max is the largest
    assert p.n < 0.53 * 75683 and p.max_between > 100
    # eps_c / (1 - eta) is exactly the requested epsilon
    assert p.confirm_epsilon / (1 - p.slack) == pytest.approx(1e-3)
    # too few samples for a volume statement: the plain zero-failure confirmation at epsilon
    q = confirm_plan(0.05, 0.05, 0, 5)
    assert q.slack == 0 and q.max_between == 0 and q.n == math.ceil(math.log(0.01) / math.log(0.95))


@pytest.mark.parametrize("mode,c", [("avoid", 0.15), ("reach", -0.1)])
def test_levels_monotone_confirm_fresh_and_last_test_certifies(mode, c):
    res = verify(_vf(mode, c), EPS, BETA, seed=3, **FAST)
    assert res.certified and res.method == "pilot"
    kinds = [h["test"] for h in res.history]
    assert kinds[-1] == "confirm" and "pilot" in kinds
    levels = [h["level"] for h in res.history]
    sign = 1 if mode == "avoid" else -1
    assert all(sign * (b - a) >= 0 for a, b in zip(levels, levels[1:]))
    last = res.history[-1]
    assert last["samples"] == res.n_samples == confirm_plan(EPS, BETA, 0, 8).n
    assert res.confirm["accepted"] and res.confirm["level"] == last["level"]
    assert res.confidence_bound <= BETA and "method 'pilot'" in res.guarantee
    assert "not evidence" in res.guarantee and "M=8 confirming tests" in res.guarantee
    # pilots are smaller than the confirmation (they are never its evidence)
    assert all(h["samples"] < res.n_samples for h in res.history if h["test"] != "confirm")


def test_every_test_draws_its_own_seeds():
    from safety_filter.verification.algorithm import PILOT_KEY
    from safety_filter.verification.shards import shard_tasks

    seeds = set()
    for i in range(6):
        for t in shard_tasks(1000, 128, i, 0.0, 7, __import__("torch").float32, "cpu",
                             key=(PILOT_KEY, i)):
            seeds.add(t.seed)
        for t in shard_tasks(1000, 128, i, 0.0, 7, __import__("torch").float32, "cpu"):
            seeds.add(t.seed)  # the paper method's keys
    assert len(seeds) == 6 * 8 * 2


def test_a_failing_confirmation_raises_the_level_and_continues():
    # tiny pilots, no slack and no focus: the first confirmation meets failures
    res = verify(_vf(), EPS, BETA, seed=0, pilot_samples=4, slack=0.0, focus=0.0, **FAST)
    confirms = [h for h in res.history if h["test"] == "confirm"]
    assert len(confirms) >= 2 and not confirms[0]["accepted"] and confirms[-1]["accepted"]
    assert confirms[0]["failures"] > 0 and confirms[0]["next_delta"] > confirms[0]["level"]
    after = res.history[res.history.index(confirms[0]) + 1]
    assert after["level"] == confirms[0]["next_delta"] and after["test"] == "pilot"
    assert res.certified and res.confirm["confirms"] == len(confirms)
    # true violation of the recovered set (disk of radius R fails): within epsilon
    r = 0.25 + res.delta - 0.15
    assert math.pi * max(0.0, 0.25**2 - r**2) / (4 - math.pi * r**2) <= EPS


def test_scenario_solution_and_volume_statement():
    # slack 0.2: the confirmation may meet failures and certify its largest failing value
    found = None
    for seed in range(30):
        res = verify(_vf(radius=0.6), 0.05, 0.05, seed=seed, slack=0.2, focus=0.0,
                     pilot_samples=8, **FAST)
        c = res.confirm
        if res.certified and c["failures"] > 0:
            found = res
            break
    assert found is not None
    c = found.confirm
    assert found.delta == c["scenario_level"] > c["level"]
    assert 0 < c["between"] <= c["max_between"] and c["max_between"] > 0
    assert "scenario solution" in found.guarantee and "eta=0.2" in found.guarantee


def test_focused_pilots_sample_the_band_above_the_level():
    res = verify(_vf(), 1e-3, 1e-6, seed=0, **dict(FAST, shard_size=4096))
    focus = [h for h in res.history if h["test"] == "focus"]
    assert focus and all(h["width"] > 0 for h in focus)
    # a band of about 0.5% of the level set: its acceptance is about 0.005 * 0.95
    assert all(0.002 < h["acceptance_rate"] < 0.01 for h in focus)
    assert focus[-1]["failures"] == 0 and res.certified


def test_pilot_journal_resumes_to_the_same_result(tmp_path):
    vf = _vf("reach", -0.1)
    j = tmp_path / "j.jsonl"
    a = verify(vf, EPS, BETA, seed=5, journal=str(j), **FAST)
    lines = j.read_text().splitlines()
    assert '"method": "pilot"' in lines[0]
    j.write_text("\n".join(lines[: len(lines) // 2]) + "\n")  # interrupted
    b = verify(vf, EPS, BETA, seed=5, journal=str(j), **FAST)
    assert a.delta == b.delta and [h["failures"] for h in a.history] == \
        [h["failures"] for h in b.history]
    with pytest.raises(ValueError, match="another run"):
        verify(vf, EPS, BETA, seed=5, journal=str(j), method="paper", **FAST)


def test_certificate_records_method_and_old_certificates_read_as_paper(tmp_path):
    from safety_filter.trust.shipped import certificate_path

    res = verify(_vf(), EPS, BETA, seed=1, **FAST)
    res.to_json(tmp_path / "c.json")
    back = load_certificate(tmp_path / "c.json")
    assert back.method == "pilot" and back.confirm == res.confirm and back.guarantee == \
        res.guarantee
    old = load_certificate(certificate_path("dubins3d-avoid"))  # issued before the field
    assert old.method == "paper" and old.confirm is None and old.band is None
    assert "method 'paper'" in old.guarantee


def test_method_arguments_repeat_the_run():
    from safety_filter.verification.verify import method_arguments

    vf = _vf("reach", -0.1)
    a = verify(vf, EPS, BETA, seed=9, pilot_samples=40, slack=0.2, focus=0.02, **FAST)
    kw = method_arguments(a.to_dict())
    assert kw == {"method": "pilot", "pilot_samples": 40, "max_pilots": 50,
                  "slack": a.confirm["slack"], "focus": 0.02}
    b = verify(vf, EPS, BETA, seed=9, **kw, **FAST)
    assert b.delta == a.delta and len(b.history) == len(a.history)
    assert method_arguments({"delta": 0.1}) == {"method": "paper"}
