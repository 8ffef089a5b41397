"""A reach agent behind the filter, from starts inside the certified reach set.

    python benchmarks/reach_filter_demo.py [--episodes 1000] [--seed 0] [--out PATH] [--force]

The task's own starts (``Dubins3DReach-v0``: uniform on most of the domain) mostly lie outside any
reach set, so no filter can make them reach the goal in time. Here every episode starts at a state
drawn uniformly from the certified reach set ``{V(x, T) < delta}`` of the shipped ``dubins3d-reach``
model (:func:`safety_filter.integrations.starts.sample_certified_starts`), and a random agent (uniform actions
in ``[-1, 1]``) drives without and with :class:`~safety_filter.SafetyFilterWrapper`. The figure
is how often the deadline is met, with a one-sided 95% Clopper-Pearson bound on the miss rate.
Writes ``--out`` (default ``bench-results/reach_filter_demo.json``; an existing file is refused
unless ``--force``). The committed record: ``python benchmarks/reach_filter_demo.py --out
benchmarks/results/reach_filter_demo.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from _output import add_force_argument, add_out_argument, check_new

import hj_envs  # noqa: F401 - registers the env ids
from safety_filter import SafetyFilterWrapper
from safety_filter.integrations.starts import in_certified_set, sample_certified_starts
from safety_filter.trust.shipped import load_verified
from safety_filter.verification.scenario import clopper_pearson_upper

ROOT = Path(__file__).resolve().parents[1]


def run(env: gym.Env, starts: np.ndarray, seed: int) -> dict:
    """Episodes of a seeded random agent from each start: reached, missed, filter interventions."""
    rng = np.random.default_rng(seed)
    reached = missed = active = steps = 0
    for i, x in enumerate(starts):
        env.reset(seed=seed + i, options={"state": x})
        while True:
            _, _, term, trunc, info = env.step(rng.uniform(-1, 1, 1).astype(np.float32))
            active += int(info.get("filter_active", False))
            steps += 1
            if term or trunc:
                break
        reached += bool(info.get("success"))
        missed += not info.get("success")
    return {"episodes": len(starts), "reached": reached, "missed": missed,
            "miss_rate_upper95": clopper_pearson_upper(missed, len(starts), 0.05),
            "intervention_rate": active / max(steps, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--margin", type=float, default=0.02)
    add_out_argument(ap, "reach_filter_demo.json")
    add_force_argument(ap)
    args = ap.parse_args()
    check_new(args.out, force=args.force)
    torch.set_num_threads(1)
    vf, cert = load_verified("dubins3d-reach")
    starts = sample_certified_starts(vf, cert, args.episodes, args.seed)
    task_env = gym.make("hj_envs/Dubins3DReach-v0")
    task_starts = np.array([task_env.reset(seed=args.seed + i)[0] for i in range(args.episodes)])
    out = {"model": "dubins3d-reach", "delta": cert["delta"], "margin": args.margin,
           "task_starts_in_certified_set": float(in_certified_set(vf, cert, task_starts).mean())}
    for label, env in (("random agent", gym.make("hj_envs/Dubins3DReach-v0")),
                       ("random agent + filter",
                        SafetyFilterWrapper(gym.make("hj_envs/Dubins3DReach-v0"), vf, cert,
                                            margin=args.margin))):
        t0 = time.perf_counter()
        r = run(env, starts, args.seed)
        r["seconds"] = time.perf_counter() - t0
        out[label] = r
        print(f"{label:24s} reached {r['reached']}/{r['episodes']}, missed {r['missed']} "
              f"(95% upper miss rate {r['miss_rate_upper95']:.2%}), interventions "
              f"{r['intervention_rate']:.1%}, {r['seconds']:.1f} s")
    print(f"the task's own starts in the certified reach set: "
          f"{out['task_starts_in_certified_set']:.1%}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
