"""SIREN value functions: init, analytic gradient vs autograd, parameterisations, save/load, import."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

import hj_envs
from hj_envs.value import ValueFunction
from training import (
    InputEncoding,
    NeuralValueFunction,
    Siren,
    import_reference,
    load_value_function,
    random_value_function,
    save_value_function,
)

REF = Path("/work/shared/reference/deepreach-verification")
SYSTEMS = ["dubins3d-avoid", "dubins3d-reach", "multi-vehicle-collision", "rocket-landing",
           "single-integrator"]


def test_siren_init_bounds_and_seed():
    g = torch.Generator().manual_seed(3)
    net = Siren(5, 64, 2, omega_0=30.0, first_omega_0=30.0, generator=g)
    assert net.layers[0].weight.abs().max() <= 1 / 5
    assert net.layers[0].weight.abs().max() > 0.8 / 5  # fills the range
    b = math.sqrt(6 / 64) / 30
    for lin in [net.layers[1], net.layers[2], net.out]:
        assert lin.weight.abs().max() <= b and lin.weight.abs().max() > 0.9 * b
    net2 = Siren(5, 64, 2, generator=torch.Generator().manual_seed(3))
    assert all(torch.equal(p, q) for p, q in zip(net.parameters(), net2.parameters()))
    with pytest.raises(ValueError, match="hidden_features"):
        Siren(3, 0, 1)


@pytest.mark.parametrize("name", SYSTEMS)
@pytest.mark.parametrize("param", ["vanilla", "residual", "exact", "tube"])
def test_fast_gradient_matches_autograd(name, param):
    system = hj_envs.make_system(name)
    vf = random_value_function(system, width=32, depth=2, seed=1, parameterization=param,
                               dtype=torch.float64)
    x = system.sample_domain(64, torch.Generator().manual_seed(0), dtype=torch.float64)
    tau = torch.rand(64, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    with torch.no_grad():
        v, g, gt = vf.value_gradient_dtau(x, tau)
    xg = x.clone().requires_grad_(True)
    tg = tau.clone().requires_grad_(True)
    v2 = vf.value(xg, tg)
    g2, gt2 = torch.autograd.grad(v2.sum(), (xg, tg))
    scale = 1 + g2.abs().max().item()
    assert torch.allclose(v, v2, atol=1e-10)
    assert (g - g2).abs().max().item() <= 1e-5 * scale
    assert (gt - gt2).abs().max().item() <= 1e-5 * (1 + gt2.abs().max().item())
    # the no-grad path builds no graph
    assert not v.requires_grad and not g.requires_grad
    # float32 against autograd to 1e-5 (relative to the gradient's size)
    vf32 = random_value_function(system, width=32, depth=2, seed=1, parameterization=param)
    with torch.no_grad():
        _, g32 = vf32.value_and_gradient(x.float(), tau.float())
    _, g32a = ValueFunction.value_and_gradient(vf32, x.float(), tau.float())
    assert (g32 - g32a).abs().max().item() <= 1e-5 * (1 + g32a.abs().max().item())


@pytest.mark.parametrize("name", ["cartpole", "dubins3d-avoid", "rocket-landing"])
def test_tube_form_never_exceeds_the_target_and_starts_on_it(name):
    """``V = l - tau a softplus(N)``: ``V(x, 0) = l(x)`` and ``V <= l`` for every weight, as a
    tube's value (the minimum of ``l`` along the path) must; the exact form with the same
    weights is ``l + tau a N``."""
    system = hj_envs.make_system(name)
    x = system.sample_domain(2048, torch.Generator().manual_seed(5))
    lx = system.target(x)
    for seed in range(3):
        tube = random_value_function(system, width=32, depth=2, seed=seed, parameterization="tube",
                                     output_scale=20.0)
        exact = random_value_function(system, width=32, depth=2, seed=seed,
                                      parameterization="exact", output_scale=20.0)
        with torch.no_grad():
            assert torch.allclose(tube.value(x, 0.0), lx)
            for tau in (0.3, 1.0):
                assert bool((tube.value(x, tau) <= lx + 1e-6).all())
                n = (exact.value(x, tau) - lx) / (tau * 20.0)  # the shared network's output
                want = lx - tau * 20.0 * torch.nn.functional.softplus(n)
                assert torch.allclose(tube.value(x, tau), want, atol=1e-4)


def test_gradient_differentiable_for_training():
    system = hj_envs.make_system("dubins3d-avoid")
    vf = random_value_function(system, width=16, depth=1, seed=0, dtype=torch.float64)
    x = system.sample_domain(8, torch.Generator().manual_seed(0), dtype=torch.float64)
    tau = torch.full((8,), 0.5, dtype=torch.float64)
    _, g, gt = vf.value_gradient_dtau(x, tau)
    loss = (g ** 2).sum() + (gt ** 2).sum()
    grads = torch.autograd.grad(loss, list(vf.parameters()))
    # against double backward
    xg, tg = x.clone().requires_grad_(True), tau.clone().requires_grad_(True)
    g2, gt2 = torch.autograd.grad(vf.value(xg, tg).sum(), (xg, tg), create_graph=True)
    grads2 = torch.autograd.grad((g2 ** 2).sum() + (gt2 ** 2).sum(), list(vf.parameters()))
    for a, b in zip(grads, grads2):
        assert torch.allclose(a, b, atol=1e-9, rtol=1e-7)


def test_parameterizations_boundary():
    system = hj_envs.make_system("dubins3d-reach")
    x = system.sample_domain(32, torch.Generator().manual_seed(0))
    lx = system.target(x)
    exact = random_value_function(system, width=16, depth=1, parameterization="exact")
    assert torch.allclose(exact.value(x, 0.0), lx)
    assert not torch.allclose(exact.value(x, 1.0), lx, atol=1e-3)
    res = random_value_function(system, width=16, depth=1, parameterization="residual")
    n = res.net(res.features(x, torch.zeros(32))).squeeze(-1)
    assert torch.allclose(res.value(x, 0.0), lx + n, atol=1e-6)


def test_periodic_embedding_is_periodic():
    system = hj_envs.make_system("dubins3d-avoid")
    vf = random_value_function(system, width=16, depth=1)
    x = system.sample_domain(16, torch.Generator().manual_seed(0))
    x2 = x.clone()
    x2[:, 2] += 2 * math.pi
    assert torch.allclose(vf.value(x, 0.3), vf.value(x2, 0.3), atol=1e-5)
    e = vf.features(x, torch.zeros(16))
    assert e.shape == (16, 5) and e.abs().max() <= 1 + 1e-6


def test_fingerprint_and_save_load_roundtrip(tmp_path):
    system = hj_envs.make_system("dubins3d-avoid")
    vf = random_value_function(system, width=16, depth=2, seed=4)
    fp = vf.fingerprint()
    assert fp["kind"] == "siren" and len(fp["sha256"]) == 64
    assert random_value_function(system, width=16, depth=2, seed=5).fingerprint() != fp
    js = save_value_function(vf, tmp_path / "m")
    loaded = load_value_function(tmp_path / "m")
    assert isinstance(loaded, NeuralValueFunction)
    assert loaded.fingerprint() == fp
    meta = json.loads(js.read_text())
    assert meta["sha256"] == fp["sha256"] and meta["schema_version"] == 1
    x = system.sample_domain(10, torch.Generator().manual_seed(0))
    assert torch.equal(loaded.value(x, 0.5), vf.value(x, 0.5))
    assert load_value_function(js).fingerprint() == fp
    assert load_value_function(js.with_suffix(".safetensors"), system="dubins3d-avoid")


def test_load_refuses_bad_files(tmp_path):
    system = hj_envs.make_system("dubins3d-avoid")
    vf = random_value_function(system, width=16, depth=1)
    js = save_value_function(vf, tmp_path / "m")
    with pytest.raises(ValueError, match="caller named"):
        load_value_function(js, system=hj_envs.make_system("dubins3d-reach"))
    with pytest.raises(ValueError, match="caller named"):
        load_value_function(js, system=hj_envs.make_system("dubins3d-avoid", velocity=0.7))
    w = js.with_suffix(".safetensors")
    data = w.read_bytes()
    w.write_bytes(data[: len(data) // 2])  # truncated
    with pytest.raises(ValueError, match="sha256"):
        load_value_function(js)
    w.write_bytes(data)
    meta = js.read_text()
    js.write_text(meta[: len(meta) // 2])  # truncated JSON
    with pytest.raises(ValueError, match="corrupt or truncated"):
        load_value_function(js)
    with pytest.raises(FileNotFoundError):
        load_value_function(tmp_path / "nothing-here")


def test_random_value_function_shapes():
    system = hj_envs.make_system("multi-vehicle-collision")
    vf = random_value_function(system, width=32, depth=3, seed=0)
    assert vf.net.in_features == 1 + 6 + 2 * 3 and len(vf.net.layers) == 4
    x = system.sample_domain(7, torch.Generator().manual_seed(0))
    v, g = vf.value_and_gradient(x, torch.rand(7))
    assert v.shape == (7,) and g.shape == (7, 9) and torch.isfinite(g).all()


@pytest.mark.skipif(not REF.exists(), reason="reference networks not present")
@pytest.mark.parametrize("name", ["dubins3d-avoid-poor", "dubins3d-avoid-expert",
                                  "dubins3d-reach-expert"])
def test_import_reference_reproduces_check_points(name, tmp_path):
    vf = import_reference(REF / name)
    cfg = json.loads((REF / name / "config.json").read_text())
    x = torch.tensor([p["x"] for p in cfg["check_points"]])
    tau = torch.tensor([p["tau"] for p in cfg["check_points"]])
    want = torch.tensor([p["V"] for p in cfg["check_points"]])
    assert (vf.value(x, tau) - want).abs().max() <= 1e-5
    assert vf.system.mode == cfg["system"]["mode"]
    # the fast gradient also holds for the affine, wrapped encoding
    with torch.no_grad():
        _, g = vf.value_and_gradient(x, tau)
    _, g2 = ValueFunction.value_and_gradient(vf, x, tau)
    assert (g - g2).abs().max() <= 1e-5 * (1 + g2.abs().max())
    # conversion to our format round-trips
    save_value_function(vf, tmp_path / "conv")
    back = load_value_function(tmp_path / "conv", system=vf.system)
    assert torch.equal(back.value(x, tau), vf.value(x, tau))


@pytest.mark.parametrize("param", ["vanilla", "exact"])
def test_target_feature_gradient(param):
    system = hj_envs.make_system("rocket-landing")
    enc = InputEncoding.for_system(system, target_feature=True)
    assert enc.in_features == 1 + 5 + 2 + 1 and enc.target_scale > 0
    net = Siren(enc.in_features, 24, 2, generator=torch.Generator().manual_seed(0)).double()
    vf = NeuralValueFunction(system, net, param, enc)
    x = system.sample_domain(32, torch.Generator().manual_seed(2), dtype=torch.float64)
    tau = torch.rand(32, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    with torch.no_grad():
        _, g = vf.value_and_gradient(x, tau)
    _, g2 = ValueFunction.value_and_gradient(vf, x, tau)
    assert (g - g2).abs().max() <= 1e-9 * (1 + g2.abs().max())
    # the last feature is l(x) / scale
    e = vf.features(x, tau)
    assert torch.allclose(e[:, -1], system.target(x) / enc.target_scale)


@pytest.mark.skipif(not REF.exists(), reason="reference networks not present")
def test_import_reference_refuses_tampering_and_cli(tmp_path, capsys):
    import shutil

    from hjr.main import main

    src = REF / "dubins3d-avoid-poor"
    bad = tmp_path / "bad"
    shutil.copytree(src, bad)
    (bad / "config.json").chmod(0o644)
    cfg = json.loads((bad / "config.json").read_text())
    cfg["sha256"] = "0" * 64
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="sha256"):
        import_reference(bad)
    cfg = json.loads((src / "config.json").read_text())
    cfg["check_points"][0]["V"] += 0.01
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="check points"):
        import_reference(bad)
    assert main(["import-reference", str(src), "--out", str(tmp_path / "conv")]) == 0
    out = json.loads(capsys.readouterr().out)
    vf = load_value_function(tmp_path / "conv", system="dubins3d-avoid")
    assert vf.fingerprint()["sha256"] == out["sha256"]
    assert vf.parameterization == "vanilla" and len(vf.net.layers) == 4


def test_no_grad_paths_follow_parameter_updates():
    """The no-grad kernels cache omega-scaled weights; an optimiser step or a load must refresh them."""
    net = Siren(4, 16, 2, generator=torch.Generator().manual_seed(0)).double()
    e = torch.randn(32, 4, generator=torch.Generator().manual_seed(1), dtype=torch.float64)

    def check():
        y_ref = net(e)  # autograd path: no cache
        with torch.no_grad():
            y = net(e)
            y2, _ = net.forward_with_input_gradient(e)
        torch.testing.assert_close(y, y_ref.detach())
        torch.testing.assert_close(y2, y_ref.detach().squeeze(-1))

    check()
    opt = torch.optim.SGD(net.parameters(), lr=1e-2)
    net(e).pow(2).sum().backward()
    opt.step()
    check()
    other = Siren(4, 16, 2, generator=torch.Generator().manual_seed(7)).double()
    net.load_state_dict(other.state_dict())
    check()
    with torch.no_grad():
        net.layers[1].bias.add_(1.0)
    check()
    net.float()  # new storage and dtype
    e = e.float()
    check()
