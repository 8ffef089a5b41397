"""Sign checks of the HJB-VI residual on the single integrator's closed-form values."""

from __future__ import annotations

import pytest
import torch

import hj_envs
from hj_envs.systems import analytic_value_function
from training.losses import boundary_loss, hjb_residual, pde_loss, reduce


def _derivatives(vf, x, tau):
    xg, tg = x.clone().requires_grad_(True), tau.clone().requires_grad_(True)
    v = vf.value(xg, tg)
    gx, gt = torch.autograd.grad(v.sum(), (xg, tg), allow_unused=True)
    return v.detach(), gx, torch.zeros_like(tau) if gt is None else gt


def _points(system, n=4000, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = system.sample_domain(n, g, dtype=torch.float64)
    tau = torch.rand(n, generator=g, dtype=torch.float64) * system.horizon
    r = x.norm(dim=-1)
    keep = ((r - tau).abs() > 1e-3) & (r > 1e-3)  # away from the kinks of V
    return x[keep], tau[keep]


@pytest.mark.parametrize("mode", ["reach", "avoid"])
def test_true_value_has_zero_residual(mode):
    system = hj_envs.make_system("single-integrator", mode=mode)
    vf = analytic_value_function(system)
    x, tau = _points(system)
    v, gx, gt = _derivatives(vf, x, tau)
    r = hjb_residual(system, x, v, gx, gt)
    assert r.shape == v.shape
    assert r.abs().max() < 1e-9
    assert pde_loss(system, x, v, gx, gt) < 1e-9


@pytest.mark.parametrize("mode", ["reach", "avoid"])
def test_wrong_sign_does_not_vanish(mode):
    """``max(dV/dtau + H, V - l)`` (the wrong sign) is far from zero on the true value."""
    system = hj_envs.make_system("single-integrator", mode=mode)
    vf = analytic_value_function(system)
    x, tau = _points(system)
    v, gx, gt = _derivatives(vf, x, tau)
    wrong = torch.maximum(gt + system.hamiltonian(x, gx), v - system.target(x))
    assert wrong.abs().mean() > 0.3
    # and the wrong mode's Hamiltonian (min for avoid / max for reach) breaks it too
    other = hj_envs.make_system("single-integrator", mode="avoid" if mode == "reach" else "reach")
    r_other = torch.maximum(gt - other.hamiltonian(x, gx), v - system.target(x))
    assert r_other.abs().mean() > 0.3


def test_residual_sees_wrong_values():
    """A value that ignores time (V = l) is wrong for reach: the residual is ~1 outside the tube."""
    system = hj_envs.make_system("single-integrator", mode="reach")
    x, tau = _points(system)
    xg = x.clone().requires_grad_(True)
    lx = system.target(xg)
    (gl,) = torch.autograd.grad(lx.sum(), xg)
    r = hjb_residual(system, x, lx.detach(), gl, torch.zeros_like(tau))
    assert (r.abs() - 1).abs().max() < 1e-9  # dV/dtau - H = 0 + ||grad l|| = 1


def test_boundary_and_reduce():
    v = torch.tensor([1.0, -2.0, 3.0])
    t = torch.tensor([1.0, 0.0, 0.0])
    assert boundary_loss(v, t) == pytest.approx(5 / 3)
    assert boundary_loss(v, t, "l2") == pytest.approx(13 / 3)
    with pytest.raises(ValueError, match="norm"):
        reduce(v, "l3")
    with pytest.raises(ValueError, match="shapes"):
        boundary_loss(v, t[:2])
