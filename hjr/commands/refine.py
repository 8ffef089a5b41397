"""``hjr refine``: verification-guided refinement, then a certificate at the requested setting.

    hjr refine MODEL --out DIR [--rounds 8] [--steps-per-round 1000] [--max-rounds R] [--resume]
        [--round-epsilon 1e-3 --round-beta 1e-6] [--epsilon 1e-3 --beta 1e-16]
        [--validate 1000000] [--sign KEY.pem]

Each round verifies the current model at the reduced setting (``--round-epsilon``,
``--round-beta``), rolls out ``--probes`` states, and trains ``--steps-per-round`` steps with
collocation points around the failing states and in the band between the verified level and the
learned one, plus the rollout supervision loss (:mod:`training.retraining`). The best model by
certified volume is kept in ``DIR/best``; when the loop stops (no growth for ``--patience``
rounds, or ``--rounds`` done) the best round and the input model are verified at
``--epsilon``/``--beta`` (the per-round choice is made at the reduced setting, which is noisy), the
one with the larger certified volume is written to ``DIR/final`` and its certificate to
``DIR/certificate.json``: the result is never worse than the input at the requested setting.
``--max-rounds R`` pauses after round ``R`` (a checkpoint stays; ``--resume`` continues), so a
long run fits into pieces; Ctrl-C loses at most the round in progress.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hjr.commands import add_command, add_progress_arguments
from hjr.errors import CLIError
from hjr.loading import add_system_arguments, load_model, system_from_args

__all__ = ["register"]

_CONFIG_ARGS = ("rounds", "steps_per_round", "lr", "lr_decay", "points", "focus_points",
                "focus_scale", "band_points", "supervision_points", "supervision_weight",
                "failure_weight", "failure_pool", "failure_ceiling", "anchor_weight", "pde_weight",
                "patience", "seed", "threads")


def _table(history: list[dict]) -> str:
    lines = ["round  learned  certified  delta        failing  loss      train_s  eval_s"]
    for h in history:
        loss = (h.get("train_losses") or {}).get("loss")
        lines.append(f"{h['round']:>5}  {h['learned_volume']:.4f}   {h['certified_volume']:.4f}"
                     f"     {h['delta']:<+11.5g}  {h.get('failing_states', 0):>7}  "
                     f"{'' if loss is None else f'{loss:.4g}':<8}  "
                     f"{h.get('train_s', 0):>7.1f}  {h.get('evaluate_s', 0):>6.1f}")
    return "\n".join(lines)


def _cmd_refine(args: argparse.Namespace) -> int:
    from hj_envs.cpu import set_threads
    from training.retraining import RefineConfig, refine
    from training.value_function import NeuralValueFunction

    for name in ("epsilon", "beta", "round_epsilon", "round_beta"):
        v = getattr(args, name)
        if not 0 < v < 1:
            raise CLIError(f"--{name.replace('_', '-')} must be in (0, 1), got {v:g}")
    if args.probes < 2:
        raise CLIError(f"--probes must be >= 2, got {args.probes}")
    if not 0 <= args.band_probe_share < 1:
        raise CLIError(f"--band-probe-share must be in [0, 1), got {args.band_probe_share:g}")
    key = None
    if args.sign:
        from safety_filter.trust.signing import load_private_key

        key = load_private_key(args.sign)
    set_threads(args.threads)
    vf = load_model(args.model, "cpu", system_from_args(args))
    if not isinstance(vf, NeuralValueFunction):
        raise CLIError(f"{args.model}: refinement trains a neural value function; this is a "
                       f"{type(vf).__name__}")
    if vf.system.disturbance_dim:
        raise CLIError(f"{vf.system.name} has a disturbance: rollouts give no bound on its value, "
                       "so the rollout supervision does not apply")
    config = RefineConfig(**{k: getattr(args, k) for k in _CONFIG_ARGS},
                          progress=args.progress)
    from safety_filter.verification.rollout import RolloutConfig
    from safety_filter.verification.round_evaluation import scenario_evaluator

    rollout = RolloutConfig(dt=args.dt, integrator=args.integrator, domain_exit=args.domain_exit)
    evaluate = scenario_evaluator(epsilon=args.round_epsilon, beta=args.round_beta,
                                  probes=args.probes, seed=args.seed, rollout_config=rollout,
                                  band_probe_share=args.band_probe_share,
                                  probe_level=args.probe_level)
    try:
        res = refine(vf, evaluate, args.out, config, resume=args.resume,
                     max_rounds=args.max_rounds)
    except KeyboardInterrupt:
        print(f"hjr refine: interrupted; the last finished round is in {args.out}: rerun with "
              "--resume to continue", file=sys.stderr)
        raise
    print(_table(res.history))
    print(f"best: round {res.best_round}, certified volume {res.best_certified_volume:.4f} "
          f"of the domain ({res.stopped})")
    if res.stopped.startswith("paused"):
        print("hjr refine: paused; continue with the same command and --resume", file=sys.stderr)
        return 0
    return _certify(args, res, rollout, key)


def _certify(args: argparse.Namespace, res, rollout, key) -> int:
    from safety_filter.verification.result import write_certificate
    from safety_filter.verification.round_evaluation import certify_final
    from safety_filter.verification.validate import validate
    from training.io import save_value_function

    vf, result, chosen, volumes = certify_final(res, args.epsilon, args.beta, args.seed,
                                                rollout_config=rollout, progress=args.progress)
    result.extra["refinement"] = {"best_round": res.best_round, "stopped": res.stopped,
                                  "rounds": len(res.history), "certified_round": chosen,
                                  "certified_volumes": {str(k): v for k, v in volumes.items()}}
    print(result.summary())
    print("certified volume at the final setting by round: " +
          ", ".join(f"round {k}: {v:.4f}" for k, v in volumes.items()) +
          f"; certifying round {chosen}")
    model_dir = Path(args.out) / "final"
    save_value_function(vf, model_dir, metadata={"refine": {"certified_round": chosen}})
    if args.validate and result.certified:
        report = validate(vf, result, args.validate, args.seed, progress=args.progress)
        result.extra["validation"] = report.to_dict()
        print(report.summary())
    cert = Path(args.out) / "certificate.json"
    write_certificate(result, cert, private_key=key)
    print(f"certificate of {model_dir / 'model.json'} written to {cert}"
          f"{' (signed)' if key is not None else ''}")
    if args.json:
        print(json.dumps(res.history, indent=1))
    return 0 if result.certified else 1


def register(sub: argparse._SubParsersAction) -> None:
    from training.retraining import RefineConfig

    d = RefineConfig()
    p = add_command(sub, "refine", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", metavar="MODEL",
                   help="shipped model name, run directory or model file (a neural network)")
    add_system_arguments(p)
    p.add_argument("--out", required=True, metavar="DIR", help="run directory")
    p.add_argument("--resume", action="store_true", help="continue the run in DIR")
    p.add_argument("--max-rounds", type=int, default=None, metavar="R",
                   help="pause after round R (resume later with --resume)")
    p.add_argument("--rounds", type=int, default=d.rounds, help=f"rounds at most ({d.rounds})")
    p.add_argument("--steps-per-round", type=int, default=d.steps_per_round,
                   help=f"training steps per round ({d.steps_per_round})")
    p.add_argument("--lr", type=float, default=d.lr, help=f"learning rate ({d.lr:g})")
    p.add_argument("--lr-decay", type=float, default=d.lr_decay,
                   help="learning-rate factor per round (1)")
    p.add_argument("--points", type=int, default=d.points, help="uniform collocation points")
    p.add_argument("--focus-points", type=int, default=d.focus_points,
                   help="collocation points around failing states")
    p.add_argument("--focus-scale", type=float, default=d.focus_scale,
                   help="jitter around failing and band states, in domain widths")
    p.add_argument("--band-points", type=int, default=d.band_points,
                   help="collocation points in the band between the verified and learned level")
    p.add_argument("--supervision-points", type=int, default=d.supervision_points,
                   help="rollout supervision rows per step (0: off)")
    p.add_argument("--supervision-weight", type=float, default=d.supervision_weight,
                   help="weight of the rollout supervision loss")
    p.add_argument("--failure-weight", type=float, default=None,
                   help="class-balanced rollout loss: weight of the failed-rollout rows "
                        "(default: one mean over all rows)")
    p.add_argument("--failure-pool", type=int, default=d.failure_pool, metavar="ROWS",
                   help="failed-rollout rows kept across rounds (0: the latest round's only)")
    p.add_argument("--failure-ceiling", type=float, default=None, metavar="C",
                   help="avoid, with --failure-weight: a failed row pulls V down to max(J, C) "
                        "instead of J (C between 0 and the expected level: the failing state "
                        "leaves the certified set but stays in the learned one)")
    p.add_argument("--anchor-weight", type=float, default=d.anchor_weight,
                   help="weight of the pull towards each round's starting model (0: off)")
    p.add_argument("--pde-weight", type=float, default=d.pde_weight,
                   help="weight of the HJB residual (1; 0: off, a pure rollout-row fine-tune)")
    p.add_argument("--patience", type=int, default=d.patience,
                   help="rounds without growth of the certified volume before stopping")
    p.add_argument("--probes", type=int, default=20000, help="states rolled out per round")
    p.add_argument("--probe-level", type=float, default=0.0, metavar="L",
                   help="draw the learned-set half of the probes from {V > L} (reach: < L) (0)")
    p.add_argument("--band-probe-share", type=float, default=0.0, metavar="S",
                   help="share of the probes drawn just inside the verified level, where the "
                        "failures that set the next level lie (0)")
    p.add_argument("--round-epsilon", type=float, default=1e-3,
                   help="violation level of the per-round verification (1e-3)")
    p.add_argument("--round-beta", type=float, default=1e-6,
                   help="confidence parameter of the per-round verification (1e-6)")
    p.add_argument("--epsilon", type=float, default=1e-3,
                   help="violation level of the final certificate (1e-3)")
    p.add_argument("--beta", type=float, default=1e-16,
                   help="confidence parameter of the final certificate (1e-16)")
    p.add_argument("--validate", type=int, default=0, metavar="N",
                   help="validate the final certificate on N fresh samples")
    p.add_argument("--dt", type=float, default=0.0025, help="rollout step (0.0025)")
    p.add_argument("--integrator", default="euler", choices=("euler", "rk4"),
                   help="rollout integrator (default euler)")
    p.add_argument("--domain-exit", default="reach-fails", choices=("reach-fails", "ignore"),
                   help="what a reach rollout leaving the domain means (see hjr verify)")
    p.add_argument("--seed", type=int, default=0, help="run seed")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: auto)")
    p.add_argument("--sign", default=None, metavar="KEY.pem",
                   help="sign the final certificate with this Ed25519 private key")
    p.add_argument("--json", action="store_true", help="also print the round history as JSON")
    add_progress_arguments(p)
    p.set_defaults(func=_cmd_refine)
