"""``hjr verify``: scenario verification of a value function, writing a sealed certificate.

    hjr verify MODEL --epsilon 1e-3 --beta 1e-16 [--exact-n] [--robust-k K] --out CERT.json
    hjr verify dubins3d-avoid --epsilon 1e-2 --beta 1e-6 --out cert.json --sign KEY.pem
    hjr verify dubins3d-layout --fix ox=0.2 --fix oy=0 --fix radius=0.3 --out one-layout.json

``MODEL`` is a shipped model name (``hjr list``), a run directory, a model ``.json`` /
``.safetensors``, a ground-truth ``.npz`` or a published DeepReach network's directory; a user's own
system is named with ``--system module:Class``. The certificate records the training state of the
checkpoint (a warning is printed for a run that has not finished). With ``--journal`` an
interrupted run (Ctrl-C, SIGTERM) keeps every finished shard and the same command resumes it.
On a parameterised system (a randomised layout) the certificate is the joint one, over states
and parameters drawn together; ``--fix NAME=VALUE`` makes it the certificate of one layout.
"""

from __future__ import annotations

import argparse
import json
import sys

from hjr.commands import add_command, add_progress_arguments
from hjr.errors import CLIError
from hjr.loading import (
    add_fix_argument,
    add_system_arguments,
    load_model,
    parse_fixed,
    slice_model,
    system_from_args,
)

__all__ = ["register"]


def _check_args(args: argparse.Namespace):
    """Refuse bad arguments before any work; returns the signing key (or None)."""
    for name in ("epsilon", "beta"):
        v = getattr(args, name)
        if not 0 < v < 1:
            raise CLIError(f"--{name} must be in (0, 1), got {v:g}")
    if args.band and args.refined:
        raise CLIError("--band applies to the uniform correction; drop --refined or --band")
    if args.band_width is not None and args.band_width <= 0:
        raise CLIError(f"--band-width must be > 0, got {args.band_width:g}")
    if args.band_epsilon is not None and not 0 < args.band_epsilon < 1:
        raise CLIError(f"--band-epsilon must be in (0, 1), got {args.band_epsilon:g}")
    if args.threads < 0:
        raise CLIError(f"--threads must be >= 0 (0: auto), got {args.threads}")
    if not args.sign:
        return None
    from safety_filter.trust.signing import load_private_key

    return load_private_key(args.sign)  # a bad key fails now, not after the verification


def _warn_training_state(state: dict | None) -> None:
    if state is not None and not state["complete"]:
        print(f"hjr verify: warning: the checkpoint is mid-run (step {state['step']} of "
              f"{state['total_steps']}); the certificate is for these weights only, and the "
              "record says so", file=sys.stderr)


def _cmd_verify(args: argparse.Namespace) -> int:
    from hj_envs.cpu import set_threads
    from safety_filter.trust.certificate import training_state
    from safety_filter.verification.result import write_certificate
    from safety_filter.verification.rollout import RolloutConfig
    from safety_filter.verification.validate import validate
    from safety_filter.verification.verify import verify

    key = _check_args(args)
    set_threads(args.threads)
    vf = load_model(args.model, args.device, system_from_args(args))
    state = training_state(vf)
    vf = slice_model(vf, parse_fixed(args.fix))  # one layout's certificate, when asked
    _warn_training_state(state)
    try:
        config = RolloutConfig(dt=args.dt, integrator=args.integrator, batch_size=args.batch_size,
                               domain_exit=args.domain_exit, random_signals=args.random_signals,
                               signal_period=args.signal_period,
                               falsifier_iterations=args.falsifier_iterations,
                               falsifier_samples=args.falsifier_samples,
                               falsifier_pieces=args.falsifier_pieces,
                               adversary_seed=args.adversary_seed)
    except ValueError as e:
        raise CLIError(str(e).replace("RolloutConfig: ", "")) from None
    if config.has_family and vf.system.disturbance_set is None:
        raise CLIError(f"--random-signals and --falsifier-iterations need a system with a "
                       f"disturbance input; {vf.system.name} has none")
    executor = "ray" if args.ray else "local"
    if args.refined:
        return _refined(args, vf, config, executor)
    try:
        result = verify(vf, args.epsilon, args.beta, args.seed, method=args.method,
                        n_samples=args.n_samples, exact_n=args.exact_n, robust_k=args.robust_k,
                        max_iterations=args.max_iterations, pilot_samples=args.pilot_samples,
                        slack=args.slack, focus=args.focus, rollout_config=config,
                        shard_size=args.shard_size, executor=executor,
                        dt_check_samples=args.dt_check_samples, device=args.device,
                        progress=args.progress, journal=args.journal)
    except KeyboardInterrupt:
        if args.journal:
            print(f"hjr verify: interrupted; finished shards are in {args.journal}: rerun the same "
                  "command to resume", file=sys.stderr)
        raise
    result.extra["training_state"] = state
    if args.band and result.certified:
        from safety_filter.verification.band import attach_band

        attach_band(result, vf, margin=args.band_margin, width=args.band_width,
                    epsilon=args.band_epsilon, executor=executor, shard_size=args.shard_size,
                    device=args.device, progress=args.progress)
    print(result.summary())
    if args.validate and result.certified:
        report = validate(vf, result, args.validate, args.seed, device=args.device,
                          progress=args.progress,
                          journal=f"{args.journal}.validate.json" if args.journal else None)
        result.extra["validation"] = report.to_dict()
        print(report.summary())
    if args.out:
        write_certificate(result, args.out, private_key=key)
        print(f"certificate written to {args.out}{' (signed)' if args.sign else ''}")
    if args.json:  # asked for by name: printed even with --quiet
        print(json.dumps(result.to_dict(), indent=1), file=getattr(args, "_stdout", sys.stdout))
    return 0 if result.certified else 1


def _refined(args: argparse.Namespace, vf, config, executor) -> int:
    from safety_filter.trust.certificate import write_json_atomic
    from safety_filter.verification.refined import refined_verify

    res = refined_verify(vf, args.epsilon, args.beta, args.seed, bins=args.refined,
                         n_train=args.refined_train, target=args.refined_target,
                         rollout_config=config,
                         n_samples=args.n_samples, exact_n=args.exact_n, robust_k=args.robust_k,
                         method=args.method, max_iterations=args.max_iterations,
                         shard_size=args.shard_size,
                         executor=executor, dt_check_samples=args.dt_check_samples,
                         device=args.device, progress=args.progress)
    print("uniform correction:\n" + res.uniform.summary())
    for b, (r, f) in enumerate(zip(res.bins, res.bin_fractions)):
        print(f"bin {b}: {f:.3f} of the domain, delta_b = {r.delta:.6g} ({r.status}, "
              f"{r.iterations} iterations)")
    print(f"recovered volume: uniform {res.uniform_fraction:.4f}, refined "
          f"{res.refined_fraction:.4f} of the domain ({res.volume_gain:+.1%})")
    print(res.guarantee)
    out = res.to_dict()
    if args.validate and any(r.certified for r in res.bins):
        from safety_filter.verification.validate import validate_refined

        report = validate_refined(vf, res, args.validate, args.seed, device=args.device,
                                  progress=args.progress)
        out["validation"] = report.to_dict()
        print(report.summary())
    if args.out:
        write_json_atomic(args.out, out)
        print(f"refined result written to {args.out}")
    return 0 if res.uniform.certified else 1


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "verify", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", metavar="MODEL",
                   help="shipped model name, run directory, model file, ground-truth .npz or "
                        "reference directory")
    add_system_arguments(p)
    p.add_argument("--method", default="pilot", choices=("pilot", "paper"),
                   help="pilot (default): small pilot tests locate the level, one full test "
                        "confirms it; paper: Algorithm 1 as published (full N every iteration)")
    p.add_argument("--epsilon", type=float, default=1e-3, help="violation level (default 1e-3)")
    p.add_argument("--beta", type=float, default=1e-16, help="confidence parameter (1e-16)")
    p.add_argument("--seed", type=int, default=0, help="run seed")
    p.add_argument("--exact-n", action="store_true",
                   help="size N by the exact binomial tail instead of the paper's bound")
    p.add_argument("--robust-k", type=int, default=0, metavar="K",
                   help="accept up to K failures in the final sample")
    p.add_argument("--n-samples", type=int, default=None, help="override N (checked)")
    p.add_argument("--max-iterations", type=int, default=None,
                   help="M, the tests counted in the union bound (default: paper 20, pilot 8)")
    p.add_argument("--pilot-samples", type=int, default=None,
                   help="states per pilot test (pilot method; default max(64, N/16))")
    p.add_argument("--slack", type=float, default=0.01,
                   help="pilot method: eta, the volume fraction the confirming test may move "
                        "the level across (default 0.01)")
    p.add_argument("--focus", type=float, default=0.005,
                   help="pilot method: volume fraction of the band just above the level that "
                        "focused pilots sample (default 0.005; 0: off)")
    p.add_argument("--band", action="store_true",
                   help="also certify the band where the filter switches "
                        "{delta < V <= delta + w} (avoid; mirrored for reach)")
    p.add_argument("--band-margin", type=float, default=0.02,
                   help="the filter margin the band is sized for (default 0.02)")
    p.add_argument("--band-width", type=float, default=None,
                   help="band width w (default: margin + the largest one-step value change)")
    p.add_argument("--band-epsilon", type=float, default=None,
                   help="the band's violation level (default: --epsilon)")
    p.add_argument("--dt", type=float, default=0.0025, help="rollout step (default 0.0025)")
    p.add_argument("--integrator", default="euler", choices=("euler", "rk4"),
                   help="rollout integrator (default euler)")
    p.add_argument("--batch-size", type=int, default=65536, help="rollout chunk size")
    p.add_argument("--domain-exit", default="reach-fails", choices=("reach-fails", "ignore"),
                   help="reach-fails (default): a reach rollout that leaves the domain before the "
                        "target fails, as in the envs; ignore: integrate outside the domain")
    fam = p.add_argument_group(
        "adversary family (systems with a disturbance input)",
        "a state fails if it fails against any member: the best response to the learned value "
        "(always), R seeded random bang-bang signals, a per-state cross-entropy falsifier")
    fam.add_argument("--random-signals", type=int, default=0, metavar="R",
                     help="random bang-bang disturbance signals tried per state (default 0)")
    fam.add_argument("--signal-period", type=float, default=0.05, metavar="S",
                     help="their switching period in seconds (default 0.05)")
    fam.add_argument("--falsifier-iterations", type=int, default=0, metavar="I",
                     help="cross-entropy falsifier iterations per state (default 0: off)")
    fam.add_argument("--falsifier-samples", type=int, default=8, metavar="M",
                     help="disturbance sequences per state and iteration (default 8)")
    fam.add_argument("--falsifier-pieces", type=int, default=10, metavar="P",
                     help="piecewise-constant pieces of a falsifier sequence (default 10)")
    fam.add_argument("--adversary-seed", type=int, default=0,
                     help="seed of the signals and the falsifier (default 0; independent of "
                          "--seed, which draws the states)")
    add_fix_argument(p, "the certificate is for that layout alone")
    p.add_argument("--shard-size", type=int, default=8192, help="states per shard")
    p.add_argument("--dt-check-samples", type=int, default=2000,
                   help="states re-run at dt/2 (0: skip)")
    p.add_argument("--validate", type=int, default=0, metavar="N",
                   help="validate on N fresh samples of the recovered set (e.g. 1000000)")
    p.add_argument("--journal", default=None, metavar="PATH",
                   help="JSONL record of finished shards (and, with --validate, PATH.validate.json "
                        "of finished validation chunks); rerunning resumes from it")
    p.add_argument("--refined", type=int, default=0, metavar="BINS",
                   help="refined (binned) correction with BINS bins instead of the uniform one")
    p.add_argument("--refined-train", type=int, default=20000, metavar="N",
                   help="rollouts that train the refined correction's predictor")
    p.add_argument("--refined-target", choices=("error", "cost"), default="error",
                   help="what the bin predictor learns: V - J (default) or the cost J (paper)")
    p.add_argument("--ray", action="store_true", help="run shards on Ray (extra 'distributed')")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--threads", type=int, default=0,
                   help="torch CPU threads (default 0: auto, the cores idle now)")
    p.add_argument("--out", default=None, metavar="CERT.json", help="certificate path")
    p.add_argument("--sign", default=None, metavar="KEY.pem",
                   help="sign the certificate with this Ed25519 private key (hjr keygen)")
    p.add_argument("--json", action="store_true",
                   help="also print the certificate (with --quiet: only the certificate)")
    add_progress_arguments(p)
    p.set_defaults(func=_cmd_verify)
