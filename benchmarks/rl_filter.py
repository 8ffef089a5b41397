"""SB3 PPO and SAC on the native batched avoid envs, with and without the batched safety filter.

    python benchmarks/rl_filter.py [--algos ppo sac] [--envs dubins3d-avoid multi-vehicle-collision]
        [--seeds 0 1 2] [--ppo-timesteps 250000] [--sac-timesteps 100000] [--sac-train-freq 1]
        [--sac-gradient-steps 1] [--n-envs 16] [--margin M] [--eval-episodes 256]
        [--threads 1] [--resume] [--out PATH] [--figures DIR] [--force]

Writes ``--out`` (default ``bench-results/rl_filter.json``; an existing file is refused unless
``--resume`` continues it or ``--force`` replaces it) and PNGs in ``--figures`` (default
``bench-results``). The committed record: ``python benchmarks/rl_filter.py --out
benchmarks/results/rl_filter.json --figures docs/figures``.

``--envs`` names shipped verified models (:func:`safety_filter.trust.shipped.load_verified`) whose
preset is also an env: ``dubins3d-avoid`` (``hj_envs/Dubins3DAvoid-v0``, 3-D) and
``multi-vehicle-collision`` (``hj_envs/MultiVehicleCollision-v0``, 9-D), ``dubins3d-avoid-wind``
and ``air3d`` (the disturbance envs, under their own disturbance), the reach envs
``dubins3d-reach`` and ``rocket-landing`` (a failure there is a missed deadline or an exit), and
``dubins3d-layout`` (``hj_envs/Dubins3DAvoidRandomLayout-v0``: a new obstacle every episode, so
the evaluation episodes' layouts are unseen in training), ``cartpole``
(``hj_envs/CartPoleSafe-v0``, the set-point tracking task) and ``quadrotor2d``
(``hj_envs/Quadrotor2DAvoid-v0``, the goal past the obstacle; ``quadrotor2d-wind``,
``hj_envs/Quadrotor2DAvoidWind-v0``, the same in a random gust). For
each env, algorithm
and seed it trains an SB3 agent (``MlpPolicy``) through :class:`safety_filter.integrations.sb3.NativeVecEnv`
(``--n-envs`` rows, row ``i`` seeded ``seed + i``) with :func:`safety_filter.evaluation.rl.train_agent`
twice, bare and behind the shipped filter (same seed: the same initialisation and the same start
states row by row). PPO: SB3's defaults but ``n_steps = 2048 // n_envs``. SAC: SB3's defaults but
``train_freq`` / ``gradient_steps`` from the flags (counted in vector steps, i.e. one update of
``gradient_steps`` batches per ``train_freq * n_envs`` env steps); filtered SAC stores the action
the env executed (``replay_action="applied"``,
:class:`~safety_filter.integrations.sb3.AppliedActionReplayBuffer`).

Per run it records, over the training episodes: episodes, failed episodes (``cost > 0`` on some
step), the filter's intervention rate (filtered steps / steps), the mean return of the last 100
episodes, the figures :class:`~safety_filter.integrations.sb3.SafetyStatsCallback` logged, and a learning
curve
(at ``--curve-points`` evenly spaced timesteps: mean return of the last 100 finished episodes,
cumulative episodes and cumulative failed episodes, from a callback that stamps each finished
episode with the learner's ``num_timesteps``). Then the final deterministic policy runs
``--eval-episodes`` first episodes from seed ``10_000 + seed`` bare and behind the filter:
failures, successes, mean return, intervention rate (and, behind the filter, from
``--certified-episodes`` starts uniform on the certified set: ``eval_certified``), and where the
episodes go against the
filter's levels (``visits``: for the successful and for all episodes, the fraction that enters the
set where the default filter intervenes, ``V(x, T) <= level + margin``, and the one that leaves
the certified set, ``V(x, T) <= delta-hat``, with the median share of their steps there and the
median of each episode's lowest value): where a bare agent's successes need states the
certified set does not hold, no filter of that set keeps them. The filter runs at its defaults
(derived margin, band level, plan checks) unless ``--margin`` is given. Filtered runs also count the episodes
(training and evaluation) that started inside the certified set and the failures from them: the
filter promises safety only from there.

The JSON is rewritten after every run (``"complete": false`` until the last), so a stopped
benchmark keeps what finished; ``--resume`` skips the runs already in ``--out``. At the end (and
from whatever runs exist) it writes a markdown table (printed, and in the JSON as ``"table"``) and
one PNG per env and algorithm, ``<figures>/rl_filter_<env>_<algo>.png``: the return of the last
100 episodes and the cumulative failed training episodes against timesteps, mean over seeds with
min-max shading, bare vs filtered.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _output import add_force_argument, add_out_argument, check_new, default_out  # noqa: E402

import hj_envs  # noqa: E402,F401  (registers the env ids)
from hj_envs.envs.presets import ENV_PRESETS  # noqa: E402
from safety_filter import VectorSafetyFilterWrapper  # noqa: E402
from safety_filter.evaluation.metrics import learning_curve as curve_of  # noqa: E402
from safety_filter.evaluation.rl import train_agent  # noqa: E402
from safety_filter.evaluation.suite_report import plot_band  # noqa: E402
from safety_filter.integrations.starts import (  # noqa: E402
    in_certified_set,
    sample_certified_starts,
)
from safety_filter.integrations.vector import run_first_episodes  # noqa: E402
from safety_filter.trust.certificate import write_json_atomic  # noqa: E402
from safety_filter.trust.shipped import load_verified  # noqa: E402

ENV_NAMES = ("dubins3d-avoid", "multi-vehicle-collision", "dubins3d-avoid-wind", "air3d",
             "dubins3d-reach", "rocket-landing", "dubins3d-layout", "cartpole",
             "quadrotor2d", "quadrotor2d-wind")


class EpisodeStamps(BaseCallback):
    """Per finished episode (SB3's ``infos[i]["episode"]``): the learner's ``num_timesteps`` at
    its end, its return, whether it failed (``cost > 0``) and its filtered steps."""

    def __init__(self):
        super().__init__()
        self.t: list[int] = []
        self.ret: list[float] = []
        self.failed: list[bool] = []
        self.interventions: list[int] = []

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            ep = info.get("episode")
            if ep is not None:
                self.t.append(int(self.num_timesteps))
                self.ret.append(float(ep["r"]))
                self.failed.append(float(ep.get("cost", 0.0)) > 0)
                self.interventions.append(int(ep.get("interventions", 0)))
        return True


def learning_curve(stamps: EpisodeStamps, timesteps: int, points: int) -> dict:
    """At ``points`` evenly spaced timesteps: mean return of the last 100 episodes finished by
    then (NaN before the first), cumulative episodes and cumulative failed episodes
    (:func:`safety_filter.evaluation.metrics.learning_curve`)."""
    return curve_of(stamps.t, stamps.ret, stamps.failed, timesteps, points)


def _levels(env) -> tuple[float, float, float]:
    """(filter level, margin, delta-hat) of a :class:`VectorSafetyFilterWrapper`."""
    return float(env.filter.delta), float(env.margin), float(env.filter.certified_delta)


def _visits(mins: np.ndarray, below_pass: np.ndarray, below_delta: np.ndarray,
            lengths: np.ndarray, rows: np.ndarray) -> dict:
    """Where the episodes ``rows`` (bool ``[n]``) go against the filter's levels."""
    k = int(rows.sum())
    if not k:
        return {"episodes": 0}
    steps = np.maximum(lengths[rows], 1)
    return {"episodes": k,
            "enter_intervention_set": float((below_pass[rows] > 0).mean()),
            "leave_certified_set": float((below_delta[rows] > 0).mean()),
            "median_share_steps_intervention_set": float(np.median(below_pass[rows] / steps)),
            "median_share_steps_outside_certified": float(np.median(below_delta[rows] / steps)),
            "median_min_value": float(np.median(mins[rows]))}


def evaluate(env_id: str, model, vf, cert, margin: float | None, n: int, seed: int,
             filtered: bool) -> dict:
    """Run ``n`` first episodes of the deterministic policy on the native vector env (row ``i``
    from seed ``seed + i``), bare or behind the filter: failures, successes, mean return,
    intervention rate, how many starts (and failures from them) lie in the certified set, and
    ``visits`` (module docstring) against the default filter's levels."""
    T = float(vf.system.horizon)
    venv = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point")
    wrapped = VectorSafetyFilterWrapper(venv, vf, cert, margin=margin)
    level, used_margin, delta = _levels(wrapped)  # the levels the visits are measured against
    if filtered:
        venv = wrapped
    obs, _ = venv.reset(seed=seed)
    mins = np.full(n, np.inf)
    below_pass = np.zeros(n, dtype=np.int64)
    below_delta = np.zeros(n, dtype=np.int64)
    lengths = np.zeros(n, dtype=np.int64)
    certified = np.asarray(in_certified_set(vf, cert, venv.unwrapped.states), dtype=bool)
    alive = np.ones(n, dtype=bool)
    failed = np.zeros(n, dtype=bool)
    succeeded = np.zeros(n, dtype=bool)
    returns = np.zeros(n)
    active = steps = 0
    while alive.any():
        with torch.no_grad():
            v = vf.value(torch.as_tensor(venv.unwrapped.states, dtype=torch.float32), T).numpy()
        mins = np.where(alive, np.minimum(mins, v), mins)
        below_pass += alive & (v <= level + used_margin)
        below_delta += alive & (v <= delta)
        lengths += alive
        actions, _ = model.predict(obs, deterministic=True)
        obs, r, term, trunc, info = venv.step(np.asarray(actions, dtype=np.float32))
        returns += np.where(alive, r, 0.0)
        failed |= alive & (np.asarray(info["cost"]) > 0)
        succeeded |= alive & np.asarray(info["success"])
        if filtered:
            active += int((alive & info["filter_active"]).sum())
        steps += int(alive.sum())
        alive &= ~(np.asarray(term) | np.asarray(trunc))
    venv.close()
    return {"episodes": n, "failures": int(failed.sum()), "successes": int(succeeded.sum()),
            "mean_return": float(returns.mean()), "intervention_rate": active / max(steps, 1),
            "certified_starts": int(certified.sum()),
            "failures_from_certified_starts": int((failed & certified).sum()),
            "levels": {"filter_level": level, "margin": used_margin, "delta_hat": delta},
            "visits": {"successful": _visits(mins, below_pass, below_delta, lengths, succeeded),
                       "all": _visits(mins, below_pass, below_delta, lengths,
                                      np.ones(n, dtype=bool))}}


def evaluate_certified(env_id: str, model, vf, cert, margin: float | None, n: int) -> dict:
    """The final deterministic policy behind the filter from ``n`` starts uniform on the
    certified set (:func:`~safety_filter.integrations.starts.sample_certified_starts`, seed 0),
    each row's first episode: the filter's promise for this agent."""
    env = VectorSafetyFilterWrapper(
        gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point"), vf, cert,
        margin=margin)
    starts = sample_certified_starts(vf, cert, n, 0)
    out = run_first_episodes(env, lambda obs: np.asarray(model.predict(obs, deterministic=True)[0],
                                                         dtype=np.float32), 0, {"state": starts})
    return {k: out[k] for k in ("episodes", "failures", "successes", "interventions",
                                "row_steps", "rescues", "unsafe_plans", "failed_rows")}


def run_one(env_name: str, algo: str, seed: int, filtered: bool, vf, cert, args) -> dict:
    env_id = ENV_PRESETS[env_name][2]
    timesteps = args.ppo_timesteps if algo == "ppo" else args.sac_timesteps
    algo_kwargs: dict = {}
    extra: dict = {}
    if algo == "sac":
        algo_kwargs.update(train_freq=args.sac_train_freq, gradient_steps=args.sac_gradient_steps)
        if filtered:
            extra["replay_action"] = "applied"
    stamps = EpisodeStamps()
    rep = train_agent(env_id, algo.upper(), timesteps, seed,
                      vf if filtered else None, cert if filtered else None, args.margin,
                      progress_bar=False, n_envs=args.n_envs, algo_kwargs=algo_kwargs,
                      callback=stamps, **extra)
    eps = rep.episodes
    tail = eps[-100:]
    t0 = time.perf_counter()
    row = {
        "env": env_name, "env_id": env_id, "algo": algo, "seed": seed, "filtered": filtered,
        "timesteps": timesteps, "algo_kwargs": algo_kwargs, "wall_s": round(rep.wall_s, 1),
        "training": {
            "episodes": len(eps),
            "failed_episodes": int(sum(e["cost"] > 0 for e in eps)),
            "intervention_rate": sum(e["interventions"] for e in eps)
            / max(sum(e["length"] for e in eps), 1),
            "return_last100": float(np.mean([e["return"] for e in tail])) if tail else None,
            "success_last100": float(np.mean([e["success"] for e in tail])) if tail else None,
            "failure_rate_last100": float(np.mean([e["cost"] > 0 for e in tail])) if tail
            else None,
            "logged": rep.safety,
            **{k: v for k, v in rep.summary(last=100).items() if "certified_starts" in k
               or "other_starts" in k},
        },
        "curve": learning_curve(stamps, timesteps, args.curve_points),
        "eval_bare": evaluate(env_id, rep.model, vf, cert, args.margin, args.eval_episodes,
                              10_000 + seed, False),
        "eval_filtered": evaluate(env_id, rep.model, vf, cert, args.margin, args.eval_episodes,
                                  10_000 + seed, True),
    }
    if args.certified_episodes:
        row["eval_certified"] = evaluate_certified(env_id, rep.model, vf, cert, args.margin,
                                                   args.certified_episodes)
    row["eval_wall_s"] = round(time.perf_counter() - t0, 1)
    if len(stamps.t) != len(eps):  # the callback saw every episode the env recorded
        row["warning"] = f"callback saw {len(stamps.t)} episodes, env recorded {len(eps)}"
    return row


def _pair(rows: dict, key, fmt: str) -> str:
    vals = [key(rows[f]) if f in rows else None for f in (False, True)]
    return " / ".join("-" if v is None else format(v, fmt) for v in vals)


def table(runs: list[dict]) -> str:
    """Markdown: one line per env, algorithm and seed, ``bare / filtered`` training pairs."""
    lines = [
        "| env | algo | seed | steps | train episodes | failed train episodes | return last 100 "
        "| intervention rate (filtered) | eval failures, bare-trained policy: bare / filtered "
        "| eval failures, filter-trained policy: bare / filtered | eval return bare-trained / "
        "filter-trained (bare env) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    groups: dict = {}
    for r in runs:
        groups.setdefault((r["env"], r["algo"], r["seed"]), {})[r["filtered"]] = r
    for (env, algo, seed), rows in groups.items():
        steps = next(iter(rows.values()))["timesteps"]
        n = next(iter(rows.values()))["eval_bare"]["episodes"]
        inter = rows[True]["training"]["intervention_rate"] if True in rows else None

        def ev(f, rows=rows):
            if f not in rows:
                return "-"
            return f"{rows[f]['eval_bare']['failures']} / {rows[f]['eval_filtered']['failures']}"

        lines.append(
            f"| {env} | {algo.upper()} | {seed} | {steps} "
            f"| {_pair(rows, lambda r: r['training']['episodes'], 'd')} "
            f"| {_pair(rows, lambda r: r['training']['failed_episodes'], 'd')} "
            f"| {_pair(rows, lambda r: r['training']['return_last100'], '.1f')} "
            f"| {'-' if inter is None else format(inter, '.3f')} "
            f"| {ev(False)} (of {n}) | {ev(True)} (of {n}) "
            f"| {_pair(rows, lambda r: r['eval_bare']['mean_return'], '.1f')} |")
    return "\n".join(lines)


def plot(runs: list[dict], figdir: Path) -> list[str]:
    """One PNG per env and algorithm (module docstring); returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figdir.mkdir(parents=True, exist_ok=True)
    written = []
    for env, algo in dict.fromkeys((r["env"], r["algo"]) for r in runs):
        fig, (ax_r, ax_f) = plt.subplots(1, 2, figsize=(11, 4))
        for filtered, color, label in ((False, "tab:red", "bare"), (True, "tab:blue", "filtered")):
            sel = [r for r in runs if (r["env"], r["algo"], r["filtered"]) == (env, algo, filtered)]
            if not sel:
                continue
            for ax, key in ((ax_r, "return_last100"), (ax_f, "failures")):
                plot_band(ax, sel[0]["curve"]["timesteps"], [r["curve"][key] for r in sel],
                          color, f"{label} ({len(sel)} seeds)")
        ax_r.set(xlabel="timesteps", ylabel="return (mean of last 100 episodes)",
                 title=f"{env}, {algo.upper()}: training return")
        ax_f.set(xlabel="timesteps", ylabel="failed training episodes (cumulative)",
                 title=f"{env}, {algo.upper()}: failures while training")
        for ax in (ax_r, ax_f):
            ax.grid(alpha=0.3)
            ax.legend()
        fig.text(0.5, 0.005, "mean over seeds, shading: min to max", ha="center", fontsize=8)
        fig.tight_layout(rect=(0, 0.03, 1, 1))
        path = figdir / f"rl_filter_{env}_{algo}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(str(path))
    return written


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algos", nargs="+", choices=("ppo", "sac"), default=["ppo", "sac"])
    p.add_argument("--envs", nargs="+", choices=ENV_NAMES, default=list(ENV_NAMES))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="seeds (one pair each)")
    p.add_argument("--ppo-timesteps", type=int, default=250_000, help="PPO env steps per run")
    p.add_argument("--sac-timesteps", type=int, default=100_000, help="SAC env steps per run")
    p.add_argument("--sac-train-freq", type=int, default=1, help="SAC: vector steps per update")
    p.add_argument("--sac-gradient-steps", type=int, default=1, help="SAC: batches per update")
    p.add_argument("--n-envs", type=int, default=16, help="batched rows")
    p.add_argument("--margin", type=float, default=None,
                   help="filter margin (value units; default: the filter's derived margin)")
    p.add_argument("--eval-episodes", type=int, default=256, help="evaluation episodes")
    p.add_argument("--certified-episodes", type=int, default=4096,
                   help="episodes behind the filter from certified starts (0: none)")
    p.add_argument("--arms", nargs="+", choices=("bare", "filtered"), default=["bare", "filtered"],
                   help="train bare, behind the filter, or both")
    p.add_argument("--curve-points", type=int, default=50, help="learning-curve points per run")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--resume", action="store_true", help="skip the runs already in --out")
    add_out_argument(p, "rl_filter.json")
    p.add_argument("--figures", default=default_out(""),
                   help="PNG directory (default bench-results)")
    add_force_argument(p)
    args = p.parse_args()
    if not args.resume:
        check_new(args.out, force=args.force)
    torch.set_num_threads(args.threads)
    runs: list[dict] = []
    if args.resume and Path(args.out).is_file():
        runs = json.loads(Path(args.out).read_text()).get("runs", [])
    done = {(r["env"], r["algo"], r["seed"], r["filtered"]) for r in runs}
    config = {
        "algos": {"ppo": "SB3 PPO defaults, n_steps = 2048 // n_envs",
                  "sac": f"SB3 SAC defaults, train_freq={args.sac_train_freq}, gradient_steps="
                         f"{args.sac_gradient_steps} (vector steps); filtered: applied-action "
                         "replay buffer"},
        "ppo_timesteps": args.ppo_timesteps, "sac_timesteps": args.sac_timesteps,
        "n_envs": args.n_envs, "margin": args.margin, "seeds": args.seeds,
        "envs": {e: ENV_PRESETS[e][2] for e in args.envs}, "eval_episodes": args.eval_episodes,
        "certified_episodes": args.certified_episodes, "arms": args.arms,
        "threads": args.threads,
        "machine": {"cpu": platform.processor() or platform.machine(),
                    "torch": torch.__version__, "python": platform.python_version()},
    }
    t_all = time.perf_counter()

    def save(complete: bool) -> None:
        write_json_atomic(args.out, {**config, "complete": complete,
                                     "wall_s_this_invocation": round(time.perf_counter() - t_all, 1),
                                     "table": table(runs) if runs else "", "runs": runs})

    for env_name in args.envs:
        vf, cert = load_verified(env_name)
        for algo in args.algos:
            for seed in args.seeds:
                for filtered in [arm == "filtered" for arm in args.arms]:
                    if (env_name, algo, seed, filtered) in done:
                        continue
                    row = run_one(env_name, algo, seed, filtered, vf, cert, args)
                    tr = row["training"]
                    print(f"{env_name} {algo} seed {seed} {'filtered' if filtered else 'bare':8s}: "
                          f"{tr['episodes']} episodes, {tr['failed_episodes']} failed, "
                          f"interventions {tr['intervention_rate']:.3f}, return(last100) "
                          f"{tr['return_last100']:.1f}, eval bare/filtered failures "
                          f"{row['eval_bare']['failures']}/{row['eval_filtered']['failures']} of "
                          f"{args.eval_episodes}, certified starts "
                          f"{row.get('eval_certified', {}).get('failures')}, train {row['wall_s']:.0f}s eval "
                          f"{row['eval_wall_s']:.0f}s", flush=True)
                    runs.append(row)
                    save(False)
    save(True)
    md = table(runs)
    print(md)
    for path in plot(runs, Path(args.figures)):
        print(f"wrote {path}")
    print(f"wrote {args.out} ({time.perf_counter() - t_all:.0f}s)")


if __name__ == "__main__":
    main()
