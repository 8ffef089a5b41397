"""Cost against state dimension: the grid solver (hj_reachability) vs. the neural pipeline.

System family: the n-D single integrator ``x' = u``, ``||u|| <= 1``, reach the ball of radius
0.25 (``hj_envs.systems.SingleIntegrator(dim=n)``), whose grid grows as ``N^n``.

* Grid: for each dimension, ``hj_envs.ground_truth.solve`` on ``N`` points per dimension in a
  fresh subprocess (so peak memory is that of the solve alone): wall time (first call, including
  JAX compilation, and a second, steady-state call when the first is short), peak resident
  memory above the process's baseline after imports, and the size of the stored values. A
  dimension whose predicted grid exceeds ``--max-grid-points`` is skipped (reported as such).
* Neural: ``training.train`` at small settings, then ``safety_filter.verification.verify`` (scenario
  verification), wall time and peak memory each, also in a subprocess per dimension. Its cost
  barely depends on the dimension. ``--no-neural`` skips it (it needs the training and
  safety_filter packages).

    python benchmarks/cost_vs_dimension.py                 # small: N=31, dims 1-4, short training
    python benchmarks/cost_vs_dimension.py --full          # N=51 (4-D: 51^4), paper-like eps/beta
    python benchmarks/cost_vs_dimension.py --grid 41 --dims 1 2 3 4 --neural-dims 2 4 6 9

Writes a PNG (``--out``, default ``bench-results/cost_vs_dimension.png``) and a JSON beside it,
and prints a table; existing files are refused unless ``--force``. The committed record was made
with ``python benchmarks/cost_vs_dimension.py --out docs/figures/cost_vs_dimension.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _output import add_force_argument, add_out_argument, check_new


def _rss_mib() -> float:
    """Current resident set size of this process (MiB), from /proc (Linux)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return float("nan")


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


# ----------------------------------------------------------------------------- workers
def grid_worker(dim: int, n: int, times: int, accuracy: str, repeat_below: float) -> dict:
    from hj_envs.ground_truth import solve
    from hj_envs.systems import SingleIntegrator

    system = SingleIntegrator(dim=dim, mode="reach")
    import jax  # noqa: F401  (import cost out of the baseline)

    base = _rss_mib()
    t0 = time.perf_counter()
    vf = solve(system, grid_points=n, times=times, accuracy=accuracy)
    first = time.perf_counter() - t0
    steady = None
    if first < repeat_below:
        t0 = time.perf_counter()
        vf = solve(system, grid_points=n, times=times, accuracy=accuracy)
        steady = time.perf_counter() - t0
    return {"dim": dim, "grid": n, "points": n**dim, "first_s": first, "steady_s": steady,
            "peak_mib": _peak_mib(), "baseline_mib": base,
            "values_mib": vf.values.nbytes / 2**20,
            "brt_node_fraction": float((vf.values[-1] <= 0).mean())}


def neural_worker(dim: int, steps: int, points: int, width: int, epsilon: float, beta: float,
                  dt: float, seed: int) -> dict:
    import torch

    from hj_envs.systems import SingleIntegrator
    from safety_filter import verify
    from safety_filter.verification.rollout import RolloutConfig
    from training import preset, train

    torch.set_num_threads(1)
    system = SingleIntegrator(dim=dim, mode="reach")
    config = preset("single-integrator", "cpu", steps=steps, curriculum_steps=steps // 2,
                    pretrain_steps=0, points=points, width=width, seed=seed, progress=False,
                    threads=1, checkpoint_every=max(steps, 1))
    base = _rss_mib()
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        result = train(system, config, out_dir=d)
        train_s = time.perf_counter() - t0
        peak_train = _peak_mib()
        t0 = time.perf_counter()
        ver = verify(result.value_function, epsilon=epsilon, beta=beta, seed=seed,
                     rollout_config=RolloutConfig(dt=dt), progress=False, dt_check_samples=0)
        verify_s = time.perf_counter() - t0
    return {"dim": dim, "train_s": train_s, "verify_s": verify_s, "steps": steps,
            "points": points, "width": width, "epsilon": epsilon, "beta": beta,
            "n_samples": ver.n_samples, "delta": ver.delta, "converged": ver.converged,
            "peak_train_mib": peak_train, "peak_mib": _peak_mib(), "baseline_mib": base}


def _run_worker(kind: str, kwargs: dict, timeout: float) -> dict:
    code = (f"import json, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
            f"import cost_vs_dimension as m; "
            f"print('RESULT ' + json.dumps(m.{kind}_worker(**{kwargs!r})))")
    env = dict(os.environ, JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
    try:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    for line in out.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    tail = (out.stderr or out.stdout).strip().splitlines()[-3:]
    return {"error": f"exit {out.returncode}: {' | '.join(tail)}"}


# ----------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dims", type=int, nargs="+", default=[1, 2, 3, 4], help="grid dimensions")
    ap.add_argument("--grid", type=int, default=31, help="grid points per dimension")
    ap.add_argument("--times", type=int, default=6, help="stored tau slices")
    ap.add_argument("--accuracy", default="very_high")
    ap.add_argument("--max-grid-points", type=float, default=3e7,
                    help="skip grid solves with more points than this (memory)")
    ap.add_argument("--grid-timeout", type=float, default=1800.0, help="seconds per grid solve")
    ap.add_argument("--no-neural", action="store_true", help="skip training + verification")
    ap.add_argument("--neural-dims", type=int, nargs="+", default=None,
                    help="dimensions for the neural pipeline (default: --dims)")
    ap.add_argument("--steps", type=int, default=300, help="training steps (small default)")
    ap.add_argument("--points", type=int, default=2000, help="collocation points per step")
    ap.add_argument("--width", type=int, default=64, help="SIREN width")
    ap.add_argument("--epsilon", type=float, default=0.05, help="verification epsilon")
    ap.add_argument("--beta", type=float, default=1e-6, help="verification beta")
    ap.add_argument("--dt", type=float, default=0.01, help="verification rollout step")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--full", action="store_true",
                    help="full settings: N=51, 3000 training steps at 4000 points, eps=1e-3, "
                         "beta=1e-16 (the paper's), dt=0.0025")
    ap.add_argument("--replot", metavar="JSON",
                    help="only redraw the PNG and table from a JSON this script wrote")
    add_out_argument(ap, "cost_vs_dimension.png", what="PNG (and its JSON beside it)")
    add_force_argument(ap)
    args = ap.parse_args(argv)
    check_new(args.out, None if args.replot else Path(args.out).with_suffix(".json"),
              force=args.force)
    if args.full:
        args.grid, args.steps, args.points = 51, 3000, 4000
        args.epsilon, args.beta, args.dt = 1e-3, 1e-16, 0.0025
    neural_dims = args.neural_dims or args.dims
    if args.replot:
        record = json.loads(Path(args.replot).read_text())
        for k in ("grid", "steps", "epsilon", "beta"):
            setattr(args, k, record["settings"][k])
        _print_table(record["grid"], record["neural"])
        _plot(record["grid"], record["neural"], args, Path(args.out))
        print(f"wrote {args.out}")
        return 0

    grid_rows = []
    for d in args.dims:
        pts = args.grid**d
        if pts > args.max_grid_points:
            row = {"dim": d, "grid": args.grid, "points": pts,
                   "error": f"skipped: {pts:.2e} points > --max-grid-points"}
        else:
            row = _run_worker("grid", dict(dim=d, n=args.grid, times=args.times,
                                           accuracy=args.accuracy, repeat_below=60.0),
                              args.grid_timeout)
            row.setdefault("dim", d)
            row.setdefault("grid", args.grid)
            row.setdefault("points", pts)
        grid_rows.append(row)
        print("grid  ", json.dumps(row), flush=True)

    neural_rows = []
    if not args.no_neural:
        for d in neural_dims:
            row = _run_worker("neural", dict(dim=d, steps=args.steps, points=args.points,
                                             width=args.width, epsilon=args.epsilon,
                                             beta=args.beta, dt=args.dt, seed=args.seed),
                              timeout=7200.0)
            row.setdefault("dim", d)
            neural_rows.append(row)
            print("neural", json.dumps(row), flush=True)

    _print_table(grid_rows, neural_rows)
    out = Path(args.out)
    _plot(grid_rows, neural_rows, args, out)
    record = {"settings": vars(args), "grid": grid_rows, "neural": neural_rows,
              "machine": {"cpus": os.cpu_count(), "platform": sys.platform}}
    out.with_suffix(".json").write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0


def _print_table(grid_rows: list[dict], neural_rows: list[dict]) -> None:
    print("\n| dim | grid points | grid solve s (first / steady) | grid peak MiB | "
          "neural train s | verify s | neural peak MiB |")
    print("|---|---|---|---|---|---|---|")
    dims = sorted({r["dim"] for r in grid_rows} | {r["dim"] for r in neural_rows})
    g = {r["dim"]: r for r in grid_rows}
    nn = {r["dim"]: r for r in neural_rows}
    for d in dims:
        gr, nr = g.get(d, {}), nn.get(d, {})
        if "error" in gr:
            gcell = (f"{gr.get('points', 0):.3g}", gr["error"], "-")
        elif gr:
            st = "-" if gr.get("steady_s") is None else f"{gr['steady_s']:.2f}"
            gcell = (f"{gr['grid']}^{d} = {gr['points']:.3g}", f"{gr['first_s']:.2f} / {st}",
                     f"{gr['peak_mib'] - gr['baseline_mib']:.0f}")
        else:
            gcell = ("-", "-", "-")
        if "error" in nr:
            ncell = (nr["error"], "-", "-")
        elif nr:
            ncell = (f"{nr['train_s']:.1f}", f"{nr['verify_s']:.1f} (N={nr['n_samples']})",
                     f"{nr['peak_mib'] - nr['baseline_mib']:.0f}")
        else:
            ncell = ("-", "-", "-")
        print(f"| {d} | " + " | ".join(gcell + ncell) + " |")


def _plot(grid_rows: list[dict], neural_rows: list[dict], args, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from hj_envs.plotting import save_figure

    fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    ok = [r for r in grid_rows if "error" not in r]
    if ok:
        dims = [r["dim"] for r in ok]
        t = [r["first_s"] for r in ok]  # one solve each, JAX compilation included
        ax_t.semilogy(dims, t, "o-", color="C0",
                      label=f"grid solve ({args.grid}^n points, incl. JIT)")
        steady = [(r["dim"], r["steady_s"]) for r in ok if r.get("steady_s") is not None]
        if steady:
            ax_t.semilogy(*zip(*steady), "x--", color="C0", alpha=0.6,
                          label="grid solve, second call (compiled)")
        ax_m.semilogy(dims, [max(r["peak_mib"] - r["baseline_mib"], 1e-1) for r in ok], "o-",
                      color="C0", label="grid solve: peak RSS above baseline")
        ax_m.semilogy(dims, [r["values_mib"] for r in ok], "s--", color="C0", alpha=0.6,
                      label="grid values stored (float32)")
        # extrapolate the exponential growth one and two dims beyond the last solved one
        if len(ok) >= 2 and t[-2] > 0:
            rate = t[-1] / t[-2]
            ex = [dims[-1] + 1, dims[-1] + 2]
            ax_t.semilogy([dims[-1]] + ex, [t[-1], t[-1] * rate, t[-1] * rate**2], ":",
                          color="C0", label=f"grid, extrapolated (x{rate:.0f}/dim)")
    okn = [r for r in neural_rows if "error" not in r]
    if okn:
        dims = [r["dim"] for r in okn]
        ax_t.semilogy(dims, [r["train_s"] + r["verify_s"] for r in okn], "o-", color="C1",
                      label=f"neural: train ({args.steps} steps) + verify")
        ax_t.semilogy(dims, [r["verify_s"] for r in okn], "x--", color="C1", alpha=0.6,
                      label=f"neural: verify only (eps={args.epsilon:g}, beta={args.beta:g})")
        ax_m.semilogy(dims, [max(r["peak_mib"] - r["baseline_mib"], 1e-1) for r in okn], "o-",
                      color="C1", label="neural: peak RSS above baseline")
    for ax, lab in ((ax_t, "wall time [s]"), (ax_m, "memory [MiB]")):
        ax.set_xlabel("state dimension n (single integrator)")
        ax.set_ylabel(lab)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"Cost vs dimension ({os.cpu_count()} CPU cores)")
    save_figure(fig, out)


if __name__ == "__main__":
    sys.exit(main())
