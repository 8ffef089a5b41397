"""``ValueFunction.value`` (issue 19, item 5): tensors or NumPy, a batch ``[B, n]`` or one state
``[n]``, the same kind back, and no autograd graph unless asked (``grad=True``, or an input that
requires grad)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from tolerances import value_tolerance

from hj_envs import AnalyticValueFunction, ShiftedValueFunction, ValueFunction, make_system
from hj_envs.ground_truth import load_ground_truth
from training import random_value_function

FIXTURES = Path(__file__).parent / "fixtures"


def _models():
    car = make_system("dubins3d-avoid")
    neural = random_value_function(car, width=32, depth=2, seed=1)
    grid = load_ground_truth(FIXTURES / "dubins3d-avoid-gt.npz")
    analytic = AnalyticValueFunction(car, lambda x, t: car.target(x) - 0.3 * t, name="cone")
    return {"neural": neural, "grid": grid, "analytic": analytic,
            "shifted": ShiftedValueFunction(neural, 0.25)}


MODELS = _models()


def _states(vf, b=33, dtype=torch.float64):
    return vf.system.sample_domain(b, torch.Generator().manual_seed(4), dtype=dtype)


@pytest.mark.parametrize("name", list(MODELS))
def test_numpy_in_numpy_out_equal_to_the_tensor_path(name):
    vf = MODELS[name]
    x = _states(vf)
    tau = torch.rand(x.shape[0], generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    want = vf.value(x, tau)
    assert isinstance(want, torch.Tensor) and want.shape == (33,) and want.dtype == torch.float64
    for t in (tau.numpy(), tau):  # tau as NumPy [B] or tensor [B]
        got = vf.value(x.numpy(), t)
        assert isinstance(got, np.ndarray) and got.shape == (33,) and got.dtype == np.float64
        assert np.array_equal(got, want.numpy())  # the same computation, the same bits
    got32 = vf.value(x.numpy().astype(np.float32), 0.5)
    assert got32.dtype == np.float32
    assert np.array_equal(got32, vf.value(x.float(), 0.5).numpy())
    # lists and integer arrays are read as float64
    ints = np.zeros((2, 3), dtype=np.int64)
    assert vf.value(ints, 0.5).dtype == np.float64
    assert np.array_equal(vf.value(ints.tolist(), 0.5), vf.value(ints.astype(float), 0.5))


@pytest.mark.parametrize("name", list(MODELS))
def test_single_state_gives_the_batch_row(name):
    vf = MODELS[name]
    x = _states(vf)
    batch = vf.value(x, 0.7)
    for i in (0, 5, 32):
        one = vf.value(x[i], 0.7)
        assert isinstance(one, torch.Tensor) and one.shape == () and one.dtype == torch.float64
        assert torch.equal(one, vf.value(x[i:i + 1], 0.7)[0])  # a batch of one, bit for bit
        # batch 1 against batch 33: equal to float32 rounding of the network (tests/tolerances)
        assert abs(float(one) - float(batch[i])) <= value_tolerance(float(batch.abs().max()))
        one_np = vf.value(x[i].numpy(), 0.7)
        assert isinstance(one_np, np.floating) and np.ndim(one_np) == 0
        assert one_np == float(one)
        assert vf.value(x[i], torch.tensor(0.7, dtype=torch.float64)) == one  # 0-d tensor tau


def test_no_graph_by_default_and_a_graph_when_asked():
    vf = MODELS["neural"]
    x = _states(vf, dtype=torch.float32)
    assert torch.is_grad_enabled()
    v = vf.value(x, 0.5)
    assert not v.requires_grad and v.grad_fn is None
    v.numpy()  # what failed before: a result that required grad
    assert not vf.value(x[0], 0.5).requires_grad
    # parameter gradients (a training loss): grad=True, also under no_grad
    for ctx in (torch.enable_grad, torch.no_grad):
        with ctx():
            vg = vf.value(x, 0.5, grad=True)
        assert vg.requires_grad
        (gw,) = torch.autograd.grad(vg.sum(), [vf.net.out.weight])
        assert gw.abs().sum() > 0
        # the autograd and the no-graph kernels round differently: equal to float32 rounding
        assert float((vg.detach() - v).abs().max()) <= value_tolerance(float(v.abs().max()))
    # an input that requires grad asks for the gradient with respect to it
    xg = x.clone().requires_grad_(True)
    vx = vf.value(xg, 0.5)
    (gx,) = torch.autograd.grad(vx.sum(), xg)
    with torch.no_grad():
        _, g_fast = vf.value_and_gradient(x, 0.5)
    assert torch.allclose(gx, g_fast, rtol=1e-4, atol=1e-4 * float(g_fast.abs().max()))
    assert not vf.value(xg, 0.5, grad=False).requires_grad
    with torch.no_grad():  # grad mode off: no graph even for such an input
        assert not vf.value(xg, 0.5).requires_grad
    with pytest.raises(ValueError, match=r"grad=True\) needs x as a torch tensor"):
        vf.value(x.numpy(), 0.5, grad=True)


def test_bad_shapes_are_refused():
    vf = MODELS["neural"]
    with pytest.raises(ValueError, match=r"one state \[n\] or a batch \[B, n\]"):
        vf.value(np.zeros((2, 3, 1)), 0.5)
    with pytest.raises(ValueError):
        vf.value(np.zeros(4), 0.5)  # a 4-vector for a 3-state system
    with pytest.raises(ValueError, match="tau must be a scalar or shape"):
        vf.value(torch.zeros(3), torch.zeros(2))


class _Legacy(ValueFunction):
    """A value function of the older contract: it overrides ``value`` itself (tensors only)."""

    def __init__(self, base):
        self.base, self.system = base, base.system

    def value(self, x, tau):
        return self.base.value(x, tau) * 2.0

    def fingerprint(self):
        return {"kind": "test-legacy", "sha256": "0" * 64}


def test_a_subclass_that_overrides_value_keeps_its_default_gradient():
    base = MODELS["analytic"]
    legacy = _Legacy(base)
    x = _states(base, b=8)
    v, g = legacy.value_and_gradient(x, 0.5)
    v0, g0 = base.value_and_gradient(x, 0.5)
    assert torch.equal(v, 2 * v0) and torch.allclose(g, 2 * g0)
    shifted = ShiftedValueFunction(legacy, 1.0).value(x.numpy(), 0.5)
    assert np.array_equal(shifted, (2 * v0 + 1.0).numpy())
