"""DeepReach training throughput and IoU against wall time (issue 3, acceptance 5).

Part 1: collocation points per second of one full training step (forward with the analytic state
gradient, HJB-VI loss, backward, Adam) of a SIREN with ``--depth`` hidden layers of width 128 /
256 / 512 on Dubins3D, ``--points`` points a step (65,000 = the paper's), best of ``--repeats``.

Part 2: for the Dubins3D ``cpu`` preset, the BRT IoU against the grid ground truth for every model
snapshot of a run (``--run DIR`` made with ``--snapshot-every``; or ``--train`` to make one here),
plotted against the run's training wall time, saved as a PNG.

    python benchmarks/train_throughput.py                       # part 1, small defaults
    python benchmarks/train_throughput.py --points 65000 --repeats 3
    python benchmarks/train_throughput.py --skip-throughput --run runs/dubins3d-avoid-exact \
        --png benchmarks/results/train_iou_vs_time.png --json benchmarks/results/train_iou_vs_time.json

The PNG (``--png``) and the JSON (``--json``) go to ``bench-results/`` by default; an existing
file is refused unless ``--force``. The committed records in ``benchmarks/results/`` were written
by naming them (the last command above; ``--json benchmarks/results/train_throughput_65k.json``
with ``--points 65000`` for part 1).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from _output import add_force_argument, check_new, default_out

import hj_envs
from training import load_value_function, preset, train
from training.evaluate import brt_scores, ground_truth
from training.loop import build_value_function
from training.losses import pde_loss


def throughput(width: int, depth: int, points: int, repeats: int, threads: int) -> dict:
    if threads:
        torch.set_num_threads(threads)
    system = hj_envs.make_system("dubins3d-avoid")
    cfg = preset("dubins3d-avoid", "paper", width=width, depth=depth, points=points)
    vf = build_value_function(system, cfg)
    opt = torch.optim.Adam(vf.net.parameters(), lr=cfg.lr)
    g = torch.Generator().manual_seed(0)
    x = system.sample_domain(points, g)
    tau = torch.rand(points, generator=g)
    times = []
    for _ in range(repeats + 1):  # first is warm-up
        t0 = time.perf_counter()
        v, gx, gt = vf.value_gradient_dtau(x, tau)
        loss = pde_loss(system, x, v, gx, gt)
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    best = min(times[1:])
    return {"width": width, "depth": depth, "points": points, "threads": torch.get_num_threads(),
            "step_seconds": best, "points_per_second": points / best}


def gradient_speed(width: int, depth: int, states: int, repeats: int) -> dict:
    """States/s of ``value_and_gradient`` under no_grad (analytic chain) vs autograd."""
    from hj_envs.value import ValueFunction
    from training import random_value_function

    system = hj_envs.make_system("dubins3d-avoid")
    vf = random_value_function(system, width=width, depth=depth, seed=0)
    x = system.sample_domain(states, torch.Generator().manual_seed(0))

    def best(fn) -> float:
        ts = []
        for _ in range(repeats + 1):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return min(ts[1:])

    def fast():
        with torch.no_grad():
            vf.value_and_gradient(x, 0.5)

    t_fast = best(fast)
    t_auto = best(lambda: ValueFunction.value_and_gradient(vf, x, 0.5))
    return {"width": width, "depth": depth, "states": states, "fast_seconds": t_fast,
            "autograd_seconds": t_auto, "fast_states_per_second": states / t_fast,
            "autograd_states_per_second": states / t_auto}


def iou_curve(run: Path, grid: int, samples: int) -> list[dict]:
    snaps = sorted((run / "snapshots").glob("model-*.json"))
    if not snaps:
        raise SystemExit(f"{run}/snapshots has no model snapshots (train with --snapshot-every)")
    rows = []
    gt = None
    for s in snaps:
        vf = load_value_function(s)
        gt = gt or ground_truth(vf.system, grid)
        tr = vf.metadata.get("train", {})
        sc = brt_scores(vf, gt, samples)
        rows.append({"step": tr.get("step"), "wall_seconds": tr.get("wall_seconds"), **sc})
        print(json.dumps(rows[-1]))
    return rows


def plot(curves: dict[str, list[dict]], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for label, rows in curves.items():
        axes[0].plot([r["wall_seconds"] / 60 for r in rows], [r["iou"] for r in rows], "o-",
                     label=label)
        axes[1].plot([r["step"] for r in rows], [r["iou"] for r in rows], "o-", label=label)
    axes[0].set_xlabel("training wall time (min, one CPU thread, shared machine)")
    axes[1].set_xlabel("step (the tau curriculum reaches T at 2/3 of the steps)")
    for ax in axes:
        ax.axhline(0.95, color="gray", ls="--", lw=1, label="IoU 0.95")
        ax.set_ylabel("BRT IoU at tau = T vs grid ground truth")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    axes[1].legend()
    fig.suptitle("Dubins3D, cpu preset: exact vs vanilla")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=120)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--widths", default="128,256,512")
    p.add_argument("--depth", type=int, default=3)
    p.add_argument("--points", type=int, default=16000)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    p.add_argument("--skip-throughput", action="store_true")
    p.add_argument("--gradient-states", type=int, default=0,
                   help="also time value_and_gradient on this many states (e.g. 75683)")
    p.add_argument("--run", action="append", default=[],
                   help="run dir(s) with snapshots; LABEL=DIR to name the curve")
    p.add_argument("--train", action="store_true", help="train a Dubins3D cpu-preset run here")
    p.add_argument("--grid", type=int, default=101)
    p.add_argument("--samples", type=int, default=100_000)
    p.add_argument("--png", default=default_out("train_iou_vs_time.png"),
                   help="IoU-against-time PNG (default bench-results/train_iou_vs_time.png)")
    p.add_argument("--json", default=None, help="write all figures to this JSON file")
    p.add_argument("--replot", default=None, help="redraw the PNG from a JSON written by --json")
    add_force_argument(p)
    args = p.parse_args()
    check_new(args.png if (args.replot or args.run or args.train) else None, args.json,
              force=args.force)
    out: dict = {}
    if args.replot:
        plot(json.loads(Path(args.replot).read_text())["iou_curves"], Path(args.png))
        print(f"saved {args.png}")
        return 0
    if not args.skip_throughput:
        out["throughput"] = []
        for w in [int(v) for v in args.widths.split(",")]:
            r = throughput(w, args.depth, args.points, args.repeats, args.threads)
            print(json.dumps(r))
            out["throughput"].append(r)
    if args.gradient_states:
        out["value_and_gradient"] = []
        for w in [int(v) for v in args.widths.split(",")]:
            r = gradient_speed(w, args.depth, args.gradient_states, args.repeats)
            print(json.dumps(r))
            out["value_and_gradient"].append(r)
    runs = list(args.run)
    if args.train:
        system = hj_envs.make_system("dubins3d-avoid")
        cfg = preset("dubins3d-avoid", "cpu", snapshot_every=500)
        res = train(system, cfg, "runs/bench-dubins3d-avoid-cpu")
        runs.append(f"exact={res.out_dir}")
    if runs:
        curves = {}
        for spec in runs:
            label, _, d = spec.rpartition("=")
            curves[label or Path(d).name] = iou_curve(Path(d), args.grid, args.samples)
        plot(curves, Path(args.png))
        out["iou_curves"] = curves
        print(f"saved {args.png}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
