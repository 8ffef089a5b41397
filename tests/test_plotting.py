"""Figures: slice geometry, and every figure renders from grid / analytic value functions."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from hj_envs.ground_truth import load_ground_truth
from hj_envs.plotting import (
    plot_brt_slices,
    plot_dubins3d_slices,
    plot_min_distance_histogram,
    plot_multivehicle_slices,
    plot_rocket_slices,
    save_figure,
    slice_grid,
)
from hj_envs.systems import Dubins3D, MultiVehicleCollision, RocketLanding
from hj_envs.value import AnalyticValueFunction
from hjr.main import main as hjr

FIXTURES = Path(__file__).parent / "fixtures"
PNG = b"\x89PNG\r\n\x1a\n"


def target_value(system):
    return AnalyticValueFunction(system, lambda x, t: system.target(x), name="l")


def test_slice_grid_layout():
    system = Dubins3D()
    X, Y, states = slice_grid(system, 0, 1, [0.0, 0.0, 0.7], resolution=5)
    assert X.shape == (5, 5) and states.shape == (25, 3)
    assert np.allclose(X[0], np.linspace(-1, 1, 5)) and np.allclose(Y[:, 0], np.linspace(-1, 1, 5))
    s = states.double().numpy().reshape(5, 5, 3)
    assert np.allclose(s[..., 0], X) and np.allclose(s[..., 1], Y) and np.allclose(s[..., 2], 0.7)
    with pytest.raises(ValueError):
        slice_grid(system, 0, 1, [0.0, 0.0])


def test_dubins_figure_from_fixtures(tmp_path):
    truth = load_ground_truth(FIXTURES / "dubins3d-avoid-gt.npz")
    fig = plot_dubins3d_slices(learned=truth, truth=truth, delta=0.05, resolution=41)
    assert len(fig.axes) == 3
    assert [a.get_title() for a in fig.axes] == ["theta = -pi/2", "theta = 0", "theta = pi/2"]
    # the learned BRT fill is yellow and present in each panel
    assert all(len(a.collections) >= 2 for a in fig.axes)
    out = save_figure(fig, tmp_path / "d.png")
    assert out.read_bytes()[:8] == PNG
    with pytest.raises(ValueError):
        plot_brt_slices(truth.system, 0, 1, 2, [0.0])


def test_nine_d_figures_from_an_analytic_value(tmp_path):
    system = MultiVehicleCollision()
    vf = target_value(system)
    fig = plot_multivehicle_slices(vf, delta=0.05, resolution=31)
    assert len(fig.axes) == 3
    save_figure(fig, tmp_path / "mv.png")
    d = {"learned safe set": np.array([0.1, 0.3, 0.5, 0.6]), "recovered": np.array([0.4, 0.5])}
    fig = plot_min_distance_histogram(distances=d, collision_radius=0.25)
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert any("25.00% collide" in s for s in labels)  # 1 of 4 at or below 0.25
    assert any("0.00% collide" in s for s in labels)
    save_figure(fig, tmp_path / "h.png")
    # sampled + rolled out: the policy of V = l keeps cars started far apart from colliding
    fig = plot_min_distance_histogram(vf, delta=0.3, n=20, seed=0, dt=0.1)
    save_figure(fig, tmp_path / "h2.png")


def test_rocket_figure_with_trajectories(tmp_path):
    system = RocketLanding()
    vf = target_value(system)
    fig = plot_rocket_slices(vf, delta=0.0, n_trajectories=2, dt=0.1, resolution=31)
    assert len(fig.axes) == 3 and [a.get_title() for a in fig.axes][1] == "vy = 0"
    assert all(len(a.lines) >= 2 for a in fig.axes)  # trajectories drawn
    out = save_figure(fig, tmp_path / "r.png")
    assert out.stat().st_size > 1000


def test_hjr_plot_cli(tmp_path, capsys):
    out = tmp_path / "fig.png"
    rc = hjr(["plot", "dubins3d", "--truth", str(FIXTURES / "dubins3d-reach-gt.npz"),
              "--learned", str(FIXTURES / "dubins3d-reach-gt.npz"), "--delta", "-0.05",
              "--resolution", "31", "--out", str(out)])
    assert rc == 0 and out.read_bytes()[:8] == PNG
    cert = tmp_path / "cert.json"
    cert.write_text('{"delta": 0.1}')
    rc = hjr(["plot", "dubins3d", "--truth", str(FIXTURES / "dubins3d-avoid-gt.npz"),
              "--certificate", str(cert), "--resolution", "21", "--out", str(out)])
    assert rc == 0
    assert hjr(["plot", "rocket", "--out", str(out)]) == 2
    assert "needs --learned" in capsys.readouterr().err
    # a verification certificate must belong to the learned model it is drawn with
    shipped = Path(__file__).parents[1] / "safety_filter" / "certificates" / "dubins3d-avoid.json"
    assert hjr(["plot", "dubins3d", "--learned", str(FIXTURES / "dubins3d-avoid-gt.npz"),
                "--certificate", str(shipped), "--resolution", "21", "--out", str(out)]) == 2
    assert "does not belong" in capsys.readouterr().err


def test_headings_are_configurable():
    truth = load_ground_truth(FIXTURES / "dubins3d-avoid-gt.npz")
    fig = plot_dubins3d_slices(truth=truth, headings=(math.pi,), resolution=21)
    assert [a.get_title() for a in fig.axes] == ["theta = pi"]


def test_trajectories_are_cut_at_landing():
    from hj_envs.plotting import _until_target

    system = RocketLanding()
    S = 5
    traj = torch.zeros(S, 2, 6, dtype=torch.float64)
    traj[:, :, 1] = torch.tensor([60.0, 40.0, 15.0, 40.0, 60.0]).unsqueeze(1)  # lands at step 2
    traj[:, 1, 1] = 100.0  # never lands
    cut = _until_target(system, traj)
    assert cut[:, 0, 1].tolist() == [60.0, 40.0, 15.0, 15.0, 15.0]
    assert torch.equal(cut[:, 1], traj[:, 1])
