"""Scoring trained value functions against the truth.

* :func:`analytic_error`: ``mean`` / ``max |V - V_true|`` over ``n`` uniform ``(x, tau)`` (for
  systems with a closed-form value, e.g. the single integrator).
* :func:`brt_scores`: IoU of the BRT ``{V(x, T) <= 0}`` and the false-safe fraction against a grid
  ground truth (:mod:`hj_envs.ground_truth`, :mod:`hj_envs.metrics`), Monte-Carlo over the domain.
* :func:`ground_truth`: solve (hj_reachability) and cache a grid ground truth.
* :func:`layout_scores`: for a parameterised system (a randomised layout), the BRT IoU and the
  false-safe fractions of the learned (and, given ``delta``, the recovered) set against each
  layout's own grid (:class:`hj_envs.slices.ParameterSlice`), over that layout's states.

``python -m training.evaluate RUN_DIR [--grid 101 | --truth GRID.npz] [--taus 0.5 1.0]
[--layouts 8 --layout-seed 0 --delta D]`` prints the scores of a run as JSON (``--truth``: a saved
``hjr ground-truth`` file, checked to be of the model's system; ``--taus``: also score the BRT at
those times-to-go; ``--layouts K``: a parameterised system's scores on ``K`` seeded random
layouts, each against its own grid of ``--grid`` points per dimension).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from hj_envs.system import ControlAffineSystem
from hj_envs.value import ValueFunction

__all__ = ["analytic_error", "brt_scores", "ground_truth", "layout_scores"]


def analytic_error(vf: ValueFunction, truth: ValueFunction, n: int = 10000, seed: int = 0
                   ) -> dict:
    """``{"mean", "max"}`` of ``|V - V_true|`` over ``n`` uniform states and ``tau ~ U(0, T)``
    (:func:`hj_envs.metrics.value_error`)."""
    from hj_envs.metrics import value_error  # noqa: PLC0415

    err = value_error(vf, truth, n_samples=n, seed=seed)
    return {"mean": err["mean_abs"], "max": err["max_abs"], "n": n, "seed": seed}


def ground_truth(system: ControlAffineSystem, grid_points: int = 101,
                 cache_dir: str | Path = "runs/ground-truth"):
    """A :class:`~hj_envs.ground_truth.GridValueFunction` for ``system`` (cached on disk)."""
    from hj_envs.ground_truth import load_ground_truth, solve

    name = f"{system.name}-{system.mode}-{grid_points}".replace("/", "-")
    fixed = getattr(system, "fixed", None)  # one layout of a parameterised system
    if fixed:
        name += "-" + "_".join(f"{k}{v:g}" for k, v in fixed.items())
    path = Path(cache_dir) / f"{name}.npz"
    if path.exists():
        gt = load_ground_truth(path)
        if gt.system.same_dynamics_as(system):
            return gt
    gt = solve(system, grid_points=grid_points, times=11)
    path.parent.mkdir(parents=True, exist_ok=True)
    gt.save(path)
    return gt


def brt_scores(vf: ValueFunction, truth: ValueFunction, n_samples: int = 200_000, seed: int = 0,
               tau: float | None = None) -> dict:
    """IoU / false-safe / false-unsafe at ``tau`` (default ``T``;
    :func:`hj_envs.metrics.compare_sets`)."""
    from hj_envs.metrics import compare_sets

    with torch.no_grad():
        res = compare_sets(vf, truth, n_samples=n_samples, seed=seed, tau=tau)
    return {"iou": res.iou, "false_safe": res.false_safe, "false_unsafe": res.false_unsafe,
            "learned_brt_fraction": res.learned_brt_fraction,
            "true_brt_fraction": res.true_brt_fraction, "n_samples": n_samples, "seed": seed,
            "tau": float(vf.system.horizon if tau is None else tau)}


def layout_scores(vf: ValueFunction, layouts: list[dict[str, float]], grid_points: int = 101,
                  n_samples: int = 200_000, seed: int = 0, delta: float | None = None,
                  cache_dir: str | Path | None = "runs/ground-truth") -> dict:
    """Scores of a parameterised system's value ``vf`` on each layout (a ``{name: value}`` of its
    parameter dimensions) against that layout's grid ground truth (solved, and cached under
    ``cache_dir`` unless None): ``{"layouts": [{layout, iou, false_safe, ...}], "mean_iou",
    "min_iou", "max_false_safe", ...}``. Per layout the states are ``n_samples`` uniform over
    the other dimensions; ``false_safe`` is a fraction of the layout's domain, and
    ``recovered_false_safe_of_set`` (with ``delta``) the fraction of the recovered safe set
    ``{V > delta}`` (avoid) that the grid puts in the BRT, the quantity a certificate's
    ``epsilon`` bounds."""
    from hj_envs.ground_truth import solve
    from hj_envs.metrics import compare_sets
    from hj_envs.slices import SlicedValueFunction

    rows = []
    for lay in layouts:
        sliced = SlicedValueFunction(vf, lay)
        if cache_dir is not None:
            truth = ground_truth(sliced.system, grid_points, cache_dir)
        else:
            truth = solve(sliced.system, grid_points=grid_points, times=11)
        with torch.no_grad():
            res = compare_sets(sliced, truth, delta=delta, n_samples=n_samples, seed=seed)
        row = {"layout": dict(lay), "iou": res.iou, "false_safe": res.false_safe,
               "false_unsafe": res.false_unsafe, "learned_safe_fraction": res.learned_fraction,
               "true_safe_fraction": res.true_fraction}
        if delta is not None:
            rf = res.recovered_fraction or 0.0
            row.update(recovered_fraction=rf, recovered_false_safe=res.recovered_false_safe,
                       recovered_false_safe_of_set=(res.recovered_false_safe / rf) if rf else 0.0)
        rows.append(row)
    ious = [r["iou"] for r in rows]
    out = {"layouts": rows, "mean_iou": sum(ious) / len(ious), "min_iou": min(ious),
           "max_false_safe": max(r["false_safe"] for r in rows), "grid_points": grid_points,
           "n_samples": n_samples, "seed": seed, "delta": delta}
    if delta is not None:
        out["max_recovered_false_safe_of_set"] = max(r["recovered_false_safe_of_set"]
                                                     for r in rows)
    return out


def main(argv: list[str] | None = None) -> int:
    from training.io import load_value_function

    p = argparse.ArgumentParser(description="score a trained value function")
    p.add_argument("path", help="run dir / model json")
    p.add_argument("--grid", type=int, default=101, help="ground-truth grid points per dim")
    p.add_argument("--truth", default=None, metavar="GRID.npz",
                   help="a saved ground truth (hjr ground-truth) instead of solving --grid")
    p.add_argument("--taus", type=float, nargs="*", default=[],
                   help="also score the BRT at these times-to-go")
    p.add_argument("--samples", type=int, default=200_000)
    p.add_argument("--layouts", type=int, default=0, metavar="K",
                   help="a parameterised system: score K seeded random layouts, each against "
                        "its own grid")
    p.add_argument("--layout-seed", type=int, default=0, help="seed of the --layouts draw")
    p.add_argument("--delta", type=float, default=None,
                   help="with --layouts: also score the recovered set {V > delta}")
    args = p.parse_args(argv)
    vf = load_value_function(args.path)
    out: dict = {"path": args.path, "train": vf.metadata.get("train", {}).get("step")}
    if vf.system.name == "single-integrator":
        from hj_envs.systems import analytic_value_function

        out["value_error"] = analytic_error(vf, analytic_value_function(vf.system))
    if args.truth:
        from hj_envs.ground_truth import load_ground_truth

        truth = load_ground_truth(args.truth)
        if not truth.system.same_dynamics_as(vf.system):
            p.error(f"--truth {args.truth} is for {truth.system.spec()}, the model for "
                    f"{vf.system.spec()}")
    elif args.layouts:
        from hj_envs.slices import random_layouts

        truth = None
        out["per_layout"] = layout_scores(vf, random_layouts(vf.system, args.layouts,
                                                             args.layout_seed),
                                          args.grid, args.samples, delta=args.delta)
    elif vf.system.state_dim <= 4:
        truth = ground_truth(vf.system, args.grid)
    else:
        truth = None
    if truth is not None:
        out["brt"] = brt_scores(vf, truth, args.samples)
        out["brt_at"] = [brt_scores(vf, truth, args.samples, tau=t) for t in args.taus]
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
