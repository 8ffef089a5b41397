"""The hj_reachability adapter against closed-form value functions, and the optional extra."""

import subprocess
import sys

import numpy as np
import pytest
import torch

from hj_envs.systems import Dubins3D, MultiVehicleCollision, SingleIntegrator, analytic_value_function

pytest.importorskip("hj_reachability")

from hj_envs.ground_truth import solve  # noqa: E402


def test_single_integrator_2d_reach_matches_closed_form():
    """Acceptance 2: V(x, tau) = max(||x|| - tau, 0) - R within grid error (Ball input set)."""
    system = SingleIntegrator(dim=2, mode="reach")
    exact = analytic_value_function(system)
    errors = {}
    for n in (21, 41):
        vf = solve(system, grid_points=n, times=6)
        h = 2.0 / (n - 1)
        mesh = np.meshgrid(*vf.axes(), indexing="ij")
        r = np.hypot(*mesh)
        err = np.stack([np.abs(vf.values[k] - (np.maximum(r - t, 0) - system.radius))
                        for k, t in enumerate(vf.taus)])
        assert err.max() < h, (n, err.max())        # pointwise: within one cell width
        assert err.mean() < 0.1 * h, (n, err.mean())
        errors[n] = err.mean()
        # off-grid (interpolated) against the formula at random (x, tau)
        g = torch.Generator().manual_seed(0)
        x = system.sample_domain(2000, generator=g, dtype=torch.float64)
        tau = torch.rand(2000, generator=g, dtype=torch.float64)
        assert (vf.value(x, tau) - exact.value(x, tau)).abs().mean() < 0.15 * h
    assert errors[41] < 0.75 * errors[21]  # converges with the grid


def test_single_integrator_avoid_keeps_the_target_function():
    system = SingleIntegrator(dim=2, mode="avoid")
    vf = solve(system, grid_points=31, times=3)
    mesh = np.meshgrid(*vf.axes(), indexing="ij")
    l0 = np.hypot(*mesh) - system.radius
    assert np.abs(vf.values[-1] - l0).max() < 2.0 / 30


def test_dubins3d_coarse_solve_agrees_with_fixture_and_time_convention():
    system = Dubins3D(mode="avoid")
    vf = solve(system, grid_points=25, times=3, accuracy="high")
    assert vf.values.shape == (3, 25, 25, 25)
    np.testing.assert_allclose(vf.taus, [0.0, 0.5, 1.0])
    # tau = 0 is l; the set grows with tau (tube); a car at the target boundary heading into it
    # is in the BRT, one heading away with the full horizon ahead is not
    assert np.all(np.diff(vf.values, axis=0) <= 1e-5)
    x = torch.tensor([[0.35, 0.0, np.pi], [0.35, 0.0, 0.0]], dtype=torch.float64)
    v = vf.value(x, 1.0)
    assert v[0] < 0 < v[1]
    assert vf.metadata["solver"] == "hj_reachability" and vf.metadata["accuracy"] == "high"


def test_solve_rejects_bad_requests():
    with pytest.raises(ValueError, match="state_dim <= 4"):
        solve(MultiVehicleCollision())
    with pytest.raises(ValueError, match="entries"):
        solve(Dubins3D(), grid_points=[11, 11])
    with pytest.raises(ValueError, match="times"):
        solve(Dubins3D(), grid_points=11, times=1)
    with pytest.raises(ValueError, match="accuracy"):
        solve(Dubins3D(), grid_points=11, accuracy="extreme")


def test_package_works_without_the_extra_and_says_how_to_install():
    code = (
        "import sys\n"
        "sys.modules['jax'] = None; sys.modules['hj_reachability'] = None\n"
        "import hj_envs, hj_envs.metrics, hj_envs.plotting\n"
        "from hj_envs.ground_truth import solve, load_ground_truth, GroundTruthUnavailableError\n"
        "from hjr.main import main\n"
        "assert main(['list', '--json']) == 0\n"
        "try:\n"
        "    solve(hj_envs.make_system('dubins3d-avoid'), 11)\n"
        "except GroundTruthUnavailableError as e:\n"
        "    print('MSG', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "pip install 'hj-envs[ground-truth]'" in out.stdout


def test_hjr_ground_truth_cli_writes_a_loadable_file(tmp_path, capsys):
    import json

    from hj_envs.ground_truth import load_ground_truth
    from hjr.main import main

    out = tmp_path / "si.npz"
    rc = main(["ground-truth", "single-integrator", "--param", "dim=1", "--grid", "41",
               "--times", "3", "--accuracy", "high", "--out", str(out), "--no-progress"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    vf = load_ground_truth(out, system=SingleIntegrator(dim=1))
    assert report["sha256"] == vf.sha256() and vf.shape == (41,)
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["solver"] == "hj_reachability" and meta["accuracy"] == "high"
    assert meta["solver_versions"]["hj_reachability"]
    # 1-D reach: V(x, T) = max(|x| - T, 0) - R, i.e. everything within 1.25 reaches
    assert np.all(vf.values[-1] <= -0.25 + 2.0 / 40)
    assert main(["ground-truth", "multi-vehicle-collision", "--grid", "5", "--out",
                 str(tmp_path / "x.npz")]) == 2


class _Pushed1D:
    """Factory of a 1-D user system ``x' = u + d`` with a disturbance (not in the registry)."""

    @staticmethod
    def make(mode: str, u_max: float, d_max: float):
        from hj_envs.sets import Box
        from hj_envs.system import ControlAffineSystem

        class Pushed(ControlAffineSystem):
            name = "pushed-1d"
            state_names = ("x",)
            control_names = ("u",)

            def __init__(self):
                self._setup(mode=mode, horizon=1.0, control_set=Box([-u_max], [u_max]),
                            domain=((-1.0,), (1.0,)), disturbance_set=Box([-d_max], [d_max]))

            def drift(self, s, ops):
                return [0.0]

            def control_matrix(self, s, ops):
                return [[1.0]]

            def disturbance_matrix(self, s, ops):
                return [[1.0]]

            def target_columns(self, s, ops):
                return ops.abs(s[0]) - 0.25

            def params(self):
                return {}

        return Pushed()


@pytest.mark.parametrize("mode,u_max,d_max", [("reach", 1.0, 0.5), ("avoid", 0.5, 1.0)])
def test_disturbance_opposes_the_control(mode, u_max, d_max):
    """Reach with |u| <= 1 against |d| <= 0.5, or avoid with |u| <= 0.5 against |d| <= 1: either
    way the net closing speed is 0.5, so V(x, tau) = max(|x| - 0.5 tau, 0) - 0.25."""
    system = _Pushed1D.make(mode, u_max, d_max)
    vf = solve(system, grid_points=81, times=3)
    x = vf.axes()[0]
    for k, t in enumerate(vf.taus):
        exact = np.maximum(np.abs(x) - 0.5 * t, 0) - 0.25
        assert np.abs(vf.values[k] - exact).max() < 2.0 / 80, (k, t)
