"""Env throughput: single-env steps/s (through ``gym.make``, wrappers included) and vector-env
state-steps/s, for every registered id, with CartPole-v1 as the classic-control reference.

    python benchmarks/env_throughput.py [--num-envs 4096] [--steps 20000] [--repeats 5]

Prints medians over ``--repeats`` timed runs (vector env: of the per-step times) measured in this
one process (the machine is shared and noisy: compare ratios within a run, not across runs).
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

import hj_envs  # noqa: F401
from hj_envs.envs import ENV_PRESETS


def single_env_rate(env_id: str, steps: int) -> float:
    env = gym.make(env_id)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = [a.astype(env.action_space.dtype) for a in
               rng.uniform(-1, 1, size=(steps,) + env.action_space.shape)] \
        if isinstance(env.action_space, gym.spaces.Box) else \
        [env.action_space.sample() for _ in range(steps)]
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def vector_env_rate(env_id: str, num_envs: int, steps: int) -> float:
    venv = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(8, num_envs, venv.single_action_space.shape[0]))
    venv.step(actions[0])
    times = []
    for k in range(steps):  # per-step times (autoresets included); the median resists noise
        t0 = time.perf_counter()
        venv.step(actions[k % 8])
        times.append(time.perf_counter() - t0)
    return num_envs / statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num-envs", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=20000, help="single-env steps per timed run")
    ap.add_argument("--vector-steps", type=int, default=50, help="vector steps per timed run")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0,
                    help="torch intra-op threads (0: torch's default). On a busy machine use 1: "
                         "the thread pool stalls when another process holds the other core")
    args = ap.parse_args()
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)

    ids = [env_id for _, _, env_id in ENV_PRESETS.values()]
    ref = statistics.median(single_env_rate("CartPole-v1", args.steps) for _ in range(args.repeats))
    print(f"{'env id':36s} {'single steps/s':>15s} {'vs CartPole':>12s} "
          f"{'vector state-steps/s':>22s}")
    print(f"{'CartPole-v1 (reference)':36s} {ref:15,.0f} {1.0:12.2f} {'-':>22s}")
    for env_id in ids:
        single = statistics.median(single_env_rate(env_id, args.steps) for _ in range(args.repeats))
        vec = statistics.median(vector_env_rate(env_id, args.num_envs, args.vector_steps)
                                for _ in range(args.repeats))
        print(f"{env_id:36s} {single:15,.0f} {single / ref:12.2f} {vec:22,.0f}")
    print(f"(medians of {args.repeats} runs; vector env at {args.num_envs} envs, RK4)")


if __name__ == "__main__":
    main()
