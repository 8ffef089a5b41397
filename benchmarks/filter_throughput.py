"""Filtered state-steps per second against the value network alone.

    python benchmarks/filter_throughput.py [--envs 1 64 1024 4096] [--steps 10] [--repeats 3]
        [--threads 1] [--modes switch smooth] [--out PATH] [--force]

Writes ``--out`` (default ``bench-results/filter_throughput.json``; an existing file is refused
unless ``--force``). The committed record: ``python benchmarks/filter_throughput.py --out
benchmarks/results/filter_throughput.json``.

For each model (the shipped ``dubins3d-avoid`` and ``multi-vehicle-collision`` with their
certificates, and an untrained 3 x 512 SIREN, ``training.random_value_function(dubins3d avoid,
width=512, depth=3, seed=0)``, with level 0) and each number of envs ``N``:

* ``filtered``: ``N * steps / t`` for ``steps`` calls of
  :class:`~safety_filter.VectorSafetyFilterWrapper`'s ``step`` on the native vector env (reset with
  seed 0, the greedy pursuit agent's actions; autoresets included): the env step, the look-ahead,
  the value queries and the backup, per mode;
* ``value_and_gradient``: ``N * steps / t`` for ``steps`` calls of
  ``vf.value_and_gradient(x [N, n], T)`` on the env's states (the network alone), in the same run;
* ``ratio = filtered / value_and_gradient`` (switch mode's one value query on all rows costs
  less than a value-and-gradient pass, so the ratio can exceed 1).

Each figure is the median of ``repeats`` timed repeats after one untimed warm-up call; the
network's and the modes' repeats are interleaved (a shared machine's load hits all alike). For
``N = 1`` it also times the single-env path: :class:`~safety_filter.SafetyFilterWrapper` against
the bare env (``gym.make``), steps per second (the single wrapper is switch mode only).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _output import add_force_argument, add_out_argument, check_new  # noqa: E402

import hj_envs  # noqa: E402,F401  (registers the env ids)
from hj_envs.systems import make_system  # noqa: E402
from safety_filter import SafetyFilterWrapper, VectorSafetyFilterWrapper  # noqa: E402
from safety_filter.evaluation.demo import pursuit_policy  # noqa: E402
from safety_filter.integrations.vector import vector_pursuit_policy  # noqa: E402
from safety_filter.trust.certificate import write_json_atomic  # noqa: E402
from safety_filter.trust.shipped import load_verified  # noqa: E402

ENV_IDS = {"dubins3d-avoid": "hj_envs/Dubins3DAvoid-v0",
           "multi-vehicle-collision": "hj_envs/MultiVehicleCollision-v0",
           "random-siren-3x512": "hj_envs/Dubins3DAvoid-v0"}
MARGIN = 0.02  # explicit, so the figures do not include the derived margin's sampling


def load(name: str):
    if name == "random-siren-3x512":
        from training import random_value_function  # noqa: PLC0415

        return random_value_function(make_system("dubins3d-avoid"), width=512, depth=3, seed=0), 0.0
    return load_verified(name)


def median_rate(fn, items: int, repeats: int) -> tuple[float, list[float]]:
    """``items / seconds`` of ``fn()``: the median over ``repeats`` timed calls after a warm-up."""
    fn()
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        rates.append(items / (time.perf_counter() - t0))
    return statistics.median(rates), rates


def vector_rates(name: str, vf, cert, n: int, steps: int, repeats: int, modes) -> dict:
    """One row of the table. The timed calls are interleaved (per repeat: the network alone, then
    each mode), so that a load change on a shared machine hits every column alike."""
    env_id = ENV_IDS[name]
    out: dict = {"envs": n}
    horizon = vf.system.horizon
    runs, envs = {}, {}
    for mode in modes:
        env = VectorSafetyFilterWrapper(
            gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point"), vf, cert,
            margin=MARGIN, mode=mode)
        policy = vector_pursuit_policy(env)
        obs = [env.reset(seed=0)[0]]

        def run(env=env, policy=policy, obs=obs):
            for _ in range(steps):
                obs[0] = env.step(policy(obs[0]))[0]

        runs[mode], envs[mode] = run, env
    states = torch.as_tensor(np.asarray(envs[modes[0]].unwrapped.states), dtype=torch.float32)

    def vg():
        for _ in range(steps):
            with torch.no_grad():
                vf.value_and_gradient(states, horizon)

    runs = {"value_and_gradient": vg, **runs}
    for fn in runs.values():  # warm-up
        fn()
    start = {m: (e.interventions, e.fallbacks, e.steps) for m, e in envs.items()}
    rates: dict = {k: [] for k in runs}
    for _ in range(repeats):
        for key, fn in runs.items():
            t0 = time.perf_counter()
            fn()
            rates[key].append(n * steps / (time.perf_counter() - t0))
    out["value_and_gradient"] = statistics.median(rates["value_and_gradient"])
    out["value_and_gradient_repeats"] = rates["value_and_gradient"]
    for mode, env in envs.items():
        done = max(env.steps - start[mode][2], 1)
        out[f"filtered_{mode}"] = statistics.median(rates[mode])
        out[f"filtered_{mode}_repeats"] = rates[mode]
        out[f"changed_fraction_{mode}"] = (env.interventions - start[mode][0]) / done
        out[f"fallback_fraction_{mode}"] = (env.fallbacks - start[mode][1]) / done
        out[f"ratio_{mode}"] = out[f"filtered_{mode}"] / out["value_and_gradient"]
    return out


def single_rates(name: str, vf, cert, steps: int, repeats: int) -> dict:
    env_id = ENV_IDS[name]
    res = {}
    for key, env in (("unfiltered", gym.make(env_id)),
                     ("filtered", SafetyFilterWrapper(gym.make(env_id), vf, cert,
                                                      margin=MARGIN))):
        policy = pursuit_policy(env)
        obs = [env.reset(seed=0)[0]]

        def run(env=env, policy=policy, obs=obs):
            for _ in range(steps):
                o, _, te, tr, _ = env.step(policy(obs[0]))
                obs[0] = env.reset()[0] if te or tr else o

        res[key], _ = median_rate(run, steps, repeats)
    res["ratio"] = res["filtered"] / res["unfiltered"]
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", type=int, nargs="+", default=[1, 64, 1024, 4096])
    p.add_argument("--steps", type=int, default=10, help="env steps per timed repeat")
    p.add_argument("--single-steps", type=int, default=200, help="single-env steps per repeat")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--modes", nargs="+", default=["switch", "smooth"],
                   choices=["switch", "smooth", "barrier"])
    p.add_argument("--models", nargs="+", default=list(ENV_IDS), choices=list(ENV_IDS))
    add_out_argument(p, "filter_throughput.json")
    add_force_argument(p)
    args = p.parse_args(argv)
    check_new(args.out, force=args.force)
    if min(args.envs) < 1 or args.steps < 1 or args.repeats < 1 or args.single_steps < 1:
        p.error("--envs, --steps, --single-steps and --repeats must be >= 1")
    torch.set_num_threads(args.threads)
    results = {"steps": args.steps, "single_steps": args.single_steps, "repeats": args.repeats,
               "torch_threads": args.threads, "device": "cpu", "margin": MARGIN,
               "platform": platform.platform(), "torch": torch.__version__,
               "agent": "greedy pursuit (safety_filter.integrations.vector.vector_pursuit_policy)",
               "models": {}}
    for name in args.models:
        vf, cert = load(name)
        rec = results["models"][name] = {"env_id": ENV_IDS[name], "vector": [], "single": None}
        for n in args.envs:
            row = vector_rates(name, vf, cert, n, args.steps, args.repeats, args.modes)
            rec["vector"].append(row)
            cells = "  ".join(f"{m} {row[f'filtered_{m}']:10.0f}/s ({row[f'ratio_{m}']:.0%})"
                              for m in args.modes)
            print(f"{name:24s} N={n:5d}  value+grad {row['value_and_gradient']:10.0f}/s  "
                  f"{cells}", flush=True)
        if 1 in args.envs:
            rec["single"] = s = single_rates(name, vf, cert, args.single_steps, args.repeats)
            print(f"{name:24s} single env: unfiltered {s['unfiltered']:.0f} steps/s, filtered "
                  f"{s['filtered']:.0f} steps/s ({s['ratio']:.0%})", flush=True)
    write_json_atomic(args.out, results)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
