"""Does the default filter keep its promise for the whole episode? Every shipped model, thousands
of episodes from certified starts, several agents, before (no plan checks) and at the defaults
(plan checks two horizons ahead of each plan, :mod:`safety_filter.filtering.ahead`).

    python benchmarks/episode_promise.py [--episodes 4096] [--models ...] [--agents ...]
        [--latency-envs 16] [--latency-steps 300] [--out PATH]

For each shipped model whose preset is an env, it draws ``--episodes`` starts uniformly on the
certified set (:func:`safety_filter.integrations.starts.sample_certified_starts`, seed 0) and runs
each row's first episode in the native vector env behind
:class:`~safety_filter.VectorSafetyFilterWrapper`, once per agent:

* ``zero``: the action 0 on every step (a do-nothing agent);
* ``random``: uniform actions in ``[-1, 1]`` (seeded);
* ``greedy``: the task's greedy agent where there is one (the Dubins avoid cars and the 9-D env:
  the demo's pursuit agent, :func:`safety_filter.integrations.vector.vector_pursuit_policy`;
  Air3D: the evader that steers at its waypoint and ignores the pursuer); none for the reach
  tasks (no goal besides the target).

Deterministic avoid models run at ``plan_check=0`` (``before``: the filter without plan checks,
the default until this benchmark) and at the defaults (``defaults``); reach models and
disturbance systems at the defaults only (no plan checks by default: a reach plan runs to the
deadline; a disturbance system's check is synchronous against the whole plan adversary
family). Disturbance envs run with their own disturbance (Air3D: the pursuit disturbance; the
windy car: the seeded random wind). It records failures (avoid: an episode with ``cost > 0``;
reach: a missed deadline or an exit), the filter's counters (interventions, restarts, expired
plan steps, rescues, unsafe plans), the shadow counts and the wall time, and, per deterministic
avoid model, the filter's latency per step on ``--latency-envs`` rows under the random agent at
both settings (the per-step cost an RL run pays).

Rows merge into ``--out`` (default ``bench-results/episode_promise.json``) as they finish. The
committed record: ``python benchmarks/episode_promise.py --out
benchmarks/results/episode_promise.json``.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _output import add_out_argument, merge_row, say_updating  # noqa: E402

import hj_envs  # noqa: E402,F401  (registers the env ids)
from safety_filter import VectorSafetyFilterWrapper, clopper_pearson_upper  # noqa: E402
from safety_filter.evaluation.promise import PROMISE_AGENTS, episode_agent  # noqa: E402
from safety_filter.integrations.starts import sample_certified_starts  # noqa: E402
from safety_filter.integrations.vector import run_first_episodes  # noqa: E402
from safety_filter.trust.shipped import load_verified  # noqa: E402

#: shipped model -> env id
MODELS = {
    "dubins3d-avoid": "hj_envs/Dubins3DAvoid-v0",
    "multi-vehicle-collision": "hj_envs/MultiVehicleCollision-v0",
    "dubins3d-avoid-wind": "hj_envs/Dubins3DAvoidWind-v0",
    "air3d": "hj_envs/Air3D-v0",
    "dubins3d-reach": "hj_envs/Dubins3DReach-v0",
    "rocket-landing": "hj_envs/RocketLanding-v0",
    "cartpole": "hj_envs/CartPoleSafe-v0",
    "quadrotor2d": "hj_envs/Quadrotor2DAvoid-v0",
    "quadrotor2d-wind": "hj_envs/Quadrotor2DAvoidWind-v0",
}
AGENTS = PROMISE_AGENTS


def episodes_row(name: str, env_id: str, starts: np.ndarray, kind: str, vf, cert,
                 plan_check: int | None) -> dict | None:
    env = VectorSafetyFilterWrapper(
        gym.make_vec(env_id, num_envs=len(starts), vectorization_mode="vector_entry_point"),
        vf, cert, plan_check=plan_check)
    policy = episode_agent(kind, env)
    if policy is None:
        return None
    t0 = time.perf_counter()
    out = run_first_episodes(env, policy, 0, {"state": starts})
    seconds = time.perf_counter() - t0
    k, n = out["failures"], out["episodes"]
    row = {key: out[key] for key in ("episodes", "failures", "successes", "interventions",
                                      "restarts", "expired_steps", "rescues", "unsafe_plans",
                                      "row_steps")}
    row.update(failure_rows=out["failed_rows"], failure_steps=out["failure_step"],
               failure_upper_95=clopper_pearson_upper(k, n, 0.05), seconds=round(seconds, 2),
               plan_check=env.filter.plan_check, plan_pace=env.filter.plan_pace,
               margin=env.margin, filter_delta=env.filter.delta)
    if env.filter.plan_check and env.filter._corners is None:
        row["shadow_counts"] = dict(env.filter.shadow_counts)
    return row


def latency(env_id: str, vf, cert, plan_check: int | None, n: int, steps: int) -> dict:
    """Median ms per filtered vector step (``n`` rows, the random agent, from the env's own
    starts, autoresets included), and the plain env's for comparison."""
    out = {}
    for key, wrap in (("env_ms", False), ("filtered_ms", True)):
        venv = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point")
        env = VectorSafetyFilterWrapper(venv, vf, cert, plan_check=plan_check) if wrap else venv
        rng = np.random.default_rng(0)
        env.reset(seed=0)
        m = env.single_action_space.shape[0]
        times = []
        for _ in range(steps):
            a = rng.uniform(-1, 1, (n, m)).astype(np.float32)
            t0 = time.perf_counter()
            env.step(a)
            times.append(time.perf_counter() - t0)
        out[key] = round(1e3 * float(np.median(times)), 3)
        out[key.replace("_ms", "_mean_ms")] = round(1e3 * float(np.mean(times)), 3)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=4096)
    p.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    p.add_argument("--agents", nargs="+", default=list(AGENTS), choices=list(AGENTS))
    p.add_argument("--latency-envs", type=int, default=16)
    p.add_argument("--latency-steps", type=int, default=300)
    p.add_argument("--threads", type=int, default=1)
    add_out_argument(p, "episode_promise.json", merges=True)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    say_updating(args.out)
    merge_row(args.out, "_meta", {"episodes": args.episodes, "torch_threads": args.threads,
                                   "platform": platform.platform(), "torch": torch.__version__,
                                   "starts": "sample_certified_starts(seed=0)"})
    for name in args.models:
        env_id = MODELS[name]
        vf, cert = load_verified(name)
        mode = vf.system.mode
        starts = sample_certified_starts(vf, cert, args.episodes, 0)
        checked = mode == "avoid" and vf.system.disturbance_set is None  # plan checks by default
        settings = {"before": 0, "defaults": None} if checked else {"defaults": None}
        rec: dict = {"env_id": env_id, "mode": mode}
        for kind in args.agents:
            for label, pc in settings.items():
                row = episodes_row(name, env_id, starts, kind, vf, cert, pc)
                if row is None:
                    continue
                rec[f"{kind}_{label}"] = row
                print(f"{name:24s} {kind:7s} {label:9s} failures {row['failures']:4d}/"
                      f"{row['episodes']}  rescues {row['rescues']:4d} unsafe "
                      f"{row['unsafe_plans']:4d} restarts {row['restarts']:5d} expired "
                      f"{row['expired_steps']:5d}  {row['seconds']:7.1f} s", flush=True)
                merge_row(args.out, name, rec)
        if checked and args.latency_envs:
            for label, pc in settings.items():
                rec[f"latency_{label}"] = lat = latency(env_id, vf, cert, pc, args.latency_envs,
                                                        args.latency_steps)
                print(f"{name:24s} latency {label:9s} {lat}", flush=True)
            merge_row(args.out, name, rec)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
