"""scripts/lift_held_states.py: held band states are lifted towards min(J, c), never past what a
rollout showed; rounds resume; systems it cannot bound are refused."""

from __future__ import annotations

import hashlib
import importlib.util
import json
from pathlib import Path

import pytest
import torch

from hj_envs.systems import SingleIntegrator
from safety_filter.verification.rollout import RolloutConfig, rollout
from training.io import load_value_function, save_value_function
from training.value_function import random_value_function

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("lift_held_states",
                                               ROOT / "scripts" / "lift_held_states.py")
lift = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(lift)

ARGS = ["--candidates", "300", "--probes", "300", "--steps", "100", "--anchor-weight", "1",
        "--points", "256", "--rows", "128", "--band", "0.5", "--ceiling", "0.05", "--lr", "1e-3",
        "--dt", "0.01"]


@pytest.fixture
def model(tmp_path):
    """A random tube network of the 2-D single integrator in avoid mode (``V <= l``)."""
    s = SingleIntegrator(mode="avoid")
    vf = random_value_function(s, width=16, depth=1, seed=0, parameterization="tube",
                               omega_0=10.0)
    return save_value_function(vf, tmp_path / "m")


def test_lift_loss_by_hand():
    v = torch.tensor([0.0, 0.2, -0.1])
    J = torch.tensor([0.03, 0.5, 0.5])
    # targets min(J, 0.1) = 0.03, 0.1, 0.1: shortfalls 0.03, 0, 0.2
    assert lift.lift_loss(v, J, 0.1).item() == pytest.approx((0.03 + 0.0 + 0.2) / 3)


def test_cap_loss_by_hand():
    v = torch.tensor([0.3, 0.05, -0.2])
    vs = torch.tensor([0.4, -0.1, -0.3])
    # limits max(V_s, 0.02) = 0.4, 0.02, 0.02: excesses 0, 0.03, 0
    assert lift.cap_loss(v, vs, 0.02).item() == pytest.approx(0.03 / 3)


def test_the_cap_pulls_band_states_back_towards_the_ceiling(model, tmp_path):
    """With ``--cap-weight 0`` the lift carries band states past ``c``; the cap pulls them back."""
    excess = {}
    for w in ("0", "30"):
        out = tmp_path / f"cap-{w}"
        assert lift.main([str(model), "--out", str(out), "--rounds", "1", *ARGS,
                          "--cap-weight", w]) == 0
        pool = torch.load(out / "pool.pt")
        v1 = load_value_function(out).value(pool["cap_x"], torch.ones(pool["cap_x"].shape[0]))
        excess[w] = lift.cap_loss(v1.detach(), pool["cap_v"], 0.05).item()
    assert excess["30"] < 0.5 * excess["0"]


def test_draw_stays_in_the_band(model):
    vf = load_value_function(model)
    x, v_drawn = lift.draw(vf, 500, -0.5, 0.0, torch.Generator().manual_seed(1))
    v = vf.value(x, torch.full((500,), 1.0)).detach()
    assert x.shape == (500, 2) and bool(((v > -0.5) & (v <= 0.0)).all())
    assert torch.allclose(v_drawn, v, atol=1e-6)
    with pytest.raises(RuntimeError, match="only"):
        lift.draw(vf, 10, 5.0, 6.0, torch.Generator().manual_seed(1))


def test_a_round_lifts_only_held_states_and_resumes(model, tmp_path):
    out = tmp_path / "lift"
    assert lift.main([str(model), "--out", str(out), "--rounds", "1", *ARGS]) == 0
    rec = json.loads((out / "lift.json").read_text())["rounds"]
    assert len(rec) == 1 and rec[0]["held"] + rec[0]["band_failed"] == rec[0]["band"] == 300
    assert rec[0]["held"] > 0
    pool = torch.load(out / "pool.pt")
    v0, v1 = load_value_function(model), load_value_function(out / "rounds" / "round-001")
    # every lifted row is sound: its rollout under the round's starting network was held
    again = rollout(v0, pool["held_x"], RolloutConfig(dt=0.01), full=True).cost
    assert torch.allclose(again, pool["held_J"]) and bool((pool["held_J"] > 0).all())
    T = torch.ones(pool["held_x"].shape[0])
    before = lift.lift_loss(v0.value(pool["held_x"], T).detach(), pool["held_J"], 0.05)
    after = lift.lift_loss(v1.value(pool["held_x"], T).detach(), pool["held_J"], 0.05)
    assert after < 0.5 * before
    sha = hashlib.sha256((out / "rounds" / "round-001" / "model.safetensors").read_bytes())
    assert lift.main([str(model), "--out", str(out), "--rounds", "2", *ARGS]) == 0
    rec = json.loads((out / "lift.json").read_text())["rounds"]
    assert [r["round"] for r in rec] == [0, 1]  # round 0 was not redone
    assert hashlib.sha256((out / "rounds" / "round-001" / "model.safetensors")
                          .read_bytes()).digest() == sha.digest()
    assert load_value_function(out).weights_bytes() == load_value_function(
        out / "rounds" / "round-002").weights_bytes()


def test_reach_and_disturbance_systems_are_refused(tmp_path):
    from hj_envs.systems import make_system

    for name, s in (("reach", SingleIntegrator()), ("wind", make_system("dubins3d-avoid-wind"))):
        m = save_value_function(random_value_function(s, width=8, depth=1, seed=0), tmp_path / name)
        with pytest.raises(SystemExit):
            lift.main([str(m), "--out", str(tmp_path / f"o-{name}"), *ARGS])
