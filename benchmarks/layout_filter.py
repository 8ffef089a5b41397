"""Randomised layouts end to end: per-layout accuracy, the joint certificate against each
layout's grid, and the filter on thousands of episodes that each draw their own layout.

    python benchmarks/layout_filter.py [--model dubins3d-layout] [--layouts 8] [--layout-seed 0]
        [--grid 101] [--samples 200000] [--episodes 4096] [--seed 0] [--threads 1]
        [--out PATH] [--force]

The committed record: ``python benchmarks/layout_filter.py --out
benchmarks/results/layout_filter.json``. For the shipped verified model (``--model``, a name of
``hjr list``) of ``dubins3d-layout`` it measures

* ``accuracy``: on ``--layouts`` seeded random layouts (:func:`hj_envs.slices.random_layouts`),
  the BRT IoU of the learned value against each layout's own ``--grid``-point 3-D grid
  (:func:`training.evaluate.layout_scores`), and, at the certificate's ``delta``, the fraction
  of each layout's recovered safe set that its grid puts in the BRT (the quantity the joint
  certificate's ``epsilon`` bounds on average over layouts);
* ``certified_share``: the volume fraction of the learned safe set ``{V > 0}`` that the
  recovered set ``{V > delta}`` keeps, over states and layouts drawn together (``--samples``
  uniform states of the whole domain);
* ``episodes``: ``--episodes`` rows of the native vector env, row ``i`` reset from seed
  ``seed + i`` (each its own layout and start), run to the end of the first episode under the
  greedy agent (:func:`safety_filter.integrations.vector.vector_pursuit_policy`) bare and behind
  :class:`~safety_filter.VectorSafetyFilterWrapper` at its defaults: collisions, successes,
  interventions, starts inside the certified set (:func:`safety_filter.integrations.starts
  .in_certified_set`), and collisions from inside and outside it.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _output import add_force_argument, add_out_argument, check_new  # noqa: E402

ENV_ID = "hj_envs/Dubins3DAvoidRandomLayout-v0"


def certified_share(vf, delta: float, n: int, seed: int) -> dict:
    """``vol{V > delta} / vol{V > 0}`` over ``n`` uniform states of the whole (joint) domain."""
    import torch

    from hj_envs.metrics import sample_batches

    learned = kept = 0
    T = float(vf.system.horizon)
    with torch.no_grad():
        for x in sample_batches(vf.system, n, seed):
            v = vf.value(x, T)
            learned += int((v > 0).sum())
            kept += int((v > delta).sum())
    return {"samples": n, "seed": seed, "learned_fraction": learned / n,
            "recovered_fraction": kept / n, "share": kept / learned if learned else 0.0}


def episodes(vf, certificate, n: int, seed: int) -> dict:
    """Greedy first episodes of ``n`` rows, bare and behind the filter at its defaults."""
    import gymnasium as gym
    import numpy as np

    import hj_envs  # noqa: F401  (registers the env ids)
    from safety_filter import VectorSafetyFilterWrapper
    from safety_filter.integrations.starts import in_certified_set
    from safety_filter.integrations.vector import run_first_episodes, vector_pursuit_policy

    out: dict = {"episodes": n, "seed": seed}
    starts = None
    for arm in ("bare", "filtered"):
        venv = gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="vector_entry_point")
        env = venv if arm == "bare" else VectorSafetyFilterWrapper(venv, vf, certificate)
        policy = vector_pursuit_policy(env)
        t0 = time.perf_counter()
        res = run_first_episodes(env, policy, seed)
        if starts is None:  # the rows' first states (the same seeds give the same starts)
            probe = gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="vector_entry_point")
            probe.reset(seed=seed)
            starts = probe.unwrapped.states
            inside = in_certified_set(vf, certificate, starts)
            out["starts_in_certified_set"] = int(inside.sum())
        failed = np.zeros(n, dtype=bool)
        failed[list(res["failed_rows"])] = True
        row = {"failures": int(res["failures"]), "successes": int(res["successes"]),
               "failures_in": int((failed & inside).sum()),
               "failures_out": int((failed & ~inside).sum()),
               "seconds": round(time.perf_counter() - t0, 2)}
        for key in ("interventions", "row_steps", "mean_change", "rescues", "unsafe_plans",
                    "restarts", "expired_steps"):
            if key in res:
                row[key] = res[key] if isinstance(res[key], float) else int(res[key])
        out[arm] = row
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="dubins3d-layout", help="shipped verified model name")
    p.add_argument("--layouts", type=int, default=8)
    p.add_argument("--layout-seed", type=int, default=0)
    p.add_argument("--grid", type=int, default=101, help="grid points per dimension per layout")
    p.add_argument("--samples", type=int, default=200_000)
    p.add_argument("--episodes", type=int, default=4096)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    add_out_argument(p, "layout_filter.json")
    add_force_argument(p)
    args = p.parse_args(argv)
    check_new(args.out, force=args.force)
    out_path = Path(args.out)
    import torch

    from hj_envs.slices import random_layouts
    from safety_filter.trust.shipped import load_verified
    from training.evaluate import layout_scores

    torch.set_num_threads(args.threads)
    vf, cert = load_verified(args.model)
    delta = float(cert["delta"])
    t0 = time.perf_counter()
    lays = random_layouts(vf.system, args.layouts, args.layout_seed)
    record = {
        "command": "python benchmarks/layout_filter.py " + " ".join(sys.argv[1:] if argv is None
                                                                   else argv),
        "model": args.model, "delta": delta, "epsilon": cert["epsilon"], "beta": cert["beta"],
        "machine": {"cpu": platform.processor() or platform.machine(), "threads": args.threads},
        "accuracy": layout_scores(vf, lays, args.grid, args.samples, args.layout_seed,
                                  delta=delta),
    }
    record["accuracy_seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps({k: record["accuracy"][k] for k in ("mean_iou", "min_iou",
                                                          "max_recovered_false_safe_of_set")}))
    record["certified_share"] = certified_share(vf, delta, args.samples, args.seed)
    print(json.dumps(record["certified_share"]))
    record["episodes"] = episodes(vf, cert, args.episodes, args.seed)
    print(json.dumps(record["episodes"]))
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {out_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
