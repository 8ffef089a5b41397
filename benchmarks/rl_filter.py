"""PPO on the native batched Dubins3D avoid env, with and without the batched safety filter.

    python benchmarks/rl_filter.py [--timesteps 50000] [--n-envs 16] [--seeds 0] [--margin 0.02]
        [--eval-episodes 256] [--threads 1] [--out benchmarks/results/rl_filter.json]

For each seed it trains SB3's PPO (``MlpPolicy``, SB3's defaults but ``n_steps = 2048 // n_envs``
steps per row and update) through :class:`safety_filter.sb3.NativeVecEnv` twice, bare and behind
the shipped verified ``dubins3d-avoid`` filter (same seed: the same policy initialisation and the
same start states row by row). It records, over the training episodes: episodes, failed episodes
(``cost > 0`` on some step), the filter's intervention rate (filtered steps / steps), the mean
return of the last 100 episodes, and the figures :class:`~safety_filter.sb3.SafetyStatsCallback`
logged. Then each final policy (deterministic) runs ``--eval-episodes`` first episodes from seed
``10_000 + seed`` bare and behind the filter: failures, successes and mean return.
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
sys.path.insert(0, str(ROOT))

import hj_envs  # noqa: E402,F401  (registers the env ids)
from safety_filter import VectorSafetyFilterWrapper  # noqa: E402
from safety_filter.certificate import write_json_atomic  # noqa: E402
from safety_filter.pretrained import load_verified  # noqa: E402
from safety_filter.rl import train_agent  # noqa: E402

ENV_ID = "hj_envs/Dubins3DAvoid-v0"


def evaluate(model, vf, cert, margin: float, n: int, seed: int, filtered: bool) -> dict:
    """Run ``n`` first episodes of the deterministic policy on the native vector env (row ``i``
    from seed ``seed + i``), bare or behind the filter: failures, successes, mean return."""
    venv = gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="vector_entry_point")
    if filtered:
        venv = VectorSafetyFilterWrapper(venv, vf, cert, margin=margin)
    obs, _ = venv.reset(seed=seed)
    alive = np.ones(n, dtype=bool)
    failed = np.zeros(n, dtype=bool)
    succeeded = np.zeros(n, dtype=bool)
    returns = np.zeros(n)
    active = steps = 0
    while alive.any():
        actions, _ = model.predict(obs, deterministic=True)
        obs, r, term, trunc, info = venv.step(np.asarray(actions, dtype=np.float32))
        returns += np.where(alive, r, 0.0)
        failed |= alive & (np.asarray(info["cost"]) > 0)
        succeeded |= alive & np.asarray(info["success"])
        if filtered:
            active += int((alive & info["filter_active"]).sum())
        steps += int(alive.sum())
        alive &= ~(np.asarray(term) | np.asarray(trunc))
    return {"episodes": n, "failures": int(failed.sum()), "successes": int(succeeded.sum()),
            "mean_return": float(returns.mean()), "intervention_rate": active / max(steps, 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--timesteps", type=int, default=50_000, help="PPO steps per run")
    p.add_argument("--n-envs", type=int, default=16, help="batched rows")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds (one pair each)")
    p.add_argument("--margin", type=float, default=0.02, help="filter margin (value units)")
    p.add_argument("--eval-episodes", type=int, default=256, help="evaluation episodes")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--out", default=str(ROOT / "benchmarks/results/rl_filter.json"))
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    vf, cert = load_verified("dubins3d-avoid")
    runs = []
    t_all = time.perf_counter()
    for seed in args.seeds:
        for filtered in (False, True):
            rep = train_agent(ENV_ID, "PPO", args.timesteps, seed,
                              vf if filtered else None, cert if filtered else None, args.margin,
                              progress_bar=False, n_envs=args.n_envs)
            eps = rep.episodes
            tail = eps[-100:]
            row = {
                "seed": seed, "filtered": filtered, "wall_s": round(rep.wall_s, 1),
                "training": {
                    "episodes": len(eps),
                    "failed_episodes": int(sum(e["cost"] > 0 for e in eps)),
                    "intervention_rate": sum(e["interventions"] for e in eps)
                    / max(sum(e["length"] for e in eps), 1),
                    "return_last100": float(np.mean([e["return"] for e in tail])),
                    "success_last100": float(np.mean([e["success"] for e in tail])),
                    "failure_rate_last100": float(np.mean([e["cost"] > 0 for e in tail])),
                    "logged": rep.safety,
                },
                "eval_bare": evaluate(rep.model, vf, cert, args.margin, args.eval_episodes,
                                      10_000 + seed, False),
                "eval_filtered": evaluate(rep.model, vf, cert, args.margin, args.eval_episodes,
                                          10_000 + seed, True),
            }
            tr = row["training"]
            print(f"seed {seed} {'filtered' if filtered else 'bare':8s}: {tr['episodes']} "
                  f"episodes, {tr['failed_episodes']} failed, interventions "
                  f"{tr['intervention_rate']:.3f}, return(last100) {tr['return_last100']:.1f}, "
                  f"eval bare/filtered failures {row['eval_bare']['failures']}/"
                  f"{row['eval_filtered']['failures']} of {args.eval_episodes}, "
                  f"{rep.wall_s:.0f}s", flush=True)
            runs.append(row)
    results = {
        "env": ENV_ID, "algo": "PPO (SB3 defaults, n_steps = 2048 // n_envs)",
        "timesteps": args.timesteps, "n_envs": args.n_envs, "margin": args.margin,
        "seeds": args.seeds, "eval_episodes": args.eval_episodes, "threads": args.threads,
        "total_wall_s": round(time.perf_counter() - t_all, 1),
        "machine": {"cpu": platform.processor() or platform.machine(),
                    "torch": torch.__version__, "python": platform.python_version()},
        "runs": runs,
    }
    write_json_atomic(args.out, results)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
