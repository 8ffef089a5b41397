"""Robust certificates (scenario sampling and discarding) against plain ones, at the paper setting.

    python benchmarks/robust_certificates.py --models poor \
        poor-refined=runs/bench-refine/poor:long/rounds/round-001 [--k 100] [--validate 1000000]

For each model (a shipped name, ``poor`` / ``expert`` for the paper's published Dubins3D avoid
networks in ``../shared/reference/``, or a model directory; ``label=source`` names it): the
pilot-method verification at ``epsilon = 1e-3, beta = 1e-16`` (seed 0) with ``robust_k = 0`` and
with ``robust_k = k``, the learned and certified domain fractions on 400,000 states
(:func:`hj_envs.metrics.set_volumes`, seed 3, as ``scripts/ship_model.py``), and a validation of
the robust certificate on ``--validate`` fresh states of its set (its failure rate must stay
below epsilon). Results merge per label into ``--json`` (default
``bench-results/robust_certificates.json``; an existing file is updated, and the script says so).
The committed record: ``--json benchmarks/results/robust_certificates.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _output import add_out_argument, say_updating  # noqa: E402

from safety_filter.trust.certificate import write_json_atomic  # noqa: E402

REFERENCE = (ROOT / ".." / "shared" / "reference" / "deepreach-verification").resolve()


def load(source: str):
    """A value function from a shipped name, ``poor``/``expert`` (the published reference
    directories) or a model path (:func:`hjr.loading.load_model`)."""
    from hjr.loading import load_model

    if source in ("poor", "expert"):
        path = REFERENCE / f"dubins3d-avoid-{source}"
        if not path.exists():
            raise SystemExit(f"the published {source} network is not at {path}")
        source = str(path)
    return load_model(source)


def measure(vf, k: int, validate_n: int) -> dict:
    from hj_envs.metrics import set_volumes
    from safety_filter.verification.validate import validate
    from safety_filter.verification.verify import verify

    out: dict = {}
    for kk in sorted({0, int(k)}):
        t0 = time.perf_counter()
        res = verify(vf, 1e-3, 1e-16, 0, progress=False, robust_k=kk)
        vol = set_volumes(vf, delta=res.delta, n_samples=400_000, seed=3)
        rec = {"delta": res.delta, "status": res.status, "certified": res.certified,
               "n_samples": res.n_samples, "final_failures": res.final_failures,
               "confidence_bound": res.confidence_bound, "verify_s": time.perf_counter() - t0,
               "learned": vol["learned_fraction"],
               "certified_fraction": vol["recovered_fraction"] if res.certified else 0.0}
        rec["kept"] = rec["certified_fraction"] / rec["learned"] if rec["learned"] else None
        if kk == k and res.certified and validate_n:
            t1 = time.perf_counter()
            rep = validate(vf, res, validate_n, 0, progress=False)
            rec["validation"] = rep.to_dict()
            rec["validate_s"] = time.perf_counter() - t1
            rec["validation_below_epsilon"] = rep.failure_rate < res.epsilon
        out[f"k={kk}"] = rec
        print(json.dumps({"k": kk, **{a: b for a, b in rec.items() if a != "validation"}}),
              flush=True)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", nargs="+", required=True, help="SOURCE or LABEL=SOURCE")
    p.add_argument("--k", type=int, default=100, help="failures the robust certificate keeps")
    p.add_argument("--validate", type=int, default=1_000_000)
    p.add_argument("--threads", type=int, default=1)
    add_out_argument(p, "robust_certificates.json", flag="--json", merges=True)
    args = p.parse_args(argv)
    if args.k < 1:
        raise SystemExit("--k must be >= 1")
    torch.set_num_threads(args.threads)
    path = Path(args.json)
    say_updating(path)
    results = json.loads(path.read_text()) if path.exists() else {"models": {}}
    results.update(threads=args.threads, platform=platform.platform(), torch=torch.__version__,
                   epsilon=1e-3, beta=1e-16, method="pilot", seed=0)
    for spec in args.models:
        label, _, source = spec.partition("=") if "=" in spec else (spec, "", spec)
        print(f"== {label} ({source})", flush=True)
        rec = measure(load(source), args.k, args.validate)
        results["models"][label] = {"source": source, "k": args.k, **rec}
        write_json_atomic(path, results)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
