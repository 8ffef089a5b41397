"""``hjr verify``: scenario verification of a saved value function, writing a certificate.

    hjr verify CHECKPOINT --epsilon 1e-3 --beta 1e-16 [--exact-n] [--robust-k K] --out CERT.json

``CHECKPOINT`` is a trained model (``training.load_value_function``: run directory, model ``.json``
or ``.safetensors``), a ground-truth grid (``.npz``, ``hj_envs.ground_truth.load_ground_truth``) or
a directory of a published reference network (``config.json`` + ``.pth``,
``training.import_reference``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["load_any_value_function", "register"]


def load_any_value_function(path: str, device: str = "cpu"):
    """Load a value function from a checkpoint, a ground-truth ``.npz`` or a reference directory."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"no such checkpoint: {path}")
    if p.suffix == ".npz" or (p.suffix == ".json" and p.with_suffix(".npz").exists()):
        from hj_envs.ground_truth import load_ground_truth  # noqa: PLC0415

        return load_ground_truth(p)
    if p.is_dir() and (p / "config.json").exists() and any(p.glob("*.pth")):
        from training import import_reference  # noqa: PLC0415

        return import_reference(p, device=device)
    from training import load_value_function  # noqa: PLC0415

    return load_value_function(p, device=device)


def _cmd_verify(args: argparse.Namespace) -> int:
    import torch  # noqa: PLC0415

    from safety_filter.rollout import RolloutConfig  # noqa: PLC0415
    from safety_filter.validate import validate  # noqa: PLC0415
    from safety_filter.verify import verify  # noqa: PLC0415

    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        vf = load_any_value_function(args.checkpoint, args.device)
        config = RolloutConfig(dt=args.dt, integrator=args.integrator,
                               batch_size=args.batch_size)
        executor = "ray" if args.ray else "local"
        if args.refined:
            return _refined(args, vf, config, executor)
        result = verify(vf, args.epsilon, args.beta, args.seed, n_samples=args.n_samples,
                        exact_n=args.exact_n, robust_k=args.robust_k,
                        max_iterations=args.max_iterations, rollout_config=config,
                        shard_size=args.shard_size, executor=executor,
                        dt_check_samples=args.dt_check_samples, device=args.device,
                        progress=not args.quiet, journal=args.journal)
    except (ValueError, TypeError, FileNotFoundError, ImportError) as e:
        print(f"hjr verify: error: {e}", file=sys.stderr)
        return 2
    print(result.summary())
    if args.validate and result.certified:
        report = validate(vf, result, args.validate, args.seed, device=args.device,
                          progress=not args.quiet)
        result.extra["validation"] = report.to_dict()
        print(report.summary())
    if args.out:
        result.to_json(args.out)
        print(f"certificate written to {args.out}")
    if args.json:
        print(json.dumps(result.to_dict(), indent=1))
    return 0 if result.certified else 1


def _refined(args: argparse.Namespace, vf, config, executor) -> int:
    from safety_filter.certificate import write_json_atomic  # noqa: PLC0415
    from safety_filter.refined import refined_verify  # noqa: PLC0415

    res = refined_verify(vf, args.epsilon, args.beta, args.seed, bins=args.refined,
                         n_train=args.refined_train, target=args.refined_target,
                         rollout_config=config,
                         n_samples=args.n_samples, exact_n=args.exact_n, robust_k=args.robust_k,
                         max_iterations=args.max_iterations, shard_size=args.shard_size,
                         executor=executor, dt_check_samples=args.dt_check_samples,
                         device=args.device, progress=not args.quiet)
    print("uniform correction:\n" + res.uniform.summary())
    for b, (r, f) in enumerate(zip(res.bins, res.bin_fractions)):
        print(f"bin {b}: {f:.3f} of the domain, delta_b = {r.delta:.6g} ({r.status}, "
              f"{r.iterations} iterations)")
    print(f"recovered volume: uniform {res.uniform_fraction:.4f}, refined "
          f"{res.refined_fraction:.4f} of the domain ({res.volume_gain:+.1%})")
    print(res.guarantee)
    out = res.to_dict()
    if args.validate and any(r.certified for r in res.bins):
        from safety_filter.validate import validate_refined  # noqa: PLC0415

        report = validate_refined(vf, res, args.validate, args.seed, device=args.device,
                                  progress=not args.quiet)
        out["validation"] = report.to_dict()
        print(report.summary())
    if args.out:
        write_json_atomic(args.out, out)
        print(f"refined result written to {args.out}")
    return 0 if res.uniform.certified else 1


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("verify", help="scenario-optimisation verification, writes a certificate",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", help="model checkpoint, ground-truth .npz or reference directory")
    p.add_argument("--epsilon", type=float, default=1e-3, help="violation level (default 1e-3)")
    p.add_argument("--beta", type=float, default=1e-16, help="confidence parameter (1e-16)")
    p.add_argument("--seed", type=int, default=0, help="run seed")
    p.add_argument("--exact-n", action="store_true",
                   help="size N by the exact binomial tail instead of the paper's bound")
    p.add_argument("--robust-k", type=int, default=0, metavar="K",
                   help="accept up to K failures in the final sample")
    p.add_argument("--n-samples", type=int, default=None, help="override N (checked)")
    p.add_argument("--max-iterations", type=int, default=20, help="M (default 20)")
    p.add_argument("--dt", type=float, default=0.0025, help="rollout step (default 0.0025)")
    p.add_argument("--integrator", default="euler", choices=("euler", "rk4"))
    p.add_argument("--batch-size", type=int, default=65536, help="rollout chunk size")
    p.add_argument("--shard-size", type=int, default=8192, help="states per shard")
    p.add_argument("--dt-check-samples", type=int, default=2000,
                   help="states re-run at dt/2 (0: skip)")
    p.add_argument("--validate", type=int, default=0, metavar="N",
                   help="validate on N fresh samples of the recovered set (e.g. 1000000)")
    p.add_argument("--journal", default=None, metavar="PATH",
                   help="JSONL record of finished shards; rerunning resumes from it")
    p.add_argument("--refined", type=int, default=0, metavar="BINS",
                   help="refined (binned) correction with BINS bins instead of the uniform one")
    p.add_argument("--refined-train", type=int, default=20000, metavar="N",
                   help="rollouts that train the refined correction's predictor")
    p.add_argument("--refined-target", choices=("error", "cost"), default="error",
                   help="what the bin predictor learns: V - J (default) or the cost J (paper)")
    p.add_argument("--ray", action="store_true", help="run shards on Ray (extra 'distributed')")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    p.add_argument("--out", default=None, metavar="CERT.json", help="certificate path")
    p.add_argument("--json", action="store_true", help="also print the certificate")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_verify)
