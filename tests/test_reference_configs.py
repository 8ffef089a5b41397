"""The paper's networks import from their bare ``.pth`` files: the package ships their configs and
recognises each file by its sha256."""

import json
import shutil
from pathlib import Path

import pytest
import torch

from training import import_reference
from training.reference import REFERENCE_CONFIGS

REF = Path(__file__).resolve().parents[2] / "shared" / "reference" / "deepreach-verification"


def test_shipped_configs_cover_the_three_published_networks():
    names = sorted(p.stem for p in REFERENCE_CONFIGS.glob("*.json"))
    assert names == ["dubins3d-avoid-expert", "dubins3d-avoid-poor", "dubins3d-reach-expert"]
    for p in REFERENCE_CONFIGS.glob("*.json"):
        cfg = json.loads(p.read_text())
        assert len(cfg["sha256"]) == 64 and cfg["check_points"]


@pytest.mark.skipif(not REF.exists(), reason="reference networks not present")
def test_a_bare_pth_imports_with_its_shipped_config(tmp_path):
    pth = tmp_path / "model_final.pth"
    shutil.copy(REF / "dubins3d-avoid-poor" / "model_final.pth", pth)
    vf = import_reference(pth)  # no config.json beside it: matched by sha256
    ref = import_reference(REF / "dubins3d-avoid-poor")
    x = torch.tensor([[0.3, -0.2, 1.0], [0.0, 0.5, -2.0]])
    assert torch.equal(vf.value(x, 1.0), ref.value(x, 1.0))
    assert vf.metadata["check_points_max_error"] < 2e-5
    other = tmp_path / "other.pth"
    torch.save({"w": torch.zeros(1)}, other)
    with pytest.raises(ValueError, match="none of the published networks"):
        import_reference(other)
