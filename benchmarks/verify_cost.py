"""Cost of a certificate: evaluated state-steps and wall time, both verification methods.

For each value function -- the four shipped models (``training.load_pretrained``) and the paper's
published Dubins3D avoid networks, expert and poor (``../shared/reference/deepreach-verification``,
via ``training.import_reference``) -- it runs :func:`safety_filter.verification.verify` at the paper's setting
(``epsilon = 1e-3``, ``beta = 1e-16``, Euler, ``dt = 0.0025``) with ``method="paper"`` (Algorithm 1
as published, ``N = 75,683`` per iteration) and ``method="pilot"`` (the default: pilot tests locate
the level, one confirming test of the exact binomial ``N`` certifies it), one seed after the other,
in one process and on the same thread count, and records per run: delta-hat, tests, ``N``,
evaluated state-steps (rollout steps of value-and-gradient; rejection sampling's value-only
evaluations are reported apart as candidates), wall and CPU seconds. The summary gives the medians
over the seeds per model and method and the ratio of the methods' medians.

    python benchmarks/verify_cost.py                      # seed 0, all six: ~12 min on one core
    python benchmarks/verify_cost.py --seeds 0 1 2 --models dubins3d-avoid expert

Writes ``--json`` (default ``bench-results/verify_cost.json``; an existing file is refused unless
``--force``). The committed records: ``--json benchmarks/results/verify_cost.json`` (and
``verify_cost_seeds_*.json`` with the seeds and methods their names say).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch
from _output import add_force_argument, add_out_argument, check_new

REFERENCE = Path(__file__).resolve().parents[1] / ".." / "shared" / "reference" / \
    "deepreach-verification"
REFERENCE = REFERENCE.resolve()
SHIPPED = ("dubins3d-avoid", "dubins3d-reach", "multi-vehicle-collision", "rocket-landing")
PUBLISHED = {"expert": "dubins3d-avoid-expert", "poor": "dubins3d-avoid-poor"}


def _load(name: str):
    if name in PUBLISHED:
        from training import import_reference

        return import_reference(REFERENCE / PUBLISHED[name])
    from training import load_pretrained

    return load_pretrained(name)


def run(models, seeds, methods, epsilon, beta, out_path) -> dict:
    from safety_filter import verify

    results = {"settings": {"epsilon": epsilon, "beta": beta, "seeds": list(seeds),
                            "methods": list(methods), "threads": torch.get_num_threads(),
                            "torch": torch.__version__, "machine": platform.machine(),
                            "cpus": os.cpu_count()},
               "runs": [], "summary": {}}
    for name in models:
        vf = _load(name)
        for seed in seeds:
            for method in methods:
                w0, c0 = time.perf_counter(), time.process_time()
                r = verify(vf, epsilon, beta, seed=seed, method=method, progress=False,
                           dt_check_samples=0)
                rec = {"model": name, "seed": seed, "method": method, "delta": r.delta,
                       "status": r.status, "tests": r.iterations, "n_samples": r.n_samples,
                       "samples_rolled_out": sum(h["samples"] for h in r.history),
                       "state_steps": sum(h["state_steps"] for h in r.history),
                       "candidates": sum(h["candidates"] or 0 for h in r.history),
                       "wall_s": time.perf_counter() - w0, "cpu_s": time.process_time() - c0,
                       "kinds": [h.get("test", "iteration") for h in r.history],
                       "failures": [h["failures"] for h in r.history]}
                results["runs"].append(rec)
                print(f"{name:24s} seed {seed} {method:5s} delta {r.delta:+.6g} "
                      f"({r.status}, {r.iterations} tests) {rec['state_steps']:>9,d} state-steps "
                      f"{rec['wall_s']:7.1f} s wall {rec['cpu_s']:7.1f} s cpu", flush=True)
                _summarise(results)
                if out_path:
                    Path(out_path).parent.mkdir(parents=True, exist_ok=True)
                    Path(out_path).write_text(json.dumps(results, indent=1))
    return results


def _summarise(results: dict) -> None:
    summary = {}
    for rec in results["runs"]:
        s = summary.setdefault(rec["model"], {}).setdefault(rec["method"], {
            "state_steps": [], "wall_s": [], "cpu_s": [], "delta": []})
        for key in ("state_steps", "wall_s", "cpu_s", "delta"):
            s[key].append(rec[key])
    for by in summary.values():
        for s in by.values():
            for key in ("state_steps", "wall_s", "cpu_s", "delta"):
                s[f"median_{key}"] = statistics.median(s[key])
        if "paper" in by and "pilot" in by:
            by["pilot_over_paper"] = {
                k: by["pilot"][f"median_{k}"] / by["paper"][f"median_{k}"]
                for k in ("state_steps", "wall_s", "cpu_s")}
    results["summary"] = summary


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", nargs="+", default=[*SHIPPED, *PUBLISHED],
                   help=f"shipped names and/or {sorted(PUBLISHED)}")
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--methods", nargs="+", default=["paper", "pilot"])
    p.add_argument("--epsilon", type=float, default=1e-3)
    p.add_argument("--beta", type=float, default=1e-16)
    p.add_argument("--threads", type=int, default=1)
    add_out_argument(p, "verify_cost.json", flag="--json")
    add_force_argument(p)
    args = p.parse_args(argv)
    check_new(args.json, force=args.force)
    torch.set_num_threads(args.threads)
    res = run(args.models, args.seeds, args.methods, args.epsilon, args.beta, args.json)
    print("\nmedians over seeds", args.seeds)
    for model, by in res["summary"].items():
        for method in args.methods:
            s = by[method]
            print(f"{model:24s} {method:5s} {s['median_state_steps']:>10,.0f} state-steps "
                  f"{s['median_wall_s']:7.1f} s wall  delta {s['median_delta']:+.6g}")
        if "pilot_over_paper" in by:
            r = by["pilot_over_paper"]
            print(f"{'':24s} pilot / paper: state-steps {r['state_steps']:.3f}, wall "
                  f"{r['wall_s']:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
