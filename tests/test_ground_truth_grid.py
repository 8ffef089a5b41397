"""GridValueFunction: interpolation, gradients, periodic wrap, clamping, files (no jax needed)."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from hj_envs.ground_truth import GridValueFunction, load_ground_truth
from hj_envs.systems import Dubins3D, SingleIntegrator

FIXTURES = Path(__file__).parent / "fixtures"


def linear_grid_vf(system, shape, taus, a, b, c):
    """Values of V(x, tau) = a + b.x + c tau on the grid (multilinear interpolation is exact)."""
    vf = GridValueFunction(system, np.zeros((len(taus),) + tuple(shape), np.float32), taus)
    mesh = np.meshgrid(*vf.axes(), indexing="ij")
    vals = np.stack([a + sum(bi * m for bi, m in zip(b, mesh)) + c * t for t in taus])
    return GridValueFunction(system, vals, taus)


def test_linear_function_is_reproduced_with_exact_gradient():
    system = SingleIntegrator(dim=3)
    b = (0.3, -1.2, 0.7)
    vf = linear_grid_vf(system, (7, 9, 5), [0.0, 0.4, 1.0], 0.1, b, -0.5)
    g = torch.Generator().manual_seed(0)
    x = system.sample_domain(500, generator=g, dtype=torch.float64)
    tau = torch.rand(500, generator=g, dtype=torch.float64)
    v, grad = vf.value_and_gradient(x, tau)
    exact = 0.1 + x @ torch.tensor(b, dtype=torch.float64) - 0.5 * tau
    assert v.dtype == torch.float64 and grad.shape == (500, 3)
    assert torch.allclose(v, exact, atol=1e-5)
    assert torch.allclose(grad, torch.tensor(b, dtype=torch.float64).expand(500, 3), atol=1e-4)
    assert torch.allclose(vf.value(x.float(), 0.4), (0.1 + x @ torch.tensor(b, dtype=torch.float64)
                                                     - 0.2).float(), atol=1e-5)


def test_nodes_are_reproduced_and_states_outside_are_clamped():
    system = SingleIntegrator(dim=2)
    rng = np.random.default_rng(0)
    vals = rng.normal(size=(2, 5, 6)).astype(np.float32)
    vf = GridValueFunction(system, vals, [0.0, 1.0])
    ax = vf.axes()
    i, j = 3, 2
    x = torch.tensor([[ax[0][i], ax[1][j]]], dtype=torch.float64)
    assert vf.value(x, 1.0).item() == pytest.approx(float(vals[1, i, j]), abs=1e-6)
    assert vf.value(x, 0.5).item() == pytest.approx(float(vals[:, i, j].mean()), abs=1e-6)
    # tau beyond the stored range clamps to the last slice
    assert vf.value(x, 3.0).item() == pytest.approx(float(vals[1, i, j]), abs=1e-6)
    # outside the box: the value at the projection onto the box
    out = torch.tensor([[5.0, ax[1][j]], [-7.0, -9.0]], dtype=torch.float64)
    proj = torch.tensor([[1.0, ax[1][j]], [-1.0, -1.0]], dtype=torch.float64)
    assert torch.allclose(vf.value(out, 1.0), vf.value(proj, 1.0))


def test_periodic_dimension_wraps():
    system = Dubins3D()
    taus = [0.0, 1.0]
    vf = GridValueFunction(system, np.zeros((2, 5, 5, 16), np.float32), taus)
    th = vf.axes()[2]
    assert th[-1] < math.pi  # periodic axis covers [-pi, pi)
    vals = np.broadcast_to(np.cos(th), (2, 5, 5, 16)).copy()
    vf = GridValueFunction(system, vals, taus)
    g = torch.Generator().manual_seed(1)
    x = system.sample_domain(200, generator=g, dtype=torch.float64)
    shifted = x.clone()
    shifted[:, 2] += 2 * math.pi * torch.randint(-3, 4, (200,), generator=g).double()
    v, grad = vf.value_and_gradient(x, 1.0)
    v2, grad2 = vf.value_and_gradient(shifted, 1.0)
    assert torch.allclose(v, v2, atol=1e-5) and torch.allclose(grad, grad2, atol=1e-4)
    # the interpolant of cos on 16 nodes is within the linear-interpolation error h^2/8
    h = 2 * math.pi / 16
    assert (v - torch.cos(x[:, 2])).abs().max() <= h * h / 8 + 1e-6
    # central differences of cos: -sin scaled by sin(h)/h, interpolated
    assert (grad[:, 2] + torch.sin(x[:, 2])).abs().max() < 0.08
    # across the seam (theta = pi - eps and -pi + eps) the value is continuous
    seam = torch.tensor([[0.0, 0.0, math.pi - 1e-6], [0.0, 0.0, -math.pi + 1e-6]],
                        dtype=torch.float64)
    sv = vf.value(seam, 1.0)
    assert abs(sv[0] - sv[1]) < 1e-4


def test_bad_inputs_are_rejected():
    system = SingleIntegrator(dim=2)
    with pytest.raises(ValueError, match="shape"):
        GridValueFunction(system, np.zeros((2, 5)), [0.0, 1.0])
    with pytest.raises(ValueError, match="taus"):
        GridValueFunction(system, np.zeros((2, 5, 5)), [0.0])
    with pytest.raises(ValueError, match="increasing"):
        GridValueFunction(system, np.zeros((2, 5, 5)), [1.0, 0.0])
    vf = GridValueFunction(system, np.zeros((2, 5, 5)), [0.0, 1.0])
    with pytest.raises(ValueError):
        vf.value(torch.zeros(3, 3), 0.0)


def test_save_load_roundtrip_and_tamper_detection(tmp_path):
    system = SingleIntegrator(dim=2)
    rng = np.random.default_rng(0)
    vf = GridValueFunction(system, rng.normal(size=(3, 6, 7)), [0.0, 0.5, 1.0],
                           metadata={"accuracy": "low"})
    npz, js = vf.save(tmp_path / "gt")
    assert npz.suffix == ".npz" and js.exists()
    meta = json.loads(js.read_text())
    assert meta["schema_version"] == 1 and meta["sha256"] == vf.sha256()
    assert meta["system"] == system.spec() and meta["accuracy"] == "low"
    back = load_ground_truth(npz, system=system)
    assert back.fingerprint() == vf.fingerprint() == {"kind": "grid", "sha256": vf.sha256()}
    x = system.sample_domain(50, generator=torch.Generator().manual_seed(0))
    assert torch.equal(back.value(x, 0.3), vf.value(x, 0.3))
    with pytest.raises(ValueError, match="solved for"):
        load_ground_truth(npz, system=SingleIntegrator(dim=2, radius=0.3))
    # altering the values breaks the hash
    other = GridValueFunction(system, vf.values + 1e-3, vf.taus)
    np.savez_compressed(npz, values=other.values, taus=other.taus)
    with pytest.raises(ValueError, match="sha256"):
        load_ground_truth(npz)
    with pytest.raises(FileNotFoundError):
        load_ground_truth(tmp_path / "missing.npz")


@pytest.mark.parametrize("mode", ["avoid", "reach"])
def test_fixture_is_the_dubins3d_tube(mode):
    system = Dubins3D(mode=mode)
    vf = load_ground_truth(FIXTURES / f"dubins3d-{mode}-gt.npz", system=system)
    assert vf.taus[0] == 0.0 and vf.taus[-1] == pytest.approx(system.horizon)
    # V(x, 0) = l(x) at the nodes
    mesh = np.meshgrid(*vf.axes(), indexing="ij")
    l0 = np.hypot(mesh[0], mesh[1]) - system.radius
    assert np.abs(vf.values[0] - l0).max() < 1e-5
    # tube: V never increases with tau and V <= l
    assert np.all(np.diff(vf.values, axis=0) <= 1e-5)
    # BRT volume fraction at T (the paper: about 7.4% avoid, about 20% reach at 101^3)
    frac = float((vf.values[-1] <= 0).mean())
    assert (0.068 < frac < 0.078) if mode == "avoid" else (0.185 < frac < 0.205)
    # symmetric: V(px, py, th) = V(px, -py, -th)
    x = system.sample_domain(300, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    mirrored = x * torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64)
    assert torch.allclose(vf.value(x, 1.0), vf.value(mirrored, 1.0), atol=5e-3)


def test_unregistered_system_loads_when_given(tmp_path):
    class MyIntegrator(SingleIntegrator):
        name = "my-integrator"

    system = MyIntegrator(dim=1)
    vf = GridValueFunction(system, np.linspace(0, 1, 2 * 9).reshape(2, 9), [0.0, 1.0])
    npz, _ = vf.save(tmp_path / "mine.npz")
    assert load_ground_truth(npz, system=MyIntegrator(dim=1)).sha256() == vf.sha256()
    with pytest.raises(ValueError, match="no registered system"):
        load_ground_truth(npz)


@pytest.mark.parametrize("mode", ["avoid", "reach"])
def test_vectorised_and_looped_evaluation_agree(mode):
    vf = load_ground_truth(FIXTURES / f"dubins3d-{mode}-gt.npz")
    g = torch.Generator().manual_seed(4)
    x = 1.3 * vf.system.sample_domain(3000, generator=g, dtype=torch.float64)  # some outside
    tau = 1.2 * torch.rand(3000, generator=g, dtype=torch.float64)
    vf.vectorize_below = 10**9
    v_vec, g_vec = vf.value_and_gradient(x, tau)
    vf.vectorize_below = 0
    v_loop, g_loop = vf.value_and_gradient(x, tau)
    assert torch.allclose(v_vec, v_loop, atol=1e-12) and torch.allclose(g_vec, g_loop, atol=1e-10)
    assert torch.equal(vf.value(x, tau), v_loop)


def _legacy_cartpole_grid(tmp_path, drop: tuple[str, ...]):
    """A small cart-pole grid saved as a file written before the parameters ``drop`` existed:
    the stored spec lacks them and the stored sha256 is over that spec."""
    import json

    from hj_envs.ground_truth.grid_value import _hash
    from hj_envs.systems import CartPole

    rng = np.random.default_rng(4)
    vf = GridValueFunction(CartPole(), rng.normal(size=(2, 3, 3, 3, 3)).astype(np.float32),
                           [0.0, 1.5])
    vf.save(tmp_path / "old.npz")
    js = tmp_path / "old.json"
    meta = json.loads(js.read_text())
    for k in drop:
        meta["system"]["params"].pop(k)
    meta["sha256"] = _hash(vf.values, {**vf._meta_for_hash(), "system": meta["system"]})
    js.write_text(json.dumps(meta))
    return vf, meta["sha256"]


def test_a_grid_written_before_the_policy_parameters_loads(tmp_path):
    """A grid's values do not depend on the policy's parameters: an older file loads with what
    the parameters meant then (``LEGACY_PARAMS``), keeps its sha256, and serves as the ground
    truth of a system that differs only in its stabiliser; other dynamics are refused."""
    from hj_envs.systems import CartPole
    from hj_envs.systems.cartpole import LQR_GAIN

    vf, sha = _legacy_cartpole_grid(tmp_path, ("nominal_gain",))
    gt = load_ground_truth(tmp_path / "old.npz")
    assert gt.sha256() == sha and gt.system.nominal_gain == LQR_GAIN
    assert gt.system.same_dynamics_as(CartPole()) and not gt.system.same_as(CartPole())
    mine = CartPole(nominal_rate=10.0)
    gt2 = load_ground_truth(tmp_path / "old.npz", system=mine)
    assert gt2.system is mine and gt2.sha256() == sha
    x = torch.tensor([[0.2, -0.3, 0.05, 0.4]], dtype=torch.float64)
    assert torch.equal(gt2.value(x, 1.5), gt.value(x, 1.5))
    with pytest.raises(ValueError, match="was solved for"):
        load_ground_truth(tmp_path / "old.npz", system=CartPole(force_max=9.0))
    _, sha0 = _legacy_cartpole_grid(tmp_path, ("nominal_gain", "nominal_level", "nominal_rate"))
    gt0 = load_ground_truth(tmp_path / "old.npz")
    assert gt0.sha256() == sha0 and gt0.system.nominal_level is None  # no stabiliser then
    js = tmp_path / "old.json"
    js.write_text(js.read_text().replace('"force_max": 10.0', '"force_max": 10.5'))
    with pytest.raises(ValueError, match="sha256 mismatch"):
        load_ground_truth(tmp_path / "old.npz")
