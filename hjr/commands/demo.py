"""``hjr demo``: an agent with and without the safety filter, on a shipped verified model.

Avoid models (dubins3d-avoid, multi-vehicle-collision, dubins3d-avoid-wind, air3d,
dubins3d-layout, cartpole, quadrotor2d, quadrotor2d-wind): the agent steers each car straight at
its goal (pure pursuit), so on
``Dubins3DAvoid-v0`` it drives into the obstacle (on ``Dubins3DAvoidRandomLayout-v0`` into each
episode's own obstacle), on ``MultiVehicleCollision-v0`` the cars meet in the centre, and on ``Air3D-v0`` the
evader flies at its waypoint, straight at the pursuer coming the other way, and on
``CartPoleSafe-v0`` the agent is the task's LQR set-point tracker, which tips the pole at the
set-point's first turn near the end of the track; on ``Quadrotor2DAvoid-v0`` it is the task's
cascaded PD controller, which flies straight at the goal through the obstacle (on
``Quadrotor2DAvoidWind-v0`` in a random gust of up to 0.3 m/s^2 per axis). The same agent behind
:class:`~safety_filter.integrations.wrapper.SafetyFilterWrapper` is run on the same seeds; the command prints
collisions, successes and interventions, splits the failures by whether the episode started
inside the certified set (the filter promises nothing from outside it), and saves a picture of
the paths.

Reach models (rocket-landing, dubins3d-reach): the agent ignores the goal: ``--agent random``
(default) draws uniform actions in [-1, 1]^m, i.e. uniform torques in [-250, 250] for the rocket,
seeded per episode; ``--agent zero`` does nothing (zero torque: the rocket falls freely). Behind
the filter, whenever the one-step look-ahead leaves the certified reach set {V < delta} the
value function's optimal reach control takes over. The table counts landings (goal reached in
time) and misses (deadline missed, or off the domain), and splits the misses by where the episode
started: inside the certified reach set (the filter's plan promises to reach the goal from there,
so a filtered miss from such a start is the filter's fault; with it, a one-sided 95%
Clopper-Pearson upper bound on that miss rate) or outside it (no filter can promise anything
there). ``--starts certified`` draws the starts uniformly from the certified set instead of the
task's start box.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hjr.commands import add_command
from hjr.errors import CLIError

AVOID_MODELS = ("dubins3d-avoid", "multi-vehicle-collision", "dubins3d-avoid-wind", "air3d",
                "dubins3d-layout", "cartpole", "quadrotor2d", "quadrotor2d-wind")
REACH_MODELS = ("rocket-landing", "dubins3d-reach")
DEMO_MODELS = AVOID_MODELS + REACH_MODELS


def _check_args(args: argparse.Namespace) -> None:
    if args.episodes < 1:
        raise CLIError(f"--episodes must be >= 1, got {args.episodes}")
    if args.margin is not None and not args.margin >= 0:
        raise CLIError(f"--margin must be >= 0, got {args.margin:g}")
    if args.certify_episodes and not 0 < args.certify_episodes < 1:
        raise CLIError(f"--certify-episodes is the episode failure level epsilon, in (0, 1); got "
                       f"{args.certify_episodes:g}")
    if not 0 < args.beta < 1:
        raise CLIError(f"--beta must be in (0, 1), got {args.beta:g}")
    if args.plan_check is not None and args.plan_check < 0:
        raise CLIError(f"--plan-check must be >= 0 (plan horizons simulated), got {args.plan_check}")
    if args.plan_check and args.model in REACH_MODELS:
        raise CLIError(f"--plan-check applies to the avoid models, not {args.model}")
    if args.model not in REACH_MODELS:
        for opt in ("agent", "starts"):
            if getattr(args, opt) is not None:
                raise CLIError(f"--{opt} applies to the reach models ({', '.join(REACH_MODELS)}), "
                               f"not {args.model}")
    if args.out and Path(args.out).exists() and not args.force:
        raise CLIError(f"{args.out} exists; not overwriting it (give another --out, --out '' for "
                       "no picture, or --force to replace it)")


def _cmd_demo(args: argparse.Namespace) -> int:
    _check_args(args)
    import torch

    from hj_envs.envs import ENV_PRESETS
    from safety_filter.trust.shipped import load_verified

    # single-state value queries: a thread pool only adds contention (it stalls on a busy core)
    torch.set_num_threads(1)
    vf, certificate = load_verified(args.model)
    env_id = ENV_PRESETS[args.model][2]
    if args.model in REACH_MODELS:
        return _demo_reach(args, vf, certificate, env_id)
    return _demo_avoid(args, vf, certificate, env_id)


def filtered_env(args: argparse.Namespace, env_id: str, vf, certificate):
    """The demo's filtered env: :class:`~safety_filter.integrations.wrapper.SafetyFilterWrapper` at
    the defaults every filter entry point shares (derived margin, the certificate's band or its
    shipped band file, switch mode), changed only by ``--margin``, ``--no-band`` and
    ``--plan-check`` when given."""
    import gymnasium as gym

    from safety_filter.integrations.wrapper import SafetyFilterWrapper

    return SafetyFilterWrapper(gym.make(env_id, **_env_kwargs(args)), vf, certificate,
                               margin=args.margin, band=None if args.band else False,
                               plan_check=args.plan_check)


def _env_kwargs(args: argparse.Namespace) -> dict:
    """``gym.make`` arguments: ``--disturbance`` when given (the env's default otherwise)."""
    return {} if args.disturbance is None else {"disturbance": args.disturbance}


def _print_margin(safe_env) -> None:
    how = ("given by --margin" if safe_env.margin_source == "explicit"
           else "derived: the largest one-step value change")
    print(f"filter margin {safe_env.margin:.4g} ({how})")


def _certify(args: argparse.Namespace, safe_env, policy) -> None:
    from safety_filter.evaluation.episodes import certify_episodes

    cert = certify_episodes(safe_env, policy, args.certify_episodes, args.beta,
                            seed=args.seed + 1_000_000)
    print(f"episode certificate (filtered agent, fresh seeds): {cert.guarantee} "
          f"{'Certified' if cert.certified else 'NOT certified'} at epsilon = "
          f"{args.certify_episodes:g}.")


def _demo_avoid(args: argparse.Namespace, vf, certificate, env_id: str) -> int:
    import gymnasium as gym

    from safety_filter.evaluation.demo import plot_demo, pursuit_policy, run_episodes

    raw_env = gym.make(env_id, **_env_kwargs(args))
    policy = pursuit_policy(raw_env)
    raw = run_episodes(raw_env, policy, args.episodes, args.seed)
    safe_env = filtered_env(args, env_id, vf, certificate)
    band = safe_env.band_delta is not None
    filtered = run_episodes(safe_env, policy, args.episodes, args.seed)
    dist = raw_env.unwrapped.disturbance
    agent = {"air3d": "evader agent (steers at its waypoint, ignores the pursuer)",
             "cartpole": "LQR set-point tracker (chases a set-point near the track's ends)",
             "quadrotor2d": "PD goal tracker (flies straight at the goal, blind to the obstacle)"
             }.get(raw_env.unwrapped.system.name, "pursuit agent")
    print(f"{env_id}: {agent}, {args.episodes} episodes, seeds {args.seed}.."
          + ("" if dist is None else f", disturbance {dist.describe()}"))
    print(f"certified level delta = {certificate['delta']:+.4f}  "
          f"({certificate.get('guarantee', '')})")
    if band:
        print(f"band certificate: the filter switches at {safe_env.delta:+.4f} "
              f"(band-specific level; --no-band for the certified level)")
    _print_margin(safe_env)
    print(f"{'':22s}{'failure rate':>14s}{'success rate':>14s}{'mean return':>13s}"
          f"{'interventions':>15s}")
    for name, st in (("greedy", raw), ("greedy + filter", filtered)):
        s = st.summary()
        print(f"{name:22s}{s['failure_rate']:14.2f}{s['success_rate']:14.2f}"
              f"{s['mean_return']:13.1f}{s['intervention_rate']:15.2f}")
    _print_certified_split(vf, float(safe_env.delta), raw, filtered)
    if args.out:
        plot_demo(raw_env.unwrapped.system, raw, filtered, raw_env.unwrapped.task.goals(),
                  args.out)
        print(f"paths saved to {args.out}")
    if args.certify_episodes:
        _certify(args, safe_env, policy)
    return 0


def _print_certified_split(vf, level: float, raw, filtered) -> None:
    """Failures split by where the episode started: inside the certified set the filter promises
    safety (with a one-sided 95% Clopper-Pearson bound on the filtered failure rate there)."""
    import numpy as np

    from safety_filter.integrations.starts import in_certified_set
    from safety_filter.verification.scenario import clopper_pearson_upper

    n = vf.system.state_dim
    inside = in_certified_set(vf, level, np.stack([s[:n] for s in raw.starts]))
    n_in = int(inside.sum())
    f_raw = sum(f and i for f, i in zip(raw.failed, inside))
    f_filt = sum(f and i for f, i in zip(filtered.failed, inside))
    print(f"starts in the certified set {{V(x, T) > {level:+.4f}}}: {n_in}/{len(inside)}; "
          f"failures from them: {f_raw} unfiltered, {f_filt} filtered"
          + (f" (95% upper bound on the filtered rate: "
             f"{clopper_pearson_upper(f_filt, n_in, 0.05):.3g})" if n_in else ""))
    out_raw, out_filt = raw.failures - f_raw, filtered.failures - f_filt
    if out_raw or out_filt:
        print(f"failures from other starts (no filter promises anything there): {out_raw} "
              f"unfiltered, {out_filt} filtered")


def _demo_reach(args: argparse.Namespace, vf, certificate, env_id: str) -> int:
    import time

    import gymnasium as gym
    import numpy as np

    from safety_filter.evaluation.demo import REACH_AGENTS, plot_reach_demo, run_reach_episodes
    from safety_filter.integrations.starts import in_certified_set, sample_certified_starts
    from safety_filter.verification.scenario import clopper_pearson_upper

    safe_env = filtered_env(args, env_id, vf, certificate)
    band = safe_env.band_delta is not None
    level = float(safe_env.delta)  # the level the filter switches at (band-specific with a band)

    def classify(state: np.ndarray) -> bool:
        return bool(in_certified_set(vf, level, np.asarray(state)[None])[0])

    starts_kind = args.starts or "task"
    starts = (sample_certified_starts(vf, level, args.episodes, args.seed)
              if starts_kind == "certified" else None)
    agent_name = args.agent or "random"
    raw_env = gym.make(env_id)
    agent = REACH_AGENTS[agent_name](raw_env.action_space, args.seed)
    t0 = time.perf_counter()
    raw = run_reach_episodes(raw_env, agent, args.episodes, args.seed, classify=classify,
                             starts=starts)
    t1 = time.perf_counter()
    filtered = run_reach_episodes(safe_env, agent, args.episodes, args.seed, classify=classify,
                                  starts=starts)
    t2 = time.perf_counter()
    what = ("uniform actions in [-1, 1]^m, seeded per episode" if agent_name == "random"
            else "action 0 on every step")
    where = ("uniform on the certified reach set" if starts_kind == "certified"
             else "the task's start distribution")
    print(f"{env_id}: {agent_name} agent ({what}), {args.episodes} episodes, seeds "
          f"{args.seed}.., starts from {where}")
    print(f"certified level delta = {certificate['delta']:+.4f}  "
          f"({certificate.get('guarantee', '')})")
    if band and level != float(certificate["delta"]):
        print(f"band certificate: the filter switches at {level:+.4f} (band-specific level; "
              f"--no-band for the certified level); starts are classified at that level")
    _print_margin(safe_env)
    n_cert = sum(filtered.certified)
    print(f"starts in the certified reach set {{V(x, T) < {level:+.4f}}}: {n_cert}/{args.episodes}")
    print(f"{'':18s}{'landed':>8s}{'missed':>8s}{'deadline':>10s}{'off domain':>12s}"
          f"{'missed from starts:':>21s}{'interventions':>15s}")
    print(f"{'':18s}{'':8s}{'':8s}{'':10s}{'':12s}{'certified':>11s}{'other':>10s}")
    for name, rec in ((agent_name, raw), (f"{agent_name} + filter", filtered)):
        s = rec.summary()
        print(f"{name:18s}{s['landed']:8d}{s['missed']:8d}{s['missed_deadline']:10d}"
              f"{s['left_domain']:12d}{s['missed_from_certified']:11d}"
              f"{s['missed_from_other']:10d}{s['intervention_rate']:15.2f}")
    fs = filtered.summary()
    if n_cert:
        ub = clopper_pearson_upper(fs["missed_from_certified"], n_cert, 0.05)
        print(f"filtered misses from certified starts: {fs['missed_from_certified']}/{n_cert}; "
              f"95% upper bound on that miss rate (one-sided Clopper-Pearson): {ub:.3g}")
        off = sum(m and c for m, c in zip(filtered.left_domain, filtered.certified))
        if off:
            print(f"  {off} of them left the domain: the certificate's rollouts do not stop at "
                  f"the domain's boundary, the env ends the episode there (a miss)")
    else:
        print("filtered misses from certified starts: no start in the certified set, so no "
              "bound on that miss rate (--starts certified draws starts from it)")
    print(f"time: {t1 - t0:.1f} s unfiltered, {t2 - t1:.1f} s filtered "
          f"({args.episodes} episodes each)")
    if args.out:
        plot_reach_demo(raw_env.unwrapped.system, raw, filtered, args.out,
                        labels=(f"{agent_name} agent", f"{agent_name} agent + safety filter"))
        print(f"paths saved to {args.out}")
    if args.certify_episodes:
        _certify(args, safe_env, REACH_AGENTS[agent_name](raw_env.action_space,
                                                         args.seed + 1_000_000))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "demo", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="dubins3d-avoid", choices=DEMO_MODELS,
                   help="shipped verified model (and its env); default dubins3d-avoid")
    p.add_argument("--disturbance", default=None,
                   choices=("none", "random", "adversarial", "pursuit"),
                   help="models with a disturbance input (dubins3d-avoid-wind, air3d, "
                        "quadrotor2d-wind): the env's "
                        "disturbance (default the env's own: random for the wind, pursuit for "
                        "Air3D; adversarial: the best response to the shipped model)")
    p.add_argument("--agent", default=None, choices=("random", "zero"),
                   help="reach models: the agent behind the filter, random (uniform actions in "
                        "[-1, 1]^m, seeded; default) or zero (do nothing)")
    p.add_argument("--starts", default=None, choices=("task", "certified"),
                   help="reach models: starts from the task's start distribution (default) or "
                        "uniform on the certified reach set")
    p.add_argument("--episodes", type=int, default=20, help="episodes per agent (default 20)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    p.add_argument("--margin", type=float, default=None,
                   help="filter margin in value units (default: derived, the model's largest "
                        "one-step value change, as every filter entry point defaults to)")
    p.add_argument("--band", action=argparse.BooleanOptionalAction, default=True,
                   help="use the shipped band certificate's level inside the band where it "
                        "raised it (default on)")
    p.add_argument("--plan-check", type=int, default=None, metavar="H",
                   help="avoid models: simulate each backup plan for H horizons ahead of it and "
                        "rescue the rows whose plan fails (default: the filter's, 2 for avoid "
                        "models; 0: off)")
    p.add_argument("--out", default="demo.png",
                   help="PNG of the paths (default demo.png; '' for none; an existing file is "
                        "refused unless --force)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out")
    p.add_argument("--certify-episodes", type=float, default=0.0, metavar="EPSILON",
                   help="also bound the filtered agent's episode failure probability by "
                        "EPSILON in (0, 1) (N = ln(beta) / ln(1 - EPSILON) episodes)")
    p.add_argument("--beta", type=float, default=1e-6,
                   help="confidence parameter of --certify-episodes (default 1e-6)")
    p.set_defaults(func=_cmd_demo)
