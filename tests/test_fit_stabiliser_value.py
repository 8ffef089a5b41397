"""scripts/fit_stabiliser_value.py: the stabiliser's rollout value against hand-derived cases of
the quadrotor, and the fit end to end on the cart-pole's tube network."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from hj_envs.systems import make_system
from tests.scripts_loader import load_script
from training.io import load_value_function

ROOT = Path(__file__).resolve().parents[1]


def _script():
    return load_script("scripts/fit_stabiliser_value.py")


def test_rollout_value_of_hover_and_of_a_fall_onto_the_floor():
    s = make_system("quadrotor2d")
    hover = [-1.5, 1.0, 0.0, 0.0, 0.0, 0.0]  # at rest, 1 m from floor and roof: it stays
    falling = [-1.5, 0.3, 0.0, 0.0, -2.0, 0.0]  # no thrust stops 2 m/s within 0.3 m
    J = _script().stabiliser_value(s, torch.tensor([hover, falling]), 400, 0.0025)
    l0 = s.target(torch.tensor([hover, falling]))
    assert torch.equal(J[:, 0], l0)
    assert bool((J[:, 1:] <= J[:, :-1]).all())  # a running minimum
    assert J[0, -1] == pytest.approx(float(l0[0]), abs=1e-4)
    # the most upward acceleration is 2 T_max / m - g = 0.98 m/s^2, so z(t) >= 0.3 - 2t
    # + 0.49 t^2 reaches the floor no earlier than t = (2 - sqrt(4 - 4 * 0.49 * 0.3)) / 0.98
    a_up = 2 * s.thrust_max / s.mass - s.gravity
    t_hit = (2 - math.sqrt(4 - 2 * a_up * 0.3)) / a_up
    k_hit = int(t_hit / 0.0025)
    assert float(J[1, -1]) < 0 and float(J[1, k_hit - 2]) > 0


def test_fit_end_to_end_on_the_cartpole(tmp_path):
    mod = _script()
    init = ROOT / "benchmarks/models/cartpole-ft"
    out = tmp_path / "fit"
    assert mod.main([str(init), "--out", str(out), "--rollouts", "2000", "--steps", "60",
                     "--lr", "1e-3", "--level-only"]) == 0
    vf = load_value_function(out)
    assert vf.system.nominal_rate is None and vf.parameterization == "tube"
    fit = vf.metadata["fit"]
    assert fit["rollouts"] == 2000 and fit["steps"] == 60 and math.isfinite(fit["final_loss"])
    with pytest.raises(ValueError, match="needs 'tube'"):
        mod.main([str(ROOT / "training/pretrained/dubins3d-avoid.json"), "--out",
                  str(tmp_path / "x"), "--rollouts", "10", "--steps", "1"])


def test_cosine_step_size_runs_from_lr_to_lr_end():
    lr_at = _script().lr_at
    assert lr_at(0, 100, 1e-3, 1e-5) == pytest.approx(1e-3)
    assert lr_at(99, 100, 1e-3, 1e-5) == pytest.approx(1e-5)
    assert lr_at(33, 67, 1e-3, 1e-5) == pytest.approx(0.5 * (1e-3 + 1e-5))  # the midpoint
    seq = [lr_at(i, 100, 1e-3, 1e-5) for i in range(100)]
    assert all(a >= b for a, b in zip(seq, seq[1:]))
    assert lr_at(50, 100, 1e-3, None) == 1e-3


def test_a_continued_fit_keeps_the_earlier_fits_record(tmp_path):
    mod = _script()
    first, second = tmp_path / "a", tmp_path / "b"
    init = str(ROOT / "benchmarks/models/cartpole-ft")
    assert mod.main([init, "--out", str(first), "--rollouts", "500", "--steps", "5"]) == 0
    assert mod.main([str(first), "--out", str(second), "--rollouts", "400", "--steps", "4",
                     "--lr-end", "1e-6", "--seed", "2"]) == 0
    fit = load_value_function(second).metadata["fit"]
    assert fit["rollouts"] == 400 and fit["lr_end"] == 1e-6 and fit["seed"] == 2
    assert fit["continues"]["rollouts"] == 500 and "continues" not in fit["continues"]


class _UpwardGradient:
    """A stand-in adversary whose value grows with the climb rate only: ``grad = e_vz``, so the
    wind's best response pushes down (``d_z = -wind``)."""

    def value_and_gradient(self, x, tau):
        g = torch.zeros_like(x)
        g[:, 4] = 1.0
        return torch.zeros(x.shape[0]), g


def test_the_adversary_wind_pushes_the_hover_towards_the_floor():
    calm, windy = make_system("quadrotor2d"), make_system("quadrotor2d", wind=0.3)
    x0 = torch.tensor([[-1.5, 0.35, 0.0, 0.0, -0.8, 0.0]])  # sinking, 0.35 m above the floor
    mod = _script()
    J_calm = mod.stabiliser_value(calm, x0, 400, 0.0025)
    J_wind = mod.stabiliser_value(windy, x0, 400, 0.0025, adversary=_UpwardGradient())
    d = windy.optimal_disturbance(x0, _UpwardGradient().value_and_gradient(x0, 1.0)[1])
    assert float(d[0, 1]) == pytest.approx(-0.3)
    assert torch.equal(J_wind[:, 0], J_calm[:, 0])
    assert float(J_wind[0, -1]) < float(J_calm[0, -1]) - 1e-3  # the floor comes closer
    # a constant gradient gives a constant wind, so holding it changes nothing
    held = mod.stabiliser_value(windy, x0, 400, 0.0025, adversary=_UpwardGradient(), hold=400)
    assert torch.equal(held, J_wind)
    with pytest.raises(ValueError, match="hold must be"):
        mod.stabiliser_value(windy, x0, 4, 0.0025, adversary=_UpwardGradient(), hold=0)
    with pytest.raises(ValueError, match="needs an adversary"):
        mod.stabiliser_value(windy, x0, 4, 0.0025)
    with pytest.raises(ValueError, match="takes none"):
        mod.stabiliser_value(calm, x0, 4, 0.0025, adversary=_UpwardGradient())
