"""``hjr verify --method {pilot,paper}`` and ``--band`` from the command line, and ``hjr audit``
replaying both methods bit for bit."""

import json

import pytest

from hjr.main import main

FAST = ["--epsilon", "0.05", "--beta", "1e-3", "--dt", "0.01", "--dt-check-samples", "0",
        "--no-progress", "--threads", "1"]


@pytest.mark.parametrize("method", ["pilot", "paper"])
def test_method_and_band_flags_then_audit(method, tmp_path, capsys):
    cert = tmp_path / "c.json"
    assert main(["verify", "dubins3d-avoid", *FAST, "--method", method, "--band",
                 "--out", str(cert)]) == 0
    out = capsys.readouterr().out
    rec = json.loads(cert.read_text())
    assert rec["method"] == method and rec["max_iterations"] == (8 if method == "pilot" else 20)
    band = rec["band"]
    assert band["width"] > 0.02 and band["samples"] > 0 and "band" in out
    assert main(["audit", str(cert), "--model", "dubins3d-avoid", "--exact", "--no-progress"]) == 0
    assert "audit passed: delta_hat" in capsys.readouterr().out
