"""Behind the filter under a disturbance: thousands of episodes from certified starts, against
each kind of adversary, filtered and not.

For each row, the native vector env with ``--episodes`` rows starts every row in the certified
set (:func:`safety_filter.integrations.starts.sample_certified_starts`), runs the row's first
episode under a greedy agent that ignores the adversary, bare and behind
:class:`~safety_filter.VectorSafetyFilterWrapper` at its defaults (the derived margin; the
look-ahead passes only for the worst corner of the disturbance box), once per disturbance:

* ``random``: the env's seeded piecewise-constant uniform signal;
* ``value``: the best response to the row's own value network (``disturbance="adversarial"``);
* ``grid``: the best response to the game grid's value, the optimal adversary up to the grid.

The same runs from the task's own starts (``task_*`` keys; the pursuer ahead and closing, the
obstacle straight ahead) split the failures by whether the start lies in the certified set
(``failures_in``): the filter promises nothing from outside it. The ``taskin_*`` keys start every
row from the task's own start distribution conditioned on the certified set (rejection sampling;
``taskin_acceptance`` is the fraction kept): the certified starts where the greedy path meets the
adversary, so that the bare agent mostly fails and the filter has work to do.

Rows: ``windy-car`` (the shipped ``dubins3d-avoid-wind`` model and certificate, the demo's greedy
agent that steers at the goal behind the obstacle, grid ``runs/d3a-wind-gt101.npz`` made by
``hjr ground-truth dubins3d-avoid-wind --grid 101``); ``air3d`` (the shipped ``air3d`` model and
certificate, an evader that steers at its waypoint, grid ``runs/air3d-gt101.npz`` made by
``hjr ground-truth air3d --grid 101``); ``air3d-w128ad`` (the unshipped width-128 candidate in
``benchmarks/models/air3d-w128ad/`` with its own unsigned certificate, the same agent and grid).

    python benchmarks/disturbance_filter_demo.py --rows windy-car air3d   # bench-results/...
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _output import add_out_argument, merge_row  # noqa: E402


def _row(name: str):
    from safety_filter.trust.shipped import load_verified
    from safety_filter.verification.result import read_certificate
    from training.io import load_value_function

    if name == "windy-car":
        vf, cert = load_verified("dubins3d-avoid-wind")
        return vf, cert, "hj_envs/Dubins3DAvoidWind-v0", "runs/d3a-wind-gt101.npz"
    if name == "air3d":
        vf, cert = load_verified("air3d")
        return vf, cert, "hj_envs/Air3D-v0", "runs/air3d-gt101.npz"
    if name == "air3d-w128ad":  # the unshipped width-128 candidate and its own certificate
        vf = load_value_function(ROOT / "benchmarks/models/air3d-w128ad/model.json")
        cert = read_certificate(ROOT / "benchmarks/models/air3d-w128ad/certificate.json", vf)
        return vf, cert, "hj_envs/Air3D-v0", "runs/air3d-gt101.npz"
    # air3d-cpu: the unshipped cpu-preset network and its own certificate (earlier rows)
    vf = load_value_function(ROOT / "runs/air3d/model.json")
    cert = read_certificate(ROOT / "runs/air3d-cert.json", vf)
    return vf, cert, "hj_envs/Air3D-v0", "runs/air3d-gt101.npz"


def task_starts_in_set(env_id: str, vf, cert, n: int, seed: int) -> tuple[np.ndarray, float]:
    """``(starts [n, state_dim], acceptance)``: draws of the task's own start distribution
    (``task.sample_initial_state``, one generator seeded by ``seed``) kept where they lie in the
    certified set, in draw order, and the fraction kept."""
    from safety_filter.integrations.starts import in_certified_set

    task = gym.make(env_id).unwrapped.task
    rng = np.random.default_rng(seed)
    kept, drawn = [], 0
    while sum(len(k) for k in kept) < n:
        batch = np.stack([task.sample_initial_state(rng) for _ in range(n)])
        drawn += len(batch)
        kept.append(batch[in_certified_set(vf, cert, batch)])
    starts = np.concatenate(kept)
    return starts[:n], float(sum(len(k) for k in kept)) / drawn


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", nargs="+", default=["windy-car", "air3d"],
                   choices=["windy-car", "air3d", "air3d-cpu", "air3d-w128ad"])
    p.add_argument("--episodes", type=int, default=4096)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--plan-check", type=int, default=0,
                   help="the filter's plan_check (default 0, the filter's default)")
    p.add_argument("--kinds", nargs="+", default=["random", "value", "grid"],
                   choices=["random", "value", "grid"], help="adversaries to run")
    add_out_argument(p, "disturbance_filter_demo.json", merges=True)
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    import hj_envs  # noqa: F401  (registers the env ids)
    from hj_envs.ground_truth import load_ground_truth
    from safety_filter import VectorSafetyFilterWrapper
    from safety_filter.integrations.starts import in_certified_set, sample_certified_starts
    from safety_filter.integrations.vector import run_first_episodes, vector_pursuit_policy

    for name in args.rows:
        vf, cert, env_id, grid_path = _row(name)
        grid = load_ground_truth(ROOT / grid_path)
        starts = sample_certified_starts(vf, cert, args.episodes, args.seed)
        task_in, acceptance = task_starts_in_set(env_id, vf, cert, args.episodes, args.seed)
        rec = {"env_id": env_id, "episodes": args.episodes, "delta": float(cert["delta"]),
               "taskin_acceptance": acceptance, "plan_check": args.plan_check}
        for kind, kw in (("random", {"disturbance": "random"}),
                         ("value", {"disturbance": "adversarial",
                                    "disturbance_value_function": vf}),
                         ("grid", {"disturbance": "adversarial",
                                   "disturbance_value_function": grid})):
            if kind not in args.kinds:
                continue
            for filtered in (False, True):
                env = gym.make_vec(env_id, num_envs=args.episodes,
                                   vectorization_mode="vector_entry_point", **kw)
                if filtered:
                    env = VectorSafetyFilterWrapper(env, vf, cert, plan_check=args.plan_check)
                policy = vector_pursuit_policy(env)  # Air3D: the evader at its waypoint
                for where, options in (("", {"state": starts}), ("task_", None),
                                       ("taskin_", {"state": task_in})):
                    t0 = time.perf_counter()
                    res = run_first_episodes(env, policy, args.seed, options,
                                             lambda s, vf=vf, cert=cert: in_certified_set(vf, cert, s))
                    key = f"{where}{kind}_{'filtered' if filtered else 'unfiltered'}"
                    rec[key] = {k: res.get(k) for k in ("failures", "successes", "episodes",
                                                        "interventions", "starts_in",
                                                        "failures_in", "failures_out")}
                    rec[key].update(seconds=round(time.perf_counter() - t0, 2),
                                    margin=getattr(env, "margin", None))
                    print(f"{name} {key}: {res['failures']} failures ({res['failures_in']} from "
                          f"{res['starts_in']} certified starts), {res['successes']} successes "
                          f"of {res['episodes']} ({rec[key]['seconds']} s)", flush=True)
        merge_row(args.out, name, rec)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
