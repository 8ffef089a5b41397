"""``hjr bench``: a small configuration of the RL suite, in a few minutes on a laptop CPU.

    hjr bench                                  # dubins3d-avoid, PPO, every arm, seed 0
    hjr bench rocket-landing --algo sac --timesteps 2048 --out runs/bench-rocket
    hjr bench --ray local                      # the same records, as tasks of a local Ray

One env (a preset name or an hj_envs env id), one algorithm and one seed, every arm of the suite
(:mod:`safety_filter.evaluation.suite`: unfiltered, reward penalty, switch and smooth filters,
the unfiltered policy deployed behind the filter, and the Lagrangian arm recorded as skipped),
with a small budget. Under ``--out`` (default ``bench-results/hjr-bench``): one JSON record per
run in ``records/`` (a rerun skips the finished ones; a different configuration needs another
``--out``), the markdown table ``rl_suite.md`` and the learning-curve PNG. ``python
benchmarks/rl_suite.py`` runs the whole suite (every env, both algorithms, three seeds). Needs the
``rl`` extra.
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

from hjr.commands import add_command
from hjr.errors import CLIError


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "bench", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("env", nargs="?", default="dubins3d-avoid",
                   help="env preset name or hj_envs env id (default dubins3d-avoid)")
    p.add_argument("--algo", default="ppo", choices=("ppo", "sac"), help="algorithm (ppo)")
    p.add_argument("--timesteps", type=int, default=4096, help="training steps per run (4096)")
    p.add_argument("--seed", type=int, default=0, help="seed of the runs (0)")
    p.add_argument("--n-envs", type=int, default=16, help="batched rows while training (16)")
    p.add_argument("--eval-episodes", type=int, default=20,
                   help="deterministic evaluation episodes per run (20)")
    p.add_argument("--latency-rows", type=int, nargs="+", default=[1, 4096],
                   help="rows at which the filter's latency is timed (1 4096)")
    p.add_argument("--out", default="bench-results/hjr-bench",
                   help="output directory (records/, rl_suite.md, the PNG)")
    p.add_argument("--ray", metavar="ADDRESS", default=None,
                   help="run the cells as Ray tasks: 'local' or a cluster address")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    for opt in ("timesteps", "n_envs", "eval_episodes"):
        if getattr(args, opt) < 1:
            raise CLIError(f"--{opt.replace('_', '-')} must be >= 1, got {getattr(args, opt)}")
    if any(r < 1 for r in args.latency_rows):
        raise CLIError(f"--latency-rows must be >= 1, got {args.latency_rows}")
    if importlib.util.find_spec("stable_baselines3") is None:
        raise CLIError("hjr bench needs stable-baselines3: pip install 'hj-envs[rl]'")
    if args.ray and importlib.util.find_spec("ray") is None:
        raise CLIError("--ray needs Ray: pip install ray")
    import torch

    from hjr.commands.rl import _resolve_env
    from safety_filter.evaluation.suite import ARMS, plan_cells, run_suite
    from safety_filter.evaluation.suite_report import publish

    torch.set_num_threads(1)
    env_id, _ = _resolve_env(args.env)
    cells = plan_cells([env_id], [args.algo], ARMS, [args.seed],
                       {env_id: {args.algo: args.timesteps}}, n_envs=args.n_envs,
                       eval_episodes=args.eval_episodes, curve_points=20,
                       latency_rows=tuple(args.latency_rows))
    out = Path(args.out)
    records = run_suite(cells, out / "records", args.ray)
    publish(records, cells, "hjr " + " ".join(args._argv), "hjr bench (small configuration)",
            out / "rl_suite.md", out)
    print(f"records in {out / 'records'}")
    return 0
