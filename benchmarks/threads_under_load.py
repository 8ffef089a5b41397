"""Wall time of ``hjr verify`` and ``hjr train`` with the default threads (auto), ``--threads 1``
and ``--threads 2`` (torch's own default on a 2-core machine, the old default), on an idle machine
and beside one competing busy process.

    python benchmarks/threads_under_load.py [--repeats 3] [--out PATH] [--force]

Each command runs as a fresh ``hjr`` process; the figure is its wall time (median of
``--repeats``), with the idle cores seen just before it (:func:`hj_envs.cpu.idle_cores`). The
competing process is a pure-Python busy loop (one core). Acceptance (issue 11): beside the busy
process the default is within 1.5x of the best setting. Writes ``--out`` (default
``bench-results/threads_under_load.json``; an existing file is refused unless ``--force``). The
committed record: ``--out benchmarks/results/threads_under_load.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _output import add_force_argument, add_out_argument, check_new

ROOT = Path(__file__).resolve().parents[1]

VERIFY = ["verify", "dubins3d-avoid", "--epsilon", "1e-2", "--beta", "1e-6", "--quiet",
          "--dt-check-samples", "0"]
TRAIN = ["train", "multi-vehicle-collision", "--steps", "40", "--curriculum-steps", "20",
         "--pretrain-steps", "0", "--no-progress"]
SETTINGS = {"default (auto)": [], "--threads 1": ["--threads", "1"],
            "--threads 2 (old default)": ["--threads", "2"]}


def _run(args: list[str]) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        extra = ["--out", str(Path(tmp) / "run")] if args[0] == "train" else []
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "hjr", *args, *extra], cwd=ROOT,
                           capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
        dt = time.perf_counter() - t0
    if r.returncode not in (0, 1):
        raise RuntimeError(f"hjr {' '.join(args)} failed: {r.stderr.strip()[-500:]}")
    return dt


def main() -> None:
    from hj_envs.cpu import available_cores, idle_cores

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--conditions", nargs="+", default=["idle", "busy"], choices=["idle", "busy"])
    add_out_argument(ap, "threads_under_load.json")
    add_force_argument(ap)
    args = ap.parse_args()
    check_new(args.out, force=args.force)
    rows = []
    for condition in args.conditions:
        hog = None
        if condition == "busy":
            hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
            time.sleep(1.0)
        try:
            for job, cmd in (("hjr verify", VERIFY), ("hjr train", TRAIN)):
                for label, extra in SETTINGS.items():
                    times, idle = [], []
                    for _ in range(args.repeats):
                        idle.append(idle_cores(0.3))
                        times.append(_run(cmd + extra))
                    row = {"condition": condition, "job": job, "setting": label,
                           "median_s": statistics.median(times), "times_s": times,
                           "idle_cores_before": idle}
                    rows.append(row)
                    print(f"{condition:5s} {job:11s} {label:26s} {row['median_s']:8.2f} s  "
                          f"(idle cores before: {', '.join(f'{v:.2f}' for v in idle)})",
                          flush=True)
        finally:
            if hog is not None:
                hog.kill()
    summary = {}
    for condition in args.conditions:
        for job in ("hjr verify", "hjr train"):
            sub = {r["setting"]: r["median_s"] for r in rows
                   if r["condition"] == condition and r["job"] == job}
            best = min(sub.values())
            summary[f"{condition} / {job}"] = {"default_over_best": sub["default (auto)"] / best,
                                               "old_default_over_best":
                                                   sub["--threads 2 (old default)"] / best}
    for k, v in summary.items():
        print(f"{k:22s} default/best {v['default_over_best']:.2f}x   old default/best "
              f"{v['old_default_over_best']:.2f}x")
    out = {"cores": available_cores(), "verify_command": "hjr " + " ".join(VERIFY),
           "train_command": "hjr " + " ".join(TRAIN), "repeats": args.repeats, "rows": rows,
           "summary": summary}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
