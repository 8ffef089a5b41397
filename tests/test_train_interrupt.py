"""SIGINT and SIGTERM to a running ``hjr train`` leave a checkpoint at the interrupted step; a
``--resume`` with another ``--threads`` ends at bit-identical weights to an uninterrupted run.

Another thread count gives the same bits only where MKL's strict mode holds (``MKL_CBWR`` with
``STRICT`` on an AVX2/AVX-512 code path, what ``hj_envs`` selects; :func:`hj_envs.cpu.strict_matmul`);
under another forced code path (e.g. ``MKL_CBWR=SSE4_2``) MKL promises the bits only for the same
thread count, and the interrupted run uses the reference's. Every process now runs with MKL's
dynamic threads off (``hj_envs.cpu``). Before, the interrupted ``--threads 2`` process alone ran
with them on (``set_threads`` skipped ``torch.set_num_threads``, 2 being torch's default on 2
cores), outside MKL's reproducibility conditions: the one asymmetry found behind a once-seen
failure of this test under load (weights differed; not reproduced in 12 runs under load here).
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import safetensors.torch

from hj_envs.cpu import strict_matmul

ROOT = Path(__file__).resolve().parents[1]
TINY = ["single-integrator", "--preset", "cpu", "--steps", "150", "--curriculum-steps", "80",
        "--pretrain-steps", "10", "--points", "40000", "--boundary-points", "64", "--width", "16",
        "--kink-points", "0", "--checkpoint-every", "1000", "--log-every", "5", "--no-progress"]
#: threads of the interrupted run (the reference and the resume use 1)
INTERRUPTED_THREADS = "2" if strict_matmul() else "1"


def _hjr(args: list[str], **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "hjr", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _weights(run: Path) -> dict:
    return safetensors.torch.load_file(run / "model.safetensors")


def _logged_step(run: Path) -> int:
    try:
        rows = (run / "log.csv").read_text().strip().splitlines()[1:]
    except OSError:
        return 0
    return int(rows[-1].split(",")[0]) if rows else 0


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("ref") / "run"
    p = _hjr(["train", *TINY, "--out", str(out), "--threads", "1"])
    _, err = p.communicate(timeout=600)
    assert p.returncode == 0, err
    return _weights(out)


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_checkpoints_and_resume_is_bit_identical(tmp_path, reference, sig, code):
    out = tmp_path / "run"
    p = _hjr(["train", *TINY, "--out", str(out), "--threads", INTERRUPTED_THREADS])
    deadline = time.time() + 300
    while _logged_step(out) < 30 and p.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert p.poll() is None, "the run ended before it could be interrupted"
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    assert p.returncode == code, err
    assert "Traceback" not in err and "Resume with:" in err and "--resume" in err
    state = json.loads((out / "state.json").read_text())
    model = json.loads((out / "model.json").read_text())
    step = state["step"]
    assert 30 <= step < 160  # the interrupted step, not the last periodic checkpoint (0)
    assert model["metadata"]["train"]["step"] == step  # state.json never lags the model
    q = _hjr(["train", *TINY, "--out", str(out), "--threads", "1", "--resume"])
    _, err = q.communicate(timeout=600)
    assert q.returncode == 0, err
    final = _weights(out)
    assert final.keys() == reference.keys()
    for k in final:
        assert final[k].equal(reference[k]), k
