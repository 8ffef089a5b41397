"""``hjr verify`` on the Dubins3D ground truth, validation figures and resumable journals."""

import json
from pathlib import Path

import pytest
import torch

from hj_envs.systems import SingleIntegrator, analytic_value_function
from hjr.main import main
from safety_filter import RolloutConfig, load_certificate, validate, verify

FIX = Path(__file__).parent / "fixtures"


def test_cli_writes_a_bound_certificate(tmp_path, capsys):
    out = tmp_path / "cert.json"
    rc = main(["verify", str(FIX / "dubins3d-reach-gt.npz"), "--epsilon", "0.02", "--beta",
               "1e-3", "--dt", "0.05", "--no-progress", "--dt-check-samples", "200",
               "--shard-size", "400", "--validate", "3000", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0 and "delta_hat" in text and "With probability at least" in text
    assert "validation:" in text
    val = json.loads(out.read_text())["extra"]["validation"]
    assert val["samples"] == 3000 and val["failure_rate"] <= val["failure_rate_upper"] < 0.02
    from hj_envs.ground_truth import load_ground_truth

    cert = load_certificate(out, load_ground_truth(FIX / "dubins3d-reach-gt.npz"))
    from safety_filter import confirm_plan, exact_sample_count

    # the default method is "pilot" (a confirming test of the exact binomial N); "paper": 791
    expect = 791 if cert.method == "paper" else confirm_plan(0.02, 1e-3, 0, cert.max_iterations).n
    assert cert.certified and cert.n_samples == expect and abs(cert.delta) < 0.04
    rc = main(["verify", str(FIX / "dubins3d-reach-gt.npz"), "--epsilon", "0.02", "--beta",
               "1e-3", "--exact-n", "--robust-k", "2", "--dt", "0.05", "--no-progress",
               "--dt-check-samples", "0", "--json"])
    out_text = capsys.readouterr().out
    raw = json.loads(out_text[out_text.index("\n{") + 1:])
    assert raw["robust_k"] == 2 and raw["sample_method"] == "exact"
    m = raw["max_iterations"]
    assert raw["n_samples"] == (exact_sample_count(0.02, 1e-3, k=2, iterations=m)
                                if raw["method"] == "paper" else confirm_plan(0.02, 1e-3, 2, m).n)
    assert raw["final_failures"] <= 2 and raw["certified"]
    assert rc == 0


def test_cli_bad_input(tmp_path, capsys):
    rc = main(["verify", str(FIX / "dubins3d-avoid-gt.npz"), "--epsilon", "1.5", "--quiet"])
    assert rc == 2 and "epsilon" in capsys.readouterr().err
    rc = main(["verify", str(tmp_path / "missing.npz"), "--quiet"])
    assert rc == 2 and "no such model" in capsys.readouterr().err
    rc = main(["verify", str(FIX / "dubins3d-avoid-gt.npz"), "--n-samples", "10", "--quiet"])
    assert rc == 2 and "too small" in capsys.readouterr().err


def test_validate_exact_value_function_matches_analytic_areas():
    system = SingleIntegrator(mode="avoid", horizon=0.5)
    vf = analytic_value_function(system)
    res = validate(vf, 0.05, n_samples=20_000, seed=0, rollout_config=RolloutConfig(dt=0.05),
                   domain_samples=40_000, progress=False)
    assert res.failures == 0 and res.failure_rate == 0.0
    assert res.failure_rate_upper == pytest.approx(1 - 0.05 ** (1 / 20_000))
    area = 1 - torch.pi * 0.25**2 / 4  # fraction of the square outside the disk
    assert res.learned_fraction == pytest.approx(area, abs=0.01)
    assert res.policy_safe_fraction == pytest.approx(area, abs=0.01)
    assert res.recovered_fraction == pytest.approx(1 - torch.pi * 0.3**2 / 4, abs=0.01)
    # a level below the truth keeps unsafe states: the validation sees them
    bad = validate(vf, -0.05, n_samples=20_000, seed=0, rollout_config=RolloutConfig(dt=0.05),
                   domain_samples=0, progress=False)
    expect = torch.pi * (0.25**2 - 0.2**2) / (4 - torch.pi * 0.2**2)
    assert bad.failure_rate == pytest.approx(expect, rel=0.1)
    assert bad.failure_rate <= bad.failure_rate_upper


def test_journal_resumes_to_the_same_result(tmp_path):
    system = SingleIntegrator(mode="reach", horizon=0.5)
    vf = analytic_value_function(system)
    kw = {"rollout_config": RolloutConfig(dt=0.05), "progress": False, "shard_size": 200,
          "dt_check_samples": 0}
    j = tmp_path / "run.jsonl"
    a = verify(vf, 0.02, 1e-3, seed=3, journal=j, **kw)
    lines = j.read_text().splitlines()
    assert len(lines) == 1 + sum(-(-h["samples"] // 200) for h in a.history)
    j.write_text("\n".join(lines[:3]) + "\n")  # as if interrupted after two shards
    b = verify(vf, 0.02, 1e-3, seed=3, journal=j, **kw)
    assert b.delta == a.delta and [h["failures"] for h in b.history] == \
        [h["failures"] for h in a.history]
    with pytest.raises(ValueError, match="another run"):
        verify(vf, 0.02, 1e-3, seed=4, journal=j, **kw)


def test_cli_refined_correction(tmp_path, capsys):
    out = tmp_path / "refined.json"
    rc = main(["verify", str(FIX / "dubins3d-avoid-gt.npz"), "--epsilon", "0.05", "--beta",
               "1e-2", "--dt", "0.05", "--refined", "3", "--refined-train", "1000", "--no-progress",
               "--dt-check-samples", "0", "--validate", "2000", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0 and "bin 2:" in text and "recovered volume: uniform" in text
    assert "refined validation:" in text
    raw = json.loads(out.read_text())
    assert len(raw["deltas"]) == 3 and len(raw["bins"]) == 3
    assert raw["refined_fraction"] > 0 and raw["uniform"]["certified"]
    val = raw["validation"]
    assert val["samples"] == 2000 == sum(val["bin_samples"])
    assert val["failure_rate_upper"] <= 0.1  # eps = 0.05 per bin, with sampling slack
