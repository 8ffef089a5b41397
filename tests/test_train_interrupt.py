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

Only the interrupted run needs a process of its own (it receives the signal): the reference and
the resume are the same ``hjr train`` command lines run in this process (``hjr.main.main``; the
suite pins one thread with ``set_threads`` and imports ``hj_envs`` before any matmul, as the CLI
does), which saves three interpreter and torch start-ups per run of this file.
"""

import contextlib
import io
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
from hjr.main import main

ROOT = Path(__file__).resolve().parents[1]
#: 60 steps (150 before): interrupted at the first logged step (5) or soon after, inside the
#: curriculum (30 steps), so the resume crosses the curriculum's end; the interrupted run has done
#: its 10 pretraining steps and >= 5 training steps on its own thread count by then (a thread
#: count that changed the bits would change them on every step). 40,000 points keep the batch
#: (the inner dimension of the weight gradients' gemm, which MKL splits between threads) long.
#: (Under load a 2-thread run is many times slower per step than a 1-thread one: hj_envs.cpu.)
STEPS, INTERRUPT_AT = 60, 5
TINY = ["single-integrator", "--preset", "cpu", "--steps", str(STEPS), "--curriculum-steps", "30",
        "--pretrain-steps", "10", "--points", "40000", "--boundary-points", "64", "--width", "16",
        "--kink-points", "0", "--checkpoint-every", "1000", "--log-every", "5", "--no-progress"]
#: threads of the interrupted run (the reference and the resume use 1)
INTERRUPTED_THREADS = "2" if strict_matmul() else "1"


def _hjr(args: list[str], **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "hjr", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _hjr_here(args: list[str]) -> None:
    """``hjr ARGS`` in this process; it must succeed."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(args)
    assert rc == 0, err.getvalue()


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
    _hjr_here(["train", *TINY, "--out", str(out), "--threads", "1"])
    return _weights(out)


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_checkpoints_and_resume_is_bit_identical(tmp_path, reference, sig, code):
    out = tmp_path / "run"
    p = _hjr(["train", *TINY, "--out", str(out), "--threads", INTERRUPTED_THREADS])
    deadline = time.time() + 300
    while _logged_step(out) < INTERRUPT_AT and p.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert p.poll() is None, "the run ended before it could be interrupted"
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    assert p.returncode == code, err
    assert "Traceback" not in err and "Resume with:" in err and "--resume" in err
    state = json.loads((out / "state.json").read_text())
    model = json.loads((out / "model.json").read_text())
    step = state["step"]
    assert INTERRUPT_AT <= step < STEPS  # the interrupted step, not the last periodic checkpoint (0)
    assert model["metadata"]["train"]["step"] == step  # state.json never lags the model
    _hjr_here(["train", *TINY, "--out", str(out), "--threads", "1", "--resume"])
    assert json.loads((out / "state.json").read_text())["step"] == STEPS
    final = _weights(out)
    assert final.keys() == reference.keys()
    for k in final:
        assert final[k].equal(reference[k]), k
