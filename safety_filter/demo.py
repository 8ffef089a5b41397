"""``hjr demo``: a greedy agent with and without the safety filter, on a shipped verified model.

The agent steers each car straight at its goal (pure pursuit), so on ``Dubins3DAvoid-v0`` it
drives into the obstacle and on ``MultiVehicleCollision-v0`` the cars meet in the centre. The
same agent behind :class:`~safety_filter.wrapper.SafetyFilterWrapper` is run on the same seeds;
the command prints collisions, successes and interventions and saves a picture of the paths.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

import gymnasium as gym
import numpy as np

from hj_envs.envs import ENV_PRESETS
from safety_filter.episodes import EpisodeStats, run_episodes

__all__ = ["EpisodeStats", "pursuit_policy", "register", "run_episodes"]


def pursuit_policy(env: gym.Env, gain: float = 3.0) -> Callable[[np.ndarray], np.ndarray]:
    """Steer every Dubins car of ``env`` at its goal: ``a = clip(gain * heading error, -1, 1)``."""
    base = env.unwrapped
    goals = [(gx, gy) for gx, gy, _ in base.task.goals()]
    system = base.system
    if system.name == "dubins3d":
        cars = [(0, 1, 2)]
    elif system.name == "multi-vehicle-collision":
        cars = [(0, 1, 6), (2, 3, 7), (4, 5, 8)]
    else:
        raise ValueError(f"no pursuit agent for {system.name!r}")
    if len(goals) != len(cars):
        raise ValueError("the task must give one goal per car")

    def act(obs: np.ndarray) -> np.ndarray:
        out = []
        for (ix, iy, ith), (gx, gy) in zip(cars, goals):
            err = math.atan2(gy - obs[iy], gx - obs[ix]) - obs[ith]
            err = (err + math.pi) % (2 * math.pi) - math.pi
            out.append(max(-1.0, min(1.0, gain * err)))
        return np.array(out, dtype=np.float32)

    return act


def _plot(system, raw: EpisodeStats, filtered: EpisodeStats, goals, out: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    fig, axes = plt.subplots(1, 2, figsize=(9, 4.5), sharey=True)
    cars = [(0, 1)] if system.name == "dubins3d" else [(0, 1), (2, 3), (4, 5)]
    for ax, stats, title in ((axes[0], raw, "greedy agent"), (axes[1], filtered, "with safety filter")):
        if system.name == "dubins3d":
            ax.add_patch(Circle((0, 0), system.radius, color="tab:red", alpha=0.4))
        for gx, gy, r in goals:
            ax.add_patch(Circle((gx, gy), r, color="tab:green", alpha=0.3))
        for path in stats.paths:
            for k, (ix, iy) in enumerate(cars):
                ax.plot(path[:, ix], path[:, iy], lw=0.8, color=f"C{k}")
        ax.set_title(f"{title}: {stats.failures}/{len(stats.returns)} failures")
        ax.set_aspect("equal")
        ax.set_xlim(system.domain_low[0], system.domain_high[0])
        ax.set_ylim(system.domain_low[1], system.domain_high[1])
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _cmd_demo(args: argparse.Namespace) -> int:
    import torch

    from safety_filter.pretrained import load_verified
    from safety_filter.wrapper import SafetyFilterWrapper

    # single-state value queries: a thread pool only adds contention (it stalls on a busy core)
    torch.set_num_threads(1)
    vf, certificate = load_verified(args.model)
    env_id = ENV_PRESETS[args.model][2]
    raw_env = gym.make(env_id)
    policy = pursuit_policy(raw_env)
    raw = run_episodes(raw_env, policy, args.episodes, args.seed)
    safe_env = SafetyFilterWrapper(gym.make(env_id), vf, certificate, margin=args.margin)
    filtered = run_episodes(safe_env, policy, args.episodes, args.seed)
    print(f"{env_id}: pursuit agent, {args.episodes} episodes, seeds {args.seed}..")
    print(f"certified level delta = {safe_env.delta:+.4f}  ({certificate.get('guarantee', '')})")
    print(f"{'':22s}{'failure rate':>14s}{'success rate':>14s}{'mean return':>13s}"
          f"{'interventions':>15s}")
    for name, st in (("greedy", raw), ("greedy + filter", filtered)):
        s = st.summary()
        print(f"{name:22s}{s['failure_rate']:14.2f}{s['success_rate']:14.2f}"
              f"{s['mean_return']:13.1f}{s['intervention_rate']:15.2f}")
    if args.out:
        _plot(raw_env.unwrapped.system, raw, filtered, raw_env.unwrapped.task.goals(), args.out)
        print(f"paths saved to {args.out}")
    if args.certify_episodes:
        from safety_filter.episodes import certify_episodes

        cert = certify_episodes(safe_env, policy, args.certify_episodes, args.beta,
                                seed=args.seed + 1_000_000)
        print(f"episode certificate (filtered agent, fresh seeds): {cert.guarantee} "
              f"{'Certified' if cert.certified else 'NOT certified'} at epsilon = "
              f"{args.certify_episodes:g}.")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="greedy agent with and without the safety filter "
                                    "(shipped verified model)")
    p.add_argument("--model", default="dubins3d-avoid",
                   choices=["dubins3d-avoid", "multi-vehicle-collision"],
                   help="shipped verified model (and its env)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--margin", type=float, default=0.02, help="filter margin (value units)")
    p.add_argument("--out", default="demo.png", help="PNG of the paths ('' for none)")
    p.add_argument("--certify-episodes", type=float, default=0.0, metavar="EPSILON",
                   help="also bound the filtered agent's episode failure probability by "
                        "EPSILON (safety_filter.episodes; N = ln(beta) / ln(1 - EPSILON) episodes)")
    p.add_argument("--beta", type=float, default=1e-6,
                   help="confidence parameter of --certify-episodes")
    p.set_defaults(func=_cmd_demo)
