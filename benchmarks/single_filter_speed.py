"""Single-env filtered steps per second: ``SafetyFilterWrapper`` on Dubins3D avoid.

    python benchmarks/single_filter_speed.py [--steps 2000] [--repeats 3] [--model dubins3d-avoid]
        [--wrapper-file PATH] [--core-path] [--label NAME] [--out PATH]

The demo's pursuit agent (the filter acts on part of the steps) runs ``--steps`` steps behind the
filter at margin 0.02 (episodes reset as they end, seed 0), on one torch thread; the best of
``--repeats`` runs is reported, with the bare env's rate for scale. ``--wrapper-file`` times the
``SafetyFilterWrapper`` class of another file (e.g. an earlier version from ``git show``);
``--core-path`` times the shell with every step through the batched core (``float_path=False``).
The results file (``--out``, default ``bench-results/single_filter_speed.json``) keeps one entry
per ``--label``: an existing file is updated, and the script says so. The committed record:
``--out benchmarks/results/single_filter_speed.json``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import sys
import time
from pathlib import Path

import gymnasium as gym
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _output import add_out_argument, say_updating  # noqa: E402

import hj_envs  # noqa: E402,F401  (registers the env ids)
from safety_filter.evaluation.demo import pursuit_policy  # noqa: E402
from safety_filter.trust.certificate import write_json_atomic  # noqa: E402
from safety_filter.trust.shipped import load_verified  # noqa: E402

IDS = {"dubins3d-avoid": "hj_envs/Dubins3DAvoid-v0", "dubins3d-reach": "hj_envs/Dubins3DReach-v0",
       "multi-vehicle-collision": "hj_envs/MultiVehicleCollision-v0"}


def rate(env: gym.Env, policy, steps: int) -> tuple[float, int]:
    """``(steps per second, filtered steps)`` over ``steps`` steps of ``policy``."""
    obs, _ = env.reset(seed=0)
    active = 0
    t0 = time.perf_counter()
    for _ in range(steps):
        obs, _, term, trunc, info = env.step(policy(obs))
        active += int(info.get("filter_active", False))
        if term or trunc:
            obs, _ = env.reset()
    return steps / (time.perf_counter() - t0), active


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=2000, help="steps per run")
    p.add_argument("--repeats", type=int, default=3, help="runs; the best is kept")
    p.add_argument("--model", default="dubins3d-avoid", choices=sorted(IDS), help="shipped model")
    p.add_argument("--wrapper-file", default=None, help="time this file's SafetyFilterWrapper")
    p.add_argument("--core-path", action="store_true",
                   help="SafetyFilterWrapper(float_path=False): every step through the core")
    p.add_argument("--label", default="current", help="name of this entry in the results")
    add_out_argument(p, "single_filter_speed.json", merges=True)
    args = p.parse_args()
    torch.set_num_threads(1)
    if args.wrapper_file:
        spec = importlib.util.spec_from_file_location("timed_wrapper", args.wrapper_file)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        wrapper = mod.SafetyFilterWrapper
    else:
        from safety_filter.integrations.wrapper import SafetyFilterWrapper as wrapper
    vf, cert = load_verified(args.model)
    bare = gym.make(IDS[args.model])
    policy = pursuit_policy(bare)
    kwargs = {"float_path": False} if args.core_path else {}
    safe = wrapper(gym.make(IDS[args.model]), vf, cert, margin=0.02, **kwargs)
    rate(safe, policy, 100)  # warm-up
    filtered = [rate(safe, policy, args.steps) for _ in range(args.repeats)]
    raw = [rate(bare, policy, args.steps)[0] for _ in range(args.repeats)]
    entry = {"model": args.model, "steps": args.steps, "repeats": args.repeats,
             "filtered_steps_per_s": round(max(r for r, _ in filtered), 1),
             "filtered_steps_per_s_all": [round(r, 1) for r, _ in filtered],
             "filtered_fraction": filtered[0][1] / args.steps,
             "bare_steps_per_s": round(max(raw), 1),
             "wrapper_file": args.wrapper_file or "safety_filter/integrations/wrapper.py",
             "float_path": not args.core_path,
             "machine": {"cpu": platform.processor() or platform.machine(),
                         "torch": torch.__version__, "threads": 1}}
    out = Path(args.out)
    say_updating(out)
    results = json.loads(out.read_text()) if out.is_file() else {}
    results[args.label] = entry
    write_json_atomic(out, results)
    print(json.dumps({args.label: entry}, indent=1))


if __name__ == "__main__":
    main()
