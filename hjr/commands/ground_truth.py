"""``hjr ground-truth`` and ``hjr plot``.

    hjr ground-truth dubins3d-avoid --grid 101 --times 21 --out gt/dubins3d-avoid-101.npz
    hjr ground-truth single-integrator --param dim=2 --grid 81 --out si2.npz
    hjr ground-truth --system my_module:MySystem --grid 51 --out mine.npz
    hjr plot dubins3d --truth gt/dubins3d-avoid-101.npz [--learned MODEL] [--delta D |
        --certificate CERT.json] --out docs/figures/dubins3d-avoid.png
    hjr plot multivehicle --learned MODEL --certificate CERT.json --out slices.png
    hjr plot histogram --learned MODEL --certificate CERT.json --n 2000 --out hist.png
    hjr plot rocket --learned MODEL --certificate CERT.json --out rocket.png
    hjr plot slices --learned MODEL --system my_module:MySystem --out mine.png
    hjr ground-truth dubins3d-layout --fix ox=0.1 --fix oy=0 --fix radius=0.25 --out lay.npz
    hjr plot slices --learned dubins3d-layout --fix ox=0.1 --fix oy=0 --fix radius=0.25 \
        --truth lay.npz --out layout.png

``--learned`` and ``--truth`` take anything ``hjr verify`` takes (a shipped name, a run directory,
a model file, a ground-truth ``.npz``); a certificate is checked (integrity and binding to
``--learned``) before its level is drawn. ``--fix NAME=VALUE`` holds a parameter dimension (a
layout's obstacle) at a value: the ground truth is then that layout's grid over the other
states, and the plot that layout's slices.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hjr.commands import add_command, add_progress_arguments
from hjr.errors import CLIError
from hjr.loading import (
    add_fix_argument,
    add_system_arguments,
    load_model,
    parse_fixed,
    parse_params,
    resolve_system,
    slice_model,
    system_from_args,
)

__all__ = ["register"]


def _cmd_ground_truth(args: argparse.Namespace) -> int:
    from hj_envs.ground_truth import GroundTruthUnavailableError, solve

    if args.system_name and args.system:
        raise CLIError("give the system once: as the positional SYSTEM or as --system")
    if not (args.system_name or args.system):
        raise CLIError("which system? give a registry name (see `hjr list`) or --system "
                       "module:Class")
    system = resolve_system(args.system_name or args.system, parse_params(args.param))
    fixed = parse_fixed(args.fix)
    if fixed:  # one layout of a parameterised system: a grid over the other states
        from hj_envs.slices import ParameterSlice

        try:
            system = ParameterSlice(system, fixed)
        except ValueError as e:
            raise CLIError(str(e)) from None
    try:
        grid = args.grid if len(args.grid) > 1 else args.grid[0]
        vf = solve(system, grid_points=grid, horizon=args.horizon, times=args.times,
                   accuracy=args.accuracy, progress_bar=args.progress)
    except GroundTruthUnavailableError as e:
        print(f"hjr ground-truth: {e}", file=sys.stderr)
        return 3
    npz, js = vf.save(args.out)
    frac = float((vf.values[-1] <= 0).mean())
    print(json.dumps({"out": str(npz), "metadata": str(js), "grid": list(vf.shape),
                      "taus": len(vf.taus), "solve_seconds": vf.metadata.get("solve_seconds"),
                      "brt_node_fraction": round(frac, 6), "sha256": vf.sha256()}, indent=1))
    return 0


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
            from safety_filter.trust.certificate import check_record

            return float(check_record(record, args.certificate, learned)["delta"])
        return float(record["delta"])  # a bare {"delta": ...} record
    return None


def _generic_slices(plotting, learned, truth, delta, args):
    """(x0, x1) slices of any system: three panels over x2 (low, centre, high) when the system has
    a third coordinate, else one panel."""
    vf = learned if learned is not None else truth
    if vf is None:
        raise CLIError("hjr plot slices needs --learned and/or --truth")
    system = vf.system
    if system.state_dim < 2:
        raise CLIError("hjr plot slices needs a system with at least two state coordinates")
    if system.state_dim > 2:
        lo, hi = float(system.domain_low[2]), float(system.domain_high[2])
        dim, values = 2, [lo + 0.1 * (hi - lo), 0.5 * (lo + hi), hi - 0.1 * (hi - lo)]
    else:
        dim, values = 0, [0.5 * (float(system.domain_low[0]) + float(system.domain_high[0]))]
    decorate = None
    fixed = getattr(system, "fixed", {})
    if system.name == "dubins3d-layout/slice" and {"ox", "oy", "radius"} <= set(fixed):
        from matplotlib.patches import Circle

        def decorate(ax):  # the layout's obstacle
            ax.add_patch(Circle((fixed["ox"], fixed["oy"]), fixed["radius"], fill=False,
                                color="tab:red", lw=1.2, ls="--"))
    return plotting.plot_brt_slices(system, 0, 1, dim, values, learned=learned, delta=delta,
                                    truth=truth, resolution=args.resolution, title=args.title,
                                    decorate=decorate,
                                    slice_label=None if dim else "slice", xlim=args.xlim,
                                    ylim=args.ylim)


def _cmd_plot(args: argparse.Namespace) -> int:
    from hj_envs import plotting

    system = system_from_args(args)
    learned = load_model(args.learned, args.device, system) if args.learned else None
    truth = load_model(args.truth, args.device, system) if args.truth else None
    fixed = parse_fixed(args.fix)
    if fixed:
        if args.figure != "slices":
            raise CLIError("--fix draws a slice of a parameterised system: use hjr plot slices")
        whole = learned
        learned = slice_model(learned, fixed) if learned is not None else None
        if truth is not None and truth.system.param_dims:  # a grid of the whole system
            truth = slice_model(truth, fixed)
        try:  # a certificate of this slice binds to the sliced model, a joint one to the whole
            delta = _delta(args, learned)
        except ValueError:
            delta = _delta(args, whole)
    else:
        delta = _delta(args, learned)
    kind = args.figure
    if kind == "dubins3d":
        fig = plotting.plot_dubins3d_slices(learned=learned, truth=truth, delta=delta,
                                            resolution=args.resolution, extent=args.extent,
                                            title=args.title)
    elif kind == "slices":
        fig = _generic_slices(plotting, learned, truth, delta, args)
    elif learned is None:
        raise CLIError(f"hjr plot {kind} needs --learned")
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
    out = plotting.save_figure(fig, args.out)
    print(out)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "ground-truth",
                    description="Solve the backward reachable tube on a grid and save it as "
                                ".npz + .json. Needs: pip install 'hj-envs[ground-truth]'.")
    p.add_argument("system_name", nargs="?", default=None, metavar="SYSTEM",
                   help="registry name (see `hjr list`) or module:Class")
    add_system_arguments(p)
    p.add_argument("--grid", type=int, nargs="+", default=[101],
                   help="points per dimension: one int or one per dimension (default 101)")
    p.add_argument("--times", type=int, default=21, help="stored tau slices in [0, T] (21)")
    p.add_argument("--horizon", type=float, default=None, help="T (default: the system's)")
    p.add_argument("--accuracy", default="very_high",
                   choices=["low", "medium", "high", "very_high"],
                   help="hj_reachability's spatial accuracy (default very_high)")
    p.add_argument("--out", required=True, help="output .npz (the .json is written beside it)")
    add_fix_argument(p, "the grid is of the other states, that layout's ground truth")
    add_progress_arguments(p)
    p.set_defaults(func=_cmd_ground_truth)

    q = add_command(sub, "plot",
                    description="Slices of learned / recovered / ground-truth BRTs, the 9-D "
                                "minimum-distance histogram, rocket slices with trajectories.")
    q.add_argument("figure", choices=["dubins3d", "multivehicle", "histogram", "rocket", "slices"],
                   help="which figure; 'slices' works for any system (x0-x1 panels)")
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
    q.add_argument("--seed", type=int, default=0, help="seed of sampled states and trajectories")
    add_fix_argument(q, "the slices figure draws that layout")
    add_system_arguments(q)
    q.add_argument("--device", default="cpu", help="torch device (default cpu)")
    q.set_defaults(func=_cmd_plot)
