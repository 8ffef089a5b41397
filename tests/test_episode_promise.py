"""The filter's episode-long record (safety_filter.evaluation.promise): what backs it, its evidence
against a direct run of the same episodes, its place in the signed band file, and its replay."""

import copy
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import hj_envs  # noqa: F401  (registers the env ids)
from safety_filter import VectorSafetyFilterWrapper
from safety_filter.evaluation.promise import (
    PROMISE_COUNTS,
    audit_episode_promise,
    episode_backing,
    episode_promise,
)
from safety_filter.integrations.starts import sample_certified_starts
from safety_filter.integrations.vector import run_first_episodes
from safety_filter.trust.registry import verified_names
from safety_filter.trust.shipped import load_verified
from safety_filter.verification.band import shipped_band

REACH = ("dubins3d-reach", "hj_envs/Dubins3DReach-v0")


@pytest.fixture(scope="module")
def reach_record():
    vf, cert = load_verified(REACH[0])
    return vf, cert, episode_promise(vf, cert, REACH[1], episodes=96, seed=3)


def _filtered(env_id, n, vf, cert, **kw):
    venv = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point")
    return VectorSafetyFilterWrapper(venv, vf, cert, **kw)


def test_backing_follows_the_filter_settings():
    vf, cert = load_verified("multi-vehicle-collision")
    env_id = "hj_envs/MultiVehicleCollision-v0"
    assert episode_backing(_filtered(env_id, 1, vf, cert).filter, 5.0) == "plan-checks"
    assert episode_backing(_filtered(env_id, 1, vf, cert, plan_check=0).filter, 5.0) == \
        "one-horizon"
    vf, cert = load_verified("dubins3d-avoid-wind")  # a disturbance input: no plan checks
    f = _filtered("hj_envs/Dubins3DAvoidWind-v0", 1, vf, cert).filter
    assert f.plan_check == 0 and episode_backing(f, 6.0) == "one-horizon"
    vf, cert = load_verified(REACH[0])
    f = _filtered(REACH[1], 1, vf, cert).filter
    assert episode_backing(f, 1.0) == "horizon"  # the episode is the certificate's horizon
    assert episode_backing(f, 1.5) == "one-horizon"  # a longer episode is not covered


def test_evidence_counts_are_those_of_a_direct_run(reach_record):
    vf, cert, rec = reach_record
    assert rec["backing"] == "horizon" and rec["episode_steps"] == 50
    assert rec["horizons"] == pytest.approx(1.0)
    assert set(rec["evidence"]["agents"]) == {"zero", "random"}  # no greedy agent for reach
    starts = sample_certified_starts(vf, cert, 96, 3)
    env = _filtered(REACH[1], 96, vf, cert)
    out = run_first_episodes(env, lambda o: np.zeros((o.shape[0], 1), np.float32), 3,
                             {"state": starts})
    zero = rec["evidence"]["agents"]["zero"]
    for key in PROMISE_COUNTS:
        assert zero[key] == out[key], key
    assert zero["episodes"] == 96 and zero["row_steps"] <= 96 * 50
    assert "certificate's horizon" in rec["statement"]
    assert f"{zero['failures']}/96 failures" in rec["statement"]


def test_audit_agrees_with_its_own_record_and_names_a_changed_one(reach_record):
    vf, cert, rec = reach_record
    assert audit_episode_promise(rec, vf, cert) == []
    bad = copy.deepcopy(rec)
    bad["evidence"]["agents"]["random"]["interventions"] += 1
    diffs = audit_episode_promise(bad, vf, cert)
    assert len(diffs) == 1 and "random agent interventions" in diffs[0]
    stale = copy.deepcopy(rec)
    stale["filter"]["margin"] *= 1.01
    diffs = audit_episode_promise(stale, vf, cert, rerun=False)
    assert len(diffs) == 1 and "filter margin" in diffs[0] and "other defaults" in diffs[0]


def test_band_record_refuses_a_malformed_episode_record():
    from safety_filter.trust.bands import band_record

    _, cert = load_verified(REACH[0])
    with pytest.raises(ValueError, match="episode record lacks"):
        band_record(cert, {"filter_delta": 0.0}, {"backing": "horizon"})


@pytest.mark.parametrize("name", verified_names())
def test_shipped_band_files_carry_a_current_episode_record(name):
    """Every shipped band file records its filter's episode-long statement, made under today's
    defaults (a change of the defaults that leaves these records stale fails here)."""
    vf, cert = load_verified(name)
    rec = shipped_band(name, cert, vf)
    ep = rec.get("episode")
    assert ep is not None, f"{name}: no episode-long record in its band file"
    assert ep["filter"]["level"] == rec["band"]["filter_delta"]
    assert audit_episode_promise(ep, vf, cert, rerun=False) == []
    ev = ep["evidence"]
    assert ev["episodes"] == 4096 and "zero" in ev["agents"]
    if ep["backing"] == "plan-checks":  # the statement's exception: filter_plan_unsafe steps
        for r in ev["agents"].values():  # records made before the count: no failure at all
            assert r.get("failures_unflagged", r["failures"]) == 0
    json.dumps(ep)  # JSON-ready


def test_hjr_audit_checks_the_band_file_and_its_episode_record(tmp_path, capsys):
    from hjr.main import main
    from safety_filter.trust.registry import certificate_path
    from safety_filter.verification.band import band_path

    assert main(["audit", REACH[0], "--no-rerun"]) == 0
    out = capsys.readouterr().out
    assert "band.json: integrity intact, signature valid" in out
    assert "the default filter is built as recorded" in out
    raw = json.loads(band_path(certificate_path(REACH[0])).read_text())
    raw["episode"]["evidence"]["agents"]["zero"]["failures"] += 1  # an edited record
    edited = tmp_path / "edited.band.json"
    edited.write_text(json.dumps(raw))
    assert main(["audit", REACH[0], "--band", str(edited), "--no-rerun"]) == 2
    assert "episode" in capsys.readouterr().err


def test_a_failure_the_plan_checks_announce_is_counted_as_flagged():
    """A certified cart-pole start that no control holds past about 1.5 s (a cross-entropy search
    over 0.1 s force pieces keeps it alive 73 steps at most; the plan fails at step 77): behind
    the plan-checked filter its failure is announced by filter_plan_unsafe steps
    (``failures_unflagged`` 0); without plan checks nothing announces it (unflagged = failures).
    The centred start survives either way."""
    from training.io import load_value_function

    vf = load_value_function(Path(__file__).resolve().parents[1] / "benchmarks" / "models"
                             / "cartpole-ft")
    starts = np.array([[-1.5983952283859253, 3.920290946960449, -0.1289278268814087,
                        -0.04181098937988281], [0.0, 0.0, 0.0, 0.0]])
    got = {}
    for check in (None, 0):
        venv = gym.make_vec("hj_envs/CartPoleSafe-v0", num_envs=2,
                            vectorization_mode="vector_entry_point")
        env = VectorSafetyFilterWrapper(venv, vf, 0.037165917456150055, margin=0.7728,
                                        trust="none", plan_check=check)
        got[check] = run_first_episodes(env, lambda obs: np.zeros((2, 1), np.float32), 0,
                                        {"state": starts})
    assert got[None]["failed_rows"] == [0] and got[None]["unsafe_plans"] > 0
    assert got[None]["failures_unflagged"] == 0
    assert got[0]["failed_rows"] == [0] and got[0]["unsafe_plans"] == 0
    assert got[0]["failures_unflagged"] == 1
