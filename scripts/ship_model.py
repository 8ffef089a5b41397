"""Ship a model: copy its weights into ``training/pretrained/<name>``, certify it at the paper's
setting with a 1M-sample validation, and write the signed certificate beside the others.

    python scripts/ship_model.py rocket-landing --from runs/bench-refine/rocket-landing/best \\
        --note "refined from the 4000-step CPU run" [--validate 1000000] [--key .keys/hjr-project.pem]

The certificate is ``hjr verify NAME --epsilon 1e-3 --beta 1e-16 --validate N`` (pilot method,
Euler, dt = 0.0025, reach rollouts fail on leaving the domain; ``--robust-k K`` lets the confirming
test discard K failures, with N sized for it), sealed and signed with the
project's private key; it is refused (nothing is written) unless it converges and the validation
rate stays below epsilon. Run ``scripts/band_certificates.py --models NAME`` afterwards for the
band file. Results are printed and stored in ``benchmarks/results/shipped_<name>.json``. For a
system with a disturbance input, ``--random-signals R`` and ``--falsifier-iterations I`` make the
certificate (and the validation) hold against the adversary family, not only the best response.
``--journal DIR`` checkpoints both steps (the verification shard by shard, the validation chunk
by chunk of 100,000 states), so that a run longer than a session is done in pieces: rerun the
same command and it goes on where it stopped, with the figures of an uninterrupted run.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("name")
    p.add_argument("--from", dest="source", required=True, help="model directory or .json")
    p.add_argument("--note", default="", help="provenance note stored in the model's metadata")
    p.add_argument("--validate", type=int, default=1_000_000)
    p.add_argument("--key", default=str(ROOT / ".keys" / "hjr-project.pem"))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--robust-k", type=int, default=0,
                   help="failures the confirming test may discard (scenario sampling-and-"
                        "discarding; N grows with k: 39,401 for 0, 213,280 for 100)")
    p.add_argument("--random-signals", type=int, default=0,
                   help="adversary family (systems with a disturbance): random bang-bang signals")
    p.add_argument("--signal-period", type=float, default=0.1)
    p.add_argument("--falsifier-iterations", type=int, default=0,
                   help="adversary family: cross-entropy falsifier iterations per state")
    p.add_argument("--falsifier-samples", type=int, default=8)
    p.add_argument("--falsifier-pieces", type=int, default=5)
    p.add_argument("--journal", default=None, metavar="DIR",
                   help="checkpoint the verification (DIR/verify.jsonl) and the validation "
                        "(DIR/validate.json); the same command resumes an interrupted run")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    from safety_filter.trust.certificate import training_state, write_json_atomic
    from safety_filter.trust.signing import load_private_key
    from safety_filter.verification.result import write_certificate
    from safety_filter.verification.rollout import RolloutConfig
    from safety_filter.verification.validate import validate
    from safety_filter.verification.verify import verify
    from training.io import load_value_function, save_value_function

    key = load_private_key(args.key)
    vf = load_value_function(args.source)
    t0 = time.perf_counter()
    config = RolloutConfig(random_signals=args.random_signals, signal_period=args.signal_period,
                           falsifier_iterations=args.falsifier_iterations,
                           falsifier_samples=args.falsifier_samples,
                           falsifier_pieces=args.falsifier_pieces)
    journal = Path(args.journal) if args.journal else None  # each file makes its own folder
    result = verify(vf, 1e-3, 1e-16, 0, progress=False, robust_k=args.robust_k,
                    rollout_config=config,
                    journal=str(journal / "verify.jsonl") if journal else None)
    verify_s = time.perf_counter() - t0
    print(result.summary())
    if not result.certified:
        raise SystemExit(f"{args.name}: not certified; nothing shipped")
    t1 = time.perf_counter()
    report = validate(vf, result, args.validate, 0, progress=False,
                      journal=str(journal / "validate.json") if journal else None)
    validate_s = time.perf_counter() - t1
    print(report.summary())
    if report.failure_rate >= result.epsilon:
        raise SystemExit(f"{args.name}: validation rate {report.failure_rate:g} is not below "
                         "epsilon; not shipped")
    meta = dict(vf.metadata)
    meta["note"] = args.note or meta.get("note", "")
    meta["shipped_from"] = str(args.source)
    out_json = ROOT / "training" / "pretrained" / f"{args.name}.json"
    vf.metadata = meta
    save_value_function(vf, out_json)
    shipped = load_value_function(out_json)
    assert shipped.fingerprint() == vf.fingerprint()
    result.extra["training_state"] = training_state(shipped)
    result.extra["validation"] = report.to_dict()
    cert = ROOT / "safety_filter" / "certificates" / f"{args.name}.json"
    write_certificate(result, cert, private_key=key)
    x = vf.system.sample_domain(400_000, torch.Generator().manual_seed(3))
    with torch.no_grad():
        v = vf.value(x, torch.full((x.shape[0],), vf.system.horizon))
    avoid = vf.system.mode == "avoid"
    learned = float(((v > 0) if avoid else (v < 0)).float().mean())
    certified = float(((v > result.delta) if avoid else (v < result.delta)).float().mean())
    record = {"name": args.name, "source": str(args.source), "delta": result.delta,
              "adversary": result.adversary,
              "iterations": result.iterations, "verify_s": verify_s, "validate_s": validate_s,
              "validation": report.to_dict(), "learned_volume": learned,
              "certified_volume": certified, "kept": certified / learned if learned else None}
    write_json_atomic(ROOT / "benchmarks" / "results" / f"shipped_{args.name}.json", record)
    print(json.dumps(record, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
