"""``hjr rl``: train a stable-baselines3 agent with and/or without the safety filter.

    hjr rl dubins3d-avoid --compare --timesteps 20000 --out runs/rl-d3a
    hjr rl hj_envs/MultiVehicleCollision-v0 --algo SAC --timesteps 5000
    hjr rl dubins3d-avoid --n-envs 16 --compare --timesteps 200000 --out runs/rl-d3a-16

``--n-envs K`` (K > 1) trains on the native batched env (one torch step for all K rows, the
batched filter core; :class:`safety_filter.integrations.sb3.NativeVecEnv`); ``--n-envs 1`` on one Gymnasium
env
behind ``SafetyFilterWrapper``. Either way SB3's logger gets the filter's intervention rate, the
cost rate and the failed episodes (``safety/...``; TensorBoard under ``--out`` when installed).

The filter uses the shipped verified model of the env's system (``--model`` to name another
shipped model, a run directory or a model file, with ``--certificate``). Under ``--out`` each run
keeps its trained model (``<label>/model.zip``), a CSV of its training episodes
(``<label>/episodes.csv``), TensorBoard logs named by run (``tensorboard/unfiltered_1``,
``tensorboard/filtered_1``; ``tensorboard`` comes with the ``rl`` extra) and ``summary.json``
(``timesteps`` requested, ``timesteps_run`` run: SB3 learns in whole rollouts, so it rounds the
request up, and says so first). Ctrl-C or SIGTERM saves the model and episodes so far. Needs the
``rl`` extra.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path

from hjr.commands import add_command, add_progress_arguments
from hjr.errors import CLIError

ALGOS = ("PPO", "SAC")


def _resolve_env(name: str) -> tuple[str, str | None]:
    """``(env id, preset name or None)`` for a preset name or a registered hj_envs env id."""
    import gymnasium as gym

    import hj_envs  # noqa: F401 - registers the ids
    from hj_envs.envs import ENV_PRESETS

    if name in ENV_PRESETS:
        return ENV_PRESETS[name][2], name
    for preset, (_, _, env_id) in ENV_PRESETS.items():
        if env_id == name:
            return env_id, preset
    if name in gym.registry and name.startswith("hj_envs/"):
        return name, None
    known = ", ".join(sorted(ENV_PRESETS)) + "; ids " + ", ".join(
        sorted(v[2] for v in ENV_PRESETS.values()))
    raise CLIError(f"unknown env {name!r}; known presets: {known}")


def _filter_model(args: argparse.Namespace, preset: str | None):
    """``(value function, certificate)`` for the filter, matched to the env."""
    from safety_filter.trust.shipped import load_verified, verified_names

    model = args.model or preset
    if args.certificate:
        from hjr.loading import load_model
        from safety_filter.trust.certificate import read_certificate

        if not args.model:
            raise CLIError("--certificate needs --model (the model it was issued for)")
        vf = load_model(args.model)
        return vf, read_certificate(args.certificate, vf)
    if model not in verified_names():
        from hjr.loading import describe_shipped

        if args.model:
            raise CLIError(f"--model {args.model} is not a shipped verified model, so it needs "
                           "--certificate CERT.json (its certificate: hjr verify "
                           f"{args.model} --out CERT.json); shipped: {describe_shipped()}")
        raise CLIError(f"no shipped verified model for {args.env!r}; shipped: "
                       f"{describe_shipped()} (or give --model MODEL --certificate CERT.json)")
    return load_verified(model)


def _check_args(args: argparse.Namespace) -> None:
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        raise CLIError("hjr rl needs stable-baselines3: pip install 'hj-envs[rl]'") from None
    if args.timesteps < 1:
        raise CLIError(f"--timesteps must be >= 1, got {args.timesteps}")
    if args.margin is not None and not args.margin >= 0:
        raise CLIError(f"--margin must be >= 0, got {args.margin:g}")
    if args.n_envs < 1:
        raise CLIError(f"--n-envs must be >= 1, got {args.n_envs}")
    if not args.override_penalty >= 0:
        raise CLIError(f"--override-penalty must be >= 0, got {args.override_penalty:g}")
    if args.replay_action == "applied" and args.algo != "SAC":
        raise CLIError("--replay-action applied is for SAC (an off-policy learner); PPO keeps no "
                       "replay buffer")
    if args.replay_action == "applied" and args.no_filter:
        raise CLIError("--replay-action applied needs the filter; drop --no-filter")
    if args.compare and args.no_filter:
        raise CLIError("--compare already runs without the filter; drop --no-filter")


def _save(rep, out: Path | None, label: str) -> dict:
    s = rep.summary()
    if out is not None:
        d = out / label
        d.mkdir(parents=True, exist_ok=True)
        rep.model.save(d / "model.zip")
        rep.write_episodes_csv(d / "episodes.csv")
        s = {**s, "model": str(d / "model.zip"), "episodes_csv": str(d / "episodes.csv")}
    return {"label": label, "env": rep.env_id, "algo": rep.algo, "seed": rep.seed,
            "timesteps": rep.timesteps, "timesteps_run": rep.steps_run, "filtered": rep.filtered,
            "interrupted": rep.interrupted,
            **s}


def _cmd_rl(args: argparse.Namespace) -> int:
    _check_args(args)
    env_id, preset = _resolve_env(args.env)
    runs = [False, True] if args.compare else [not args.no_filter]
    vf = cert = None
    if any(runs):
        vf, cert = _filter_model(args, preset)
    from hj_envs.cpu import set_threads
    from safety_filter.evaluation.rl import AgentInterrupted, planned_timesteps, train_agent

    set_threads(args.threads)
    out = Path(args.out) if args.out else None
    tb = None
    if out is not None and importlib.util.find_spec("tensorboard") is not None:
        tb = str(out / "tensorboard")
    print(f"{env_id}: {args.algo}, {args.timesteps} steps, seed {args.seed}, "
          f"{args.n_envs} env{'s' if args.n_envs > 1 else ''}")
    steps, unit = planned_timesteps(args.algo, args.timesteps, args.n_envs)
    if steps is not None and steps != args.timesteps:
        what = "n_steps x n_envs" if args.algo == "PPO" else "train_freq x n_envs"
        print(f"requested {args.timesteps} steps, SB3 will run {steps} (a multiple of {what} = "
              f"{unit}: SB3 collects whole rounds of that many steps)")
    rows = []
    for with_filter in runs:
        label = "filtered" if with_filter else "unfiltered"
        try:
            rep = train_agent(env_id, args.algo, args.timesteps, args.seed,
                              vf if with_filter else None, cert, args.margin,
                              tensorboard_log=tb, progress_bar=None if args.progress else False,
                              n_envs=args.n_envs,
                              replay_action=args.replay_action if with_filter else "agent",
                              override_penalty=args.override_penalty if with_filter else 0.0,
                              tb_log_name=label)
        except AgentInterrupted as e:
            rows.append(_save(e.report, out, label))
            where = f"; model and episodes so far saved under {out}" if out else ""
            print(f"hjr rl: interrupted after {len(e.report.episodes)} episodes{where}",
                  file=sys.stderr)
            if out is not None:
                (out / "summary.json").write_text(json.dumps(rows, indent=1))
            return 130
        row = _save(rep, out, label)
        rows.append(row)
        print(f"  {label:12s} episodes {row['episodes']:5d}  failed {row['failed_episodes']:5d} "
              f"({row['failure_rate']:.1%})  return(last20) {row['return_last20']:7.1f}  "
              f"success(last20) {row['success_last20']:.0%}  interventions "
              f"{row['intervention_rate']:.1%}  {row['wall_s']:.0f}s")
        if "episodes_from_certified_starts" in row:
            print(f"  {'':12s} from starts inside the certified set: "
                  f"{row['failed_from_certified_starts']} of "
                  f"{row['episodes_from_certified_starts']} failed; from the other starts "
                  f"(no filter can help there): {row['failed_from_other_starts']} of "
                  f"{row['episodes_from_other_starts']}")
    if out is not None:
        (out / "summary.json").write_text(json.dumps(rows, indent=1))
        print(f"models, episode CSVs and summary.json under {out}"
              + (" (TensorBoard logs in tensorboard/)" if tb else ""))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "rl", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("env", nargs="?", default="dubins3d-avoid",
                   help="env preset name (dubins3d-avoid, ...) or hj_envs env id")
    p.add_argument("--algo", default="PPO", choices=ALGOS, help="SB3 algorithm (default PPO)")
    p.add_argument("--timesteps", type=int, default=20_000, help="training steps (20000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the agent and the env")
    p.add_argument("--model", default=None,
                   help="the filter's model (default: the env's shipped verified model)")
    p.add_argument("--certificate", default=None,
                   help="certificate of --model when it is not a shipped model")
    p.add_argument("--margin", type=float, default=None,
                   help="filter margin in value units (default: derived, the model's largest "
                        "one-step value change, as every filter entry point defaults to)")
    p.add_argument("--n-envs", type=int, default=1,
                   help="parallel envs; > 1 trains on the native batched env with the batched "
                        "filter (default 1: one Gymnasium env)")
    p.add_argument("--replay-action", default="agent", choices=("agent", "applied"),
                   help="what SAC's replay buffer stores for a filtered step: the agent's "
                        "proposal (default, SB3's behaviour) or the action the env executed")
    p.add_argument("--override-penalty", type=float, default=0.0,
                   help="subtract this from the learner's reward on every filtered step "
                        "(default 0: off; episode returns stay the env's)")
    p.add_argument("--compare", action="store_true", help="run without and with the filter")
    p.add_argument("--no-filter", action="store_true", help="train without the filter only")
    p.add_argument("--out", default=None,
                   help="keep models, episode CSVs, summary.json (and TensorBoard logs) here")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: auto)")
    add_progress_arguments(p)
    p.set_defaults(func=_cmd_rl)
