"""SIGINT to ``hjr verify --journal`` keeps the finished shards and says how to resume; the rerun
completes from the journal to the certificate an uninterrupted run gives."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["verify", "dubins3d-avoid", "--epsilon", "0.01", "--beta", "1e-6", "--dt", "0.005",
        "--n-samples", "12000",
        "--shard-size", "128", "--dt-check-samples", "0", "--quiet", "--threads", "1"]


def _child_signals() -> None:
    """In the child before exec: SIGINT unblocked and at its default (a blocked or ignored SIGINT
    is inherited through exec, e.g. from a library that blocked it in the test process)."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _hjr(args):
    return subprocess.Popen([sys.executable, "-m", "hjr", *args], cwd=ROOT,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_child_signals)


def test_sigint_keeps_the_journal_and_the_rerun_completes(tmp_path):
    journal, cert, ref = tmp_path / "j.jsonl", tmp_path / "c.json", tmp_path / "ref.json"
    p = _hjr([*ARGS, "--journal", str(journal), "--out", str(cert)])
    deadline = time.time() + 120
    while p.poll() is None and time.time() < deadline:
        if journal.exists() and len(journal.read_text().splitlines()) >= 3:
            break
        time.sleep(0.02)
    assert p.poll() is None, "finished before it could be interrupted"
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130 and "Traceback" not in err
    assert "rerun the same command to resume" in err and not cert.exists()
    kept = len(journal.read_text().splitlines())
    assert kept >= 3
    q = _hjr([*ARGS, "--journal", str(journal), "--out", str(cert)])
    _, err = q.communicate(timeout=300)
    assert q.returncode == 0, err
    r = _hjr([*ARGS, "--out", str(ref)])
    _, err = r.communicate(timeout=300)
    assert r.returncode == 0, err
    a, b = json.loads(cert.read_text()), json.loads(ref.read_text())
    assert a["delta"] == b["delta"]
    assert [h["failures"] for h in a["history"]] == [h["failures"] for h in b["history"]]
