"""SIGINT to ``hjr verify --journal`` keeps the finished shards and says how to resume; the rerun
completes from the journal to the certificate an uninterrupted run gives.

Only the interrupted run needs a process of its own (it receives the signal); the rerun and the
uninterrupted reference are the same command run in this process (``hjr.main.main``), which saves
two interpreter and torch start-ups. The run is sized to last a few seconds after the third
journal line (about 20 shards; it was 12,000 samples at dt 0.005, 110 shards, before)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from hjr.main import main

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["verify", "dubins3d-avoid", "--epsilon", "0.01", "--beta", "1e-6", "--dt", "0.01",
        "--n-samples", "2000",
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


def _in_process(args, capsys) -> None:
    rc = main(args)
    assert rc == 0, capsys.readouterr().err


def test_sigint_keeps_the_journal_and_the_rerun_completes(tmp_path, capsys):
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
    kept = journal.read_text().splitlines()
    assert len(kept) >= 3
    _in_process([*ARGS, "--journal", str(journal), "--out", str(cert)], capsys)
    resumed = journal.read_text().splitlines()
    assert resumed[:len(kept)] == kept and len(resumed) > len(kept)  # went on from the journal
    _in_process([*ARGS, "--out", str(ref)], capsys)
    a, b = json.loads(cert.read_text()), json.loads(ref.read_text())
    assert a["delta"] == b["delta"]
    assert [h["failures"] for h in a["history"]] == [h["failures"] for h in b["history"]]
