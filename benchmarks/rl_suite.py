"""The RL suite: every registered env, SB3 PPO and SAC, six arms, three seeds, one record a run.

    python benchmarks/rl_suite.py [--envs ID ...] [--algos ppo sac] [--arms ARM ...]
        [--seeds 0 1 2] [--timesteps N | --scale F] [--n-envs 16] [--eval-episodes 100]
        [--penalty 10] [--margin M] [--latency-rows 1 4096] [--latency-steps 10]
        [--records DIR] [--ray ADDRESS|local] [--table PATH] [--figures DIR] [--docs PAGE]
        [--label TEXT] [--threads 1] [--publish-only]

Runs :mod:`safety_filter.evaluation.suite` over the cells ``(env, algo, arm, seed)``: by default
every env id registered when it starts (``hj_envs.envs.catalog.env_ids``), both algorithms, the
arms ``unfiltered``, ``penalty`` (reward - lambda * cost, lambda = ``--penalty``, default 10 =
the tasks' success bonus), ``switch``, ``smooth``, ``deployed`` (the unfiltered policy behind
the switch filter) and ``lagrangian`` (recorded as skipped: OmniSafe does not install beside
gymnasium 1.x), seeds 0 1 2. Envs without a shipped verified model of their system (since the
quadrotor's shipped on 2026-12-22, none of the registered ones) get their filtered arms recorded
as skipped, with the reason.

Each run writes ``<records>/<env>__<algo>__<arm>__seed<k>.json`` atomically (default records
directory ``bench-results/rl_suite``); a rerun skips the finished ones (a record of another
configuration under the same name is refused). ``--ray local`` runs the cells as tasks of a
local Ray, ``--ray ADDRESS`` on a cluster (``ray.init(address=...)``; the workers need this
package installed); the records are the same either way. At the end it writes the markdown
(``--table``, default ``bench-results/rl_suite.md``), one learning-curve PNG per env
(``--figures``, default ``bench-results``) and, with ``--docs``, the section of that page between
``<!-- rl-suite:begin -->`` and ``<!-- rl-suite:end -->``. ``--publish-only`` runs nothing and
writes those outputs from the records already there; the section then counts the cells that
have no record ("k of n runs recorded"), and the table leaves them out.

Timesteps per run (:data:`BUDGETS`) were chosen from timed small runs of every env (PPO 8,192
and SAC 2,048 steps, one seed, the unfiltered, switch, smooth and deployed arms, at the filter's
defaults of 2026-12-18 (plan checks, the robust backup on the disturbance systems), on the
shared 2-core machine, one thread) extrapolated linearly by :func:`estimate_budgets` to six CPU
hours for the whole suite over eight envs (docs/benchmarks.md gives the estimate); ``--scale F``
multiplies them, ``--timesteps N`` replaces them all.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _output import default_out  # noqa: E402

#: timesteps per run: env id -> {algo: steps}; ids registered later get DEFAULT_BUDGET
BUDGETS: dict[str, dict[str, int]] = {
    "hj_envs/Dubins3DAvoid-v0": {"ppo": 92_160, "sac": 43_008},
    "hj_envs/Dubins3DAvoidWind-v0": {"ppo": 122_880, "sac": 28_672},
    "hj_envs/Dubins3DReach-v0": {"ppo": 94_208, "sac": 40_960},
    "hj_envs/MultiVehicleCollision-v0": {"ppo": 43_008, "sac": 22_528},
    "hj_envs/RocketLanding-v0": {"ppo": 59_392, "sac": 38_912},
    "hj_envs/Air3D-v0": {"ppo": 63_488, "sac": 34_816},
    # timed before its model shipped (bare arms only); held at the Dubins car's budget (the
    # extrapolation gave it 389,120 / 194,560 for want of filtered arms), so that its filtered
    # arms cost what the other envs' do
    "hj_envs/CartPoleSafe-v0": {"ppo": 92_160, "sac": 43_008},
    # timed with the Dubins car's records (same car, same task, a 6-D network)
    "hj_envs/Dubins3DAvoidRandomLayout-v0": {"ppo": 92_160, "sac": 43_008},
}
DEFAULT_BUDGET = {"ppo": 50_000, "sac": 20_000}


def estimate_budgets(records: list[dict], cpu_hours: float, seeds: int = 3,
                     arms: tuple[str, ...] = ("unfiltered", "penalty", "switch", "smooth",
                                              "deployed")) -> dict[str, dict[str, int]]:
    """Budgets that give every env and algorithm the same share of ``cpu_hours`` for ``seeds``
    seeds of ``arms``, extrapolated linearly from timed ``records`` (one seed, the arms
    ``unfiltered``, ``switch``, ``smooth`` and ``deployed``): a trained arm costs its training
    seconds per step times the budget plus its fixed evaluation and latency seconds; the
    ``penalty`` arm is costed as ``unfiltered``, ``deployed`` as its fixed seconds; an arm with no
    record (skipped) costs nothing. Budgets are rounded down to 2,048 steps (at least 2,048:
    one PPO rollout of 16 rows)."""
    timed = {(r["cell"]["env_id"], r["cell"]["algo"], r["cell"]["arm"]): r
             for r in records if r["status"] == "ok"}
    pairs = sorted({(e, a) for e, a, _ in timed})
    share = cpu_hours * 3600.0 / max(len(pairs), 1) / seeds
    out: dict[str, dict[str, int]] = {}
    for env, algo in pairs:
        rate = fixed = 0.0
        for arm in arms:
            r = timed.get((env, algo, "unfiltered" if arm == "penalty" else arm))
            if r is None:
                continue
            wall = r["wall_s"]
            fixed += wall["total"] - wall.get("train", 0.0)
            if arm != "deployed":
                rate += wall["train"] / r["training"]["timesteps_run"]
        steps = (share - fixed) / rate if rate else 0.0
        out.setdefault(env, {})[algo] = max(int(steps // 2048) * 2048, 2048)
    return out


def resolve_env(name: str) -> str:
    """An env id for an env id or a preset name (``dubins3d-avoid``)."""
    import hj_envs  # noqa: F401  (registers the env ids)
    from hj_envs.envs.catalog import env_ids
    from hj_envs.envs.presets import ENV_PRESETS

    if name in ENV_PRESETS:
        return ENV_PRESETS[name][2]
    if name in env_ids():
        return name
    raise SystemExit(f"rl_suite.py: unknown env {name!r}; registered: {', '.join(env_ids())}")


def parser() -> argparse.ArgumentParser:
    """The command line (module docstring)."""
    from safety_filter.evaluation.suite import ARMS, PENALTY

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    p.add_argument("--envs", nargs="+", help="env ids or preset names (default: all registered)")
    p.add_argument("--algos", nargs="+", choices=("ppo", "sac"), default=["ppo", "sac"])
    p.add_argument("--arms", nargs="+", choices=ARMS, default=list(ARMS))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--timesteps", type=int, help="one budget for every env and algorithm")
    p.add_argument("--scale", type=float, default=1.0, help="multiply the BUDGETS table")
    p.add_argument("--n-envs", type=int, default=16, help="batched rows while training")
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--penalty", type=float, default=PENALTY, help="lambda of the penalty arm")
    p.add_argument("--margin", type=float, help="filter margin (default: the derived one)")
    p.add_argument("--latency-rows", type=int, nargs="+", default=[1, 4096])
    p.add_argument("--latency-steps", type=int, default=10)
    p.add_argument("--curve-points", type=int, default=50)
    p.add_argument("--threads", type=int, default=1, help="torch threads per run")
    p.add_argument("--records", default=default_out("rl_suite"), help="records directory")
    p.add_argument("--ray", metavar="ADDRESS", help="run on Ray: 'local' or a cluster address")
    p.add_argument("--table", default=default_out("rl_suite.md"), help="markdown output")
    p.add_argument("--figures", default=default_out(""), help="PNG directory")
    p.add_argument("--docs", help="a docs page whose rl-suite section is rewritten")
    p.add_argument("--label", default="RL suite", help="the section's first line")
    p.add_argument("--publish-only", action="store_true",
                   help="run no cell: write the table, figures and section from the records")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the suite and write its outputs; returns the exit status."""
    args = parser().parse_args(argv)
    import torch

    from hj_envs.envs.catalog import env_ids
    from safety_filter.evaluation.suite import load_records, plan_cells, run_suite
    from safety_filter.evaluation.suite_report import publish

    torch.set_num_threads(args.threads)
    envs = [resolve_env(e) for e in args.envs] if args.envs else env_ids()
    budgets = {}
    for env in envs:
        base = BUDGETS.get(env, DEFAULT_BUDGET)
        budgets[env] = {a: args.timesteps or max(int(round(n * args.scale)), 1)
                        for a, n in base.items()}
    cells = plan_cells(envs, args.algos, args.arms, args.seeds, budgets, n_envs=args.n_envs,
                       eval_episodes=args.eval_episodes, penalty=args.penalty,
                       margin=args.margin, curve_points=args.curve_points,
                       latency_rows=tuple(args.latency_rows), latency_steps=args.latency_steps,
                       threads=args.threads)
    if args.publish_only:
        records = load_records(args.records, cells)
        print(f"{len(records)} of {len(cells)} cells have a record in {args.records}; "
              "running none (--publish-only)")
    else:
        records = run_suite(cells, args.records, args.ray)
    # the command that makes the records: --publish-only is left out, it makes none
    command = "python benchmarks/rl_suite.py " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv)
        if a != "--publish-only")
    print(publish(records, cells, command.strip(), args.label, args.table, args.figures,
                  args.docs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
