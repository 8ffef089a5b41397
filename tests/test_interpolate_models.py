"""scripts/interpolate_models.py: the endpoints are the two networks, the midpoint's parameters
are their mean, and networks of different systems are refused."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from tests.scripts_loader import load_script
from training.io import load_value_function

ROOT = Path(__file__).resolve().parents[1]
A, B = ROOT / "benchmarks/models/cartpole-refined", ROOT / "benchmarks/models/cartpole-ft"


def _script():
    return load_script("scripts/interpolate_models.py")


def test_endpoints_are_the_networks_and_the_midpoint_is_their_mean(tmp_path):
    mod = _script()
    a, b = load_value_function(A), load_value_function(B)
    x = torch.rand(256, 4) * 2 - 1
    t = b.system.horizon
    with torch.no_grad():
        va, vb = a.value(x, t), b.value(x, t)
        assert not torch.allclose(va, vb)  # two different networks
        assert torch.equal(mod.interpolate(A, B, 0.0).value(x, t), va)
        assert torch.equal(mod.interpolate(A, B, 1.0).value(x, t), vb)
    mid = mod.interpolate(A, B, 0.5)
    for k, p in mid.net.state_dict().items():
        assert torch.allclose(p, 0.5 * (a.net.state_dict()[k] + b.net.state_dict()[k]))
    assert mid.system.spec() == b.system.spec()  # B's policy settings are kept
    assert mid.metadata["interpolated_from"]["alpha"] == 0.5
    assert mod.main([str(A), str(B), "--alpha", "0.5", "--out", str(tmp_path / "m"),
                     "--samples", "2000"]) == 0
    saved = load_value_function(tmp_path / "m-0.5")
    with torch.no_grad():
        assert torch.equal(saved.value(x, t), mid.value(x, t))


def test_networks_of_another_system_are_refused():
    with pytest.raises(ValueError):
        _script().interpolate(ROOT / "training/pretrained/dubins3d-avoid.json", B, 0.5)
