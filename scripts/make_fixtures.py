"""Regenerate the committed ground-truth fixtures under tests/fixtures/.

    python scripts/make_fixtures.py [--grid 51] [--times 6] [--out tests/fixtures]

Writes dubins3d-avoid-gt.npz/.json and dubins3d-reach-gt.npz/.json: the Dubins3D tube value
functions (T = 1, the paper's parameters) solved with hj_reachability at accuracy "very_high" on a
51^3 grid with 6 tau slices (tau = 0, 0.2, ..., 1), float32, compressed (about 1.3 MB
each; at this size 6 slices give the same rollout accuracy as 11). Needs the ground-truth extra.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from hj_envs.ground_truth import solve
from hj_envs.systems import make_system

FIXTURES = ("dubins3d-avoid", "dubins3d-reach")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=int, default=51, help="grid points per dimension")
    ap.add_argument("--times", type=int, default=6, help="stored tau slices in [0, T]")
    ap.add_argument("--accuracy", default="very_high", help="hj_reachability accuracy")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "tests" / "fixtures"))
    args = ap.parse_args(argv)
    for name in FIXTURES:
        system = make_system(name)
        vf = solve(system, grid_points=args.grid, times=args.times, accuracy=args.accuracy)
        npz, _ = vf.save(Path(args.out) / f"{name}-gt.npz")
        frac = float((vf.values[-1] <= 0).mean())
        print(f"{name}: grid {vf.shape}, {len(vf.taus)} slices, BRT node fraction {frac:.4f}, "
              f"{os.path.getsize(npz) / 1e6:.2f} MB -> {npz}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
