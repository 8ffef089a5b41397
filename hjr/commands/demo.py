"""``hjr demo``: a greedy agent with and without the safety filter, on a shipped verified model.

The agent steers each car straight at its goal (pure pursuit), so on ``Dubins3DAvoid-v0`` it
drives into the obstacle and on ``MultiVehicleCollision-v0`` the cars meet in the centre. The
same agent behind :class:`~safety_filter.wrapper.SafetyFilterWrapper` is run on the same seeds;
the command prints collisions, successes and interventions and saves a picture of the paths.
"""

from __future__ import annotations

import argparse

from hjr.errors import CLIError

DEMO_MODELS = ("dubins3d-avoid", "multi-vehicle-collision")


def _check_args(args: argparse.Namespace) -> None:
    if args.episodes < 1:
        raise CLIError(f"--episodes must be >= 1, got {args.episodes}")
    if args.margin < 0:
        raise CLIError(f"--margin must be >= 0, got {args.margin:g}")
    if args.certify_episodes and not 0 < args.certify_episodes < 1:
        raise CLIError(f"--certify-episodes is the episode failure level epsilon, in (0, 1); got "
                       f"{args.certify_episodes:g}")
    if not 0 < args.beta < 1:
        raise CLIError(f"--beta must be in (0, 1), got {args.beta:g}")


def _cmd_demo(args: argparse.Namespace) -> int:
    _check_args(args)
    import gymnasium as gym
    import torch

    from hj_envs.envs import ENV_PRESETS
    from safety_filter.demo import plot_demo, pursuit_policy, run_episodes
    from safety_filter.pretrained import load_verified
    from safety_filter.wrapper import SafetyFilterWrapper

    # single-state value queries: a thread pool only adds contention (it stalls on a busy core)
    torch.set_num_threads(1)
    vf, certificate = load_verified(args.model)
    env_id = ENV_PRESETS[args.model][2]
    raw_env = gym.make(env_id)
    policy = pursuit_policy(raw_env)
    raw = run_episodes(raw_env, policy, args.episodes, args.seed)
    band = False
    if args.band:
        from safety_filter.band import shipped_band

        band = (shipped_band(args.model, certificate, vf) or {}).get("band") or False
    safe_env = SafetyFilterWrapper(gym.make(env_id), vf, certificate, margin=args.margin,
                                   band=band)
    filtered = run_episodes(safe_env, policy, args.episodes, args.seed)
    print(f"{env_id}: pursuit agent, {args.episodes} episodes, seeds {args.seed}..")
    print(f"certified level delta = {certificate['delta']:+.4f}  "
          f"({certificate.get('guarantee', '')})")
    if band:
        print(f"band certificate: the filter switches at {safe_env.delta:+.4f} "
              f"(band-specific level; --no-band for the certified level)")
    print(f"{'':22s}{'failure rate':>14s}{'success rate':>14s}{'mean return':>13s}"
          f"{'interventions':>15s}")
    for name, st in (("greedy", raw), ("greedy + filter", filtered)):
        s = st.summary()
        print(f"{name:22s}{s['failure_rate']:14.2f}{s['success_rate']:14.2f}"
              f"{s['mean_return']:13.1f}{s['intervention_rate']:15.2f}")
    if args.out:
        plot_demo(raw_env.unwrapped.system, raw, filtered, raw_env.unwrapped.task.goals(),
                  args.out)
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
                                    "(shipped verified model)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="dubins3d-avoid", choices=DEMO_MODELS,
                   help="shipped verified model (and its env); default dubins3d-avoid")
    p.add_argument("--episodes", type=int, default=20, help="episodes per agent (default 20)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    p.add_argument("--margin", type=float, default=0.02, help="filter margin (value units)")
    p.add_argument("--band", action=argparse.BooleanOptionalAction, default=True,
                   help="use the shipped band certificate's level inside the band where it "
                        "raised it (default on)")
    p.add_argument("--out", default="demo.png", help="PNG of the paths ('' for none)")
    p.add_argument("--certify-episodes", type=float, default=0.0, metavar="EPSILON",
                   help="also bound the filtered agent's episode failure probability by "
                        "EPSILON in (0, 1) (N = ln(beta) / ln(1 - EPSILON) episodes)")
    p.add_argument("--beta", type=float, default=1e-6,
                   help="confidence parameter of --certify-episodes (default 1e-6)")
    p.set_defaults(func=_cmd_demo)
