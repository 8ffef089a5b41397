"""Shipped pretrained models load, verify their hashes and score well against the grid truth."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import hj_envs
import training
from training.pretrained import pretrained_names

FIXTURES = Path(__file__).parent / "fixtures"


def test_unknown_name():
    with pytest.raises(ValueError, match="unknown pretrained model 'nope'"):
        training.load_pretrained("nope")


@pytest.mark.parametrize("name", pretrained_names())
def test_pretrained_loads_and_matches_ground_truth(name):
    vf = training.load_pretrained(name)
    assert vf.system.same_as(hj_envs.make_system(name))
    if name == "single-integrator":
        from hj_envs.systems import analytic_value_function
        from training.evaluate import analytic_error

        err = analytic_error(vf, analytic_value_function(vf.system), n=10000, seed=3)
        assert err["mean"] <= 0.01 and err["max"] <= 0.05, err
        return
    fixture = FIXTURES / f"{name}-gt.npz"
    if not fixture.exists():
        pytest.skip(f"no ground-truth fixture for {name}")
    from hj_envs.ground_truth import load_ground_truth
    from hj_envs.metrics import compare_sets

    gt = load_ground_truth(fixture)
    with torch.no_grad():
        res = compare_sets(vf, gt, n_samples=50_000, seed=1)
    # the fixture is a coarse grid; the shipped models score >= 0.98 against a 101^3 grid
    assert res.iou >= 0.93
    assert res.false_safe <= 0.01


def test_evaluate_cli_scores_against_a_saved_truth(tmp_path, capsys):
    """``python -m training.evaluate MODEL --truth GRID.npz --taus``: the shipped Dubins3D avoid
    model against the test grid scores a high IoU at T, and the same at T through --taus; a grid
    of another system is refused."""
    import json
    from pathlib import Path

    from training.evaluate import main

    root = Path(__file__).resolve().parents[1]
    model = root / "training" / "pretrained" / "dubins3d-avoid.json"
    assert main([str(model), "--truth", str(root / "tests/fixtures/dubins3d-avoid-gt.npz"),
                 "--taus", "1.0", "0.5", "--samples", "20000"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["brt"]["iou"] > 0.9 and out["brt"]["tau"] == 1.0
    assert out["brt_at"][0] == out["brt"]
    assert out["brt_at"][1]["tau"] == 0.5
    assert out["brt_at"][1]["true_brt_fraction"] < out["brt"]["true_brt_fraction"]
    with pytest.raises(SystemExit):
        main([str(model), "--truth", str(root / "tests/fixtures/dubins3d-reach-gt.npz")])
