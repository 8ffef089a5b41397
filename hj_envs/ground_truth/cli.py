"""``hjr ground-truth`` and ``hjr plot``.

    hjr ground-truth dubins3d-avoid --grid 101 --times 21 --out gt/dubins3d-avoid-101.npz
    hjr ground-truth single-integrator --param dim=2 --grid 81 --out si2.npz
    hjr plot dubins3d --truth gt/dubins3d-avoid-101.npz [--learned MODEL] [--delta D |
        --certificate CERT.json] --out docs/figures/dubins3d-avoid.png
    hjr plot multivehicle --learned MODEL --certificate CERT.json --out slices.png
    hjr plot histogram --learned MODEL --certificate CERT.json --n 2000 --out hist.png
    hjr plot rocket --learned MODEL --certificate CERT.json --out rocket.png

``--learned`` and ``--truth`` take a ground-truth ``.npz`` or, for learned models, anything
``training.load_value_function`` reads (imported only then, so hj_envs keeps no dependency on it).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["register"]


def _parse_params(items: list[str]) -> dict:
    params = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--param expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            params[k] = json.loads(v)
        except json.JSONDecodeError:
            params[k] = v
    return params


def _cmd_ground_truth(args: argparse.Namespace) -> int:
    from hj_envs.ground_truth import GroundTruthUnavailableError, solve
    from hj_envs.systems import make_system

    try:
        system = make_system(args.system, **_parse_params(args.param))
        grid = args.grid if len(args.grid) > 1 else args.grid[0]
        vf = solve(system, grid_points=grid, horizon=args.horizon, times=args.times,
                   accuracy=args.accuracy, progress_bar=not args.quiet)
    except GroundTruthUnavailableError as e:
        print(f"hjr ground-truth: {e}", file=sys.stderr)
        return 3
    except (ValueError, TypeError) as e:
        print(f"hjr ground-truth: error: {e}", file=sys.stderr)
        return 2
    npz, js = vf.save(args.out)
    frac = float((vf.values[-1] <= 0).mean())
    print(json.dumps({"out": str(npz), "metadata": str(js), "grid": list(vf.shape),
                      "taus": len(vf.taus), "solve_seconds": vf.metadata.get("solve_seconds"),
                      "brt_node_fraction": round(frac, 6), "sha256": vf.sha256()}, indent=1))
    return 0


def _load_vf(path: str | None, device: str = "cpu"):
    if path is None:
        return None
    p = Path(path)
    if p.suffix in (".npz",) or (p.suffix == ".json" and p.with_suffix(".npz").exists()):
        from hj_envs.ground_truth import load_ground_truth

        return load_ground_truth(p)
    try:
        import importlib

        training = importlib.import_module("training")
    except ImportError as e:
        raise ValueError(f"{path} is not a ground-truth .npz and the training package that "
                         f"loads learned models is unavailable ({e})") from None
    return training.load_value_function(p, device=device)


def _delta(args: argparse.Namespace, learned=None) -> float | None:
    """``--delta``, or the level of ``--certificate``: a verification certificate is checked (schema
    and binding to ``learned``); a bare ``{"delta": ...}`` file is taken as it is."""
    if args.delta is not None:
        return float(args.delta)
    if args.certificate:
        record = json.loads(Path(args.certificate).read_text())
        if "delta" not in record:
            raise ValueError(f"{args.certificate} has no 'delta'")
        if "schema" in record:  # a verification certificate: check it and its binding
            from safety_filter.certificate import load_certificate  # noqa: PLC0415

            return float(load_certificate(args.certificate, learned).delta)
        return float(record["delta"])  # a bare {"delta": ...} record
    return None


def _cmd_plot(args: argparse.Namespace) -> int:
    from hj_envs import plotting

    try:
        learned = _load_vf(args.learned, args.device)
        truth = _load_vf(args.truth, args.device)
        delta = _delta(args, learned)
        kind = args.figure
        if kind == "dubins3d":
            fig = plotting.plot_dubins3d_slices(learned=learned, truth=truth, delta=delta,
                                                resolution=args.resolution, extent=args.extent,
                                                title=args.title)
        elif learned is None:
            raise ValueError(f"hjr plot {kind} needs --learned")
        elif kind == "multivehicle":
            fig = plotting.plot_multivehicle_slices(learned, delta=delta, truth=truth,
                                                    resolution=args.resolution,
                                                    xlim=args.xlim, ylim=args.ylim,
                                                    title=args.title)
        elif kind == "histogram":
            fig = plotting.plot_min_distance_histogram(learned, delta=delta, n=args.n,
                                                       seed=args.seed, dt=args.dt,
                                                       title=args.title)
        elif kind == "rocket":
            fig = plotting.plot_rocket_slices(learned, delta=delta, truth=truth,
                                              n_trajectories=args.n_trajectories, seed=args.seed,
                                              dt=args.dt, resolution=args.resolution,
                                              xlim=args.xlim, ylim=args.ylim, title=args.title)
        else:  # argparse restricts choices
            raise ValueError(f"unknown figure {kind!r}")
    except (ValueError, TypeError, FileNotFoundError) as e:
        print(f"hjr plot: error: {e}", file=sys.stderr)
        return 2
    out = plotting.save_figure(fig, args.out)
    print(out)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ground-truth", help="solve a <= 4-D system's BRT on a grid (hj_reachability)",
                       description="Solve the backward reachable tube on a grid and save it as "
                                   ".npz + .json. Needs: pip install 'hj-envs[ground-truth]'.")
    p.add_argument("system", help="registry name (see `hjr list`)")
    p.add_argument("--param", action="append", metavar="KEY=VALUE",
                   help="system parameter (JSON value), repeatable")
    p.add_argument("--grid", type=int, nargs="+", default=[101],
                   help="points per dimension: one int or one per dimension (default 101)")
    p.add_argument("--times", type=int, default=21, help="stored tau slices in [0, T] (21)")
    p.add_argument("--horizon", type=float, default=None, help="T (default: the system's)")
    p.add_argument("--accuracy", default="very_high",
                   choices=["low", "medium", "high", "very_high"])
    p.add_argument("--out", required=True, help="output .npz (the .json is written beside it)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_ground_truth)

    q = sub.add_parser("plot", help="the paper's figures as PNG",
                       description="Slices of learned / recovered / ground-truth BRTs, the 9-D "
                                   "minimum-distance histogram, rocket slices with trajectories.")
    q.add_argument("figure", choices=["dubins3d", "multivehicle", "histogram", "rocket"])
    q.add_argument("--learned", help="learned model (or any ground-truth .npz)")
    q.add_argument("--truth", help="ground-truth .npz")
    q.add_argument("--delta", type=float, help="recovered level delta")
    q.add_argument("--certificate", help="certificate JSON to read delta from")
    q.add_argument("--out", required=True, help="output PNG")
    q.add_argument("--resolution", type=int, default=201, help="points per slice axis")
    q.add_argument("--extent", type=float, help="dubins3d: show [-E, E]^2 (zoom)")
    q.add_argument("--title", help="figure title")
    q.add_argument("--xlim", type=float, nargs=2, metavar=("LO", "HI"),
                   help="multivehicle/rocket: zoom the horizontal axis")
    q.add_argument("--ylim", type=float, nargs=2, metavar=("LO", "HI"),
                   help="multivehicle/rocket: zoom the vertical axis")
    q.add_argument("--n", type=int, default=2000, help="trajectories per set (histogram)")
    q.add_argument("--n-trajectories", type=int, default=5, help="rocket trajectories per slice")
    q.add_argument("--dt", type=float, default=0.01, help="rollout step")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--device", default="cpu")
    q.set_defaults(func=_cmd_plot)
