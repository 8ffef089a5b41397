"""Is the pilot method's delta-hat distributed like the paper method's? Seeds 0-9 of both.

    python benchmarks/verify_spread.py [--out PATH] [--force]

Reads the recorded runs of :func:`safety_filter.verification.verify` at the paper's setting (eps 1e-3,
beta 1e-16) on the published expert and poor Dubins3D avoid networks:

* ``verify_cost_seeds_paper.json`` -- ``method="paper"``, seeds 0-4;
* ``verify_cost.json`` (seed 0) and ``verify_cost_seeds_pilot.json`` (seeds 1-4) -- the pilot
  method (the default);
* ``verify_cost_seeds_5_9.json`` -- both methods, seeds 5-9
  (``python benchmarks/verify_cost.py --seeds 5 6 7 8 9 --models poor expert
  --methods paper pilot --json benchmarks/results/verify_cost_seeds_5_9.json``).

Per network it reports how many of a group of five runs fall outside the range of the paper
method's seeds 0-4, with the exact probability of at least that many when both groups come from
one distribution (exchangeability: of ten i.i.d. values, any five are the reference with equal
chance; a single fresh value falls outside the range of five with probability 2/6), for the pilot
method's seeds 0-4 and 5-9 and, as the yardstick, the paper method's own seeds 5-9. It also gives
the exact two-sided Wilcoxon rank-sum p-value of pilot (seeds 0-9) against paper (seeds 0-9), the
medians, and the ranges and interquartile ranges of both. Writes ``--out`` (default
``bench-results/verify_spread.json``; an existing file is refused unless ``--force``). The
committed record: ``python benchmarks/verify_spread.py --out benchmarks/results/verify_spread.json``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
from math import comb
from pathlib import Path

from _output import add_force_argument, add_out_argument, check_new

RESULTS = Path(__file__).resolve().parent / "results"
NETWORKS = {"expert": "dubins3d-avoid-expert", "poor": "dubins3d-avoid-poor"}


def load_runs(results: Path = RESULTS) -> dict[tuple[str, str], dict[int, float]]:
    """``{(network, method): {seed: delta_hat}}`` from the four recorded files."""
    out: dict[tuple[str, str], dict[int, float]] = {}

    def put(net, method, seed, delta):
        out.setdefault((net, method), {})[int(seed)] = float(delta)

    paper = json.loads((results / "verify_cost_seeds_paper.json").read_text())
    for key, run in paper["runs"].items():
        name, seed = key.split("/")
        net = next(k for k, v in NETWORKS.items() if v == name)
        put(net, "paper", seed, run["delta"])
    for fname in ("verify_cost.json", "verify_cost_seeds_pilot.json",
                  "verify_cost_seeds_5_9.json"):
        path = results / fname
        if not path.exists():
            continue
        for run in json.loads(path.read_text())["runs"]:
            if run["model"] in NETWORKS and run.get("status") == "converged":
                put(run["model"], run["method"], run["seed"], run["delta"])
    return out


def outside_count_tail(k: int, ref: int = 5, new: int = 5) -> float:
    """``P[at least k of new values fall outside [min, max] of ref values]`` when all
    ``ref + new`` are i.i.d. continuous: every split of the ranks ``0..ref+new-1`` is equally
    likely; counted exactly."""
    n = ref + new
    hits = total = 0
    for chosen in itertools.combinations(range(n), ref):
        lo, hi = chosen[0], chosen[-1]
        outside = sum(1 for r in range(n) if r not in chosen and (r < lo or r > hi))
        total += 1
        hits += outside >= k
    return hits / total


def rank_sum_p(a: list[float], b: list[float]) -> float:
    """Exact two-sided p-value of the Wilcoxon rank-sum statistic of ``a`` among ``a + b`` (no
    ties): the number of ways to pick ``len(a)`` of the ranks ``1..n`` with each sum, by dynamic
    programming, then ``2 * min(P[S <= s], P[S >= s])``, capped at 1."""
    pooled = sorted(a + b)
    s = sum(pooled.index(x) + 1 for x in a)
    n, m = len(pooled), len(a)
    ways = [[0] * (n * (n + 1) // 2 + 1) for _ in range(m + 1)]  # ways[j][t]: j ranks, sum t
    ways[0][0] = 1
    for r in range(1, n + 1):
        for j in range(min(m, r), 0, -1):
            row, prev = ways[j], ways[j - 1]
            for t in range(len(row) - 1, r - 1, -1):
                row[t] += prev[t - r]
    total = comb(n, m)
    low = sum(ways[m][: s + 1]) / total
    high = sum(ways[m][s:]) / total
    return min(1.0, 2.0 * min(low, high))


def _iqr(v: list[float]) -> float:
    q = statistics.quantiles(v, n=4, method="inclusive")
    return q[2] - q[0]


def summarise(runs: dict) -> dict:
    out = {}
    for net in NETWORKS:
        paper, pilot = runs.get((net, "paper"), {}), runs.get((net, "pilot"), {})
        ref = [paper[s] for s in range(5) if s in paper]
        if len(ref) < 5:
            continue
        lo, hi = min(ref), max(ref)
        rec = {"paper_seeds_0_4_range": [lo, hi], "groups": {}}
        for label, src, seeds in (("pilot seeds 0-4", pilot, range(5)),
                                  ("pilot seeds 5-9", pilot, range(5, 10)),
                                  ("paper seeds 5-9", paper, range(5, 10))):
            vals = {s: src[s] for s in seeds if s in src}
            if len(vals) < 5:
                continue
            outside = [s for s, v in vals.items() if not lo <= v <= hi]
            rec["groups"][label] = {"delta": vals, "outside": outside,
                                    "p_at_least_as_many_outside":
                                    outside_count_tail(len(outside))}
        a = [pilot[s] for s in range(10) if s in pilot]
        b = [paper[s] for s in range(10) if s in paper]
        if len(a) >= 2 and len(b) >= 2:
            rec["pilot_vs_paper"] = {
                "seeds": [len(a), len(b)], "rank_sum_p_two_sided": rank_sum_p(a, b),
                "median": [statistics.median(a), statistics.median(b)],
                "range": [max(a) - min(a), max(b) - min(b)],
                "iqr": [_iqr(a), _iqr(b)] if min(len(a), len(b)) >= 4 else None}
        out[net] = rec
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_out_argument(p, "verify_spread.json")
    add_force_argument(p)
    args = p.parse_args(argv)
    check_new(args.out, force=args.force)
    summary = summarise(load_runs())
    for net, rec in summary.items():
        lo, hi = rec["paper_seeds_0_4_range"]
        print(f"{net}: paper seeds 0-4 span [{lo:.6g}, {hi:.6g}]")
        for label, g in rec["groups"].items():
            print(f"  {label}: {len(g['outside'])} of 5 outside (seeds {g['outside']}); "
                  f"P[>= that many | one distribution] = {g['p_at_least_as_many_outside']:.3f}")
        if "pilot_vs_paper" in rec:
            c = rec["pilot_vs_paper"]
            print(f"  pilot vs paper ({c['seeds'][0]} vs {c['seeds'][1]} seeds): rank-sum p = "
                  f"{c['rank_sum_p_two_sided']:.3f}, medians {c['median'][0]:.6g} / "
                  f"{c['median'][1]:.6g}, ranges {c['range'][0]:.3g} / {c['range'][1]:.3g}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"networks": summary}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
