"""Verification-guided refinement, per round: wall time, learned and certified volume, validation.

For each system it refines a starting model with :func:`training.refine` and the scenario
evaluator (:func:`safety_filter.verification.round_evaluation.scenario_evaluator`: per round a pilot-method
verification at ``epsilon = 1e-3, beta = 1e-6``, probe rollouts, and a validation of the round's
certified set on ``--validate`` fresh states), then verifies the best round and round 0 at the
paper's setting (``epsilon = 1e-3, beta = 1e-16``) and keeps the larger certified set
(:func:`safety_filter.verification.round_evaluation.certify_final`). Starting models: the shipped
``dubins3d-avoid``,
``multi-vehicle-collision`` and ``rocket-landing``, and the paper's published poor Dubins3D avoid
network (``poor``, from ``../shared/reference/``). Run directories live in ``--runs`` (default
``runs/bench-refine/<system>``) and are resumed, so the benchmark can be run in pieces
(``--max-rounds``). Results: ``--out`` (default ``bench-results/refine.json``; one entry per
system, merged into an existing file) and ``FIGURE_DIR/refine-certified-vs-wall.png``
(``--figure-dir``, default ``bench-results``); with ``--figures`` also
``FIGURE_DIR/refine-<system>-rounds.png`` (learned and certified sets, Dubins3D with the true
boundary, for round 0, the best and the last round). The committed records: ``--out
benchmarks/results/refine.json --figure-dir docs/figures``.

    python benchmarks/refine.py --systems rocket-landing --max-rounds 4     # a piece
    python benchmarks/refine.py --systems rocket-landing                     # finish it
    python benchmarks/refine.py --plot-only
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

from _output import add_out_argument, default_out, say_updating  # noqa: E402

from hj_envs.cpu import set_threads  # noqa: E402
from safety_filter.trust.certificate import write_json_atomic  # noqa: E402
from safety_filter.verification.round_evaluation import certify_final, scenario_evaluator  # noqa: E402
from training.retraining import RefineConfig, refine  # noqa: E402

REFERENCE = (ROOT / ".." / "shared" / "reference" / "deepreach-verification").resolve()
#: the name of the certified-volume-against-wall-time figure in ``--figure-dir``
FIGURE_NAME = "refine-certified-vs-wall.png"

#: per system: the refinement config and the evaluator's probes
SETTINGS = {
    "rocket-landing": dict(config=dict(rounds=12, steps_per_round=500, lr_decay=0.5, patience=8),
                           probes=10000),
    "multi-vehicle-collision": dict(config=dict(rounds=12, steps_per_round=500, lr_decay=0.5,
                                                patience=3),
                                    probes=10000),
    # the rocket continued from round 3 of the run above (whose rate had decayed 8x), steadier rate
    "rocket-landing:cont": dict(config=dict(rounds=10, steps_per_round=500, lr=1e-4,
                                            lr_decay=0.85, patience=8), probes=10000,
                                start=ROOT / "runs" / "bench-refine" / "rocket-landing" /
                                "rounds" / "round-003"),
    # the state-constrained rocket (land without leaving the position box), from its 8000-step
    # CPU run (hjr train rocket-landing --preset cpu --steps 8000 --curriculum-steps 6000)
    "rocket-landing:ra": dict(config=dict(rounds=6, steps_per_round=500, lr=1e-4, lr_decay=0.85,
                                          patience=3), probes=10000,
                              start=ROOT / "runs" / "rocket-ra"),
    # its best round (2) continued with the class-balanced rollout loss at a lower rate: later
    # rounds of the run above grew the learned set into failing states
    "rocket-landing:ra-balanced": dict(config=dict(rounds=5, steps_per_round=500, lr=5e-5,
                                                   failure_weight=5.0, patience=3),
                                       probes=10000,
                                       start=ROOT / "runs" / "bench-refine" /
                                       "rocket-landing:ra" / "rounds" / "round-002"),
    # the rocket's recipe on the 9-D model: the pooled run's round 2 (its best at beta 1e-6),
    # continued with the class-balanced loss at a lower rate
    "multi-vehicle-collision:pooled-balanced": dict(
        config=dict(rounds=6, steps_per_round=400, lr=5e-5, supervision_weight=0.2,
                    failure_weight=5.0, focus_points=4000, patience=3), probes=20000,
        start=ROOT / "runs" / "bench-refine" / "multi-vehicle-collision" / "rounds" /
        "round-002"),
    # a variant: stronger rollout supervision, more focus points, more probes, lower rate
    "multi-vehicle-collision:strong": dict(config=dict(rounds=8, steps_per_round=400, lr=1e-4,
                                                       supervision_weight=5.0, focus_points=4000,
                                                       patience=3), probes=20000),
    # class-balanced rollout loss: failed rollouts weigh as much as the (many) sound bounds
    "multi-vehicle-collision:balanced": dict(config=dict(rounds=8, steps_per_round=400, lr=5e-5,
                                                         supervision_weight=0.2,
                                                         failure_weight=5.0, focus_points=4000,
                                                         patience=3), probes=20000),
    # balanced loss and a third of the probes in the band just inside the verified level
    "multi-vehicle-collision:band": dict(config=dict(rounds=6, steps_per_round=400, lr=5e-5,
                                                     supervision_weight=0.2, failure_weight=5.0,
                                                     focus_points=4000, patience=3),
                                         probes=20000, band_probe_share=0.34),
    "poor:balanced": dict(config=dict(rounds=8, steps_per_round=200, lr=5e-5, points=2000,
                                      focus_points=500, band_points=500, supervision_points=1000,
                                      supervision_weight=0.2, failure_weight=5.0, patience=3),
                          probes=4000),
    # the poor network with more training per round, stronger rollout supervision, 5x probes
    "poor:strong": dict(config=dict(rounds=6, steps_per_round=500, lr=5e-5, points=2000,
                                    focus_points=2000, band_points=1000, supervision_points=2000,
                                    supervision_weight=1.0, failure_weight=5.0, patience=3),
                        probes=20000),
    # poor:strong's best round (1) continued with twice the training per round at a decaying,
    # lower rate: its later rounds had lowered the probe failures but raised delta-hat
    "poor:long": dict(config=dict(rounds=6, steps_per_round=1000, lr=3e-5, lr_decay=0.8,
                                  points=2000, focus_points=2000, band_points=1000,
                                  supervision_points=2000, supervision_weight=1.0,
                                  failure_weight=5.0, patience=3),
                      probes=20000,
                      start=ROOT / "runs" / "bench-refine" / "poor:strong" / "rounds" / "round-001"),
    "dubins3d-avoid": dict(config=dict(rounds=6, steps_per_round=300, lr=5e-5,
                                       supervision_weight=0.2, failure_weight=5.0, patience=3),
                           probes=10000),
    "poor": dict(config=dict(rounds=8, steps_per_round=200, points=2000, focus_points=500,
                             band_points=500, supervision_points=1000, patience=3),
                 probes=4000),
}


def load_start(name: str):
    name = name.split(":")[0]  # "model:variant" starts from the model
    if name == "poor":
        from training import import_reference

        path = REFERENCE / "dubins3d-avoid-poor"
        if not path.exists():
            raise SystemExit(f"the published poor network is not at {path}")
        return import_reference(path)
    from training import load_pretrained

    return load_pretrained(name)


def run_system(name: str, runs: Path, validate: int, max_rounds: int | None, threads: int,
               rounds: int | None = None, validate_final: int = 0) -> dict:
    s = SETTINGS[name]
    start = s.get("start")
    cfg = dict(s["config"], **({} if rounds is None else {"rounds": rounds}))
    config = RefineConfig(**cfg, threads=threads, progress=False)
    evaluate = scenario_evaluator(epsilon=1e-3, beta=1e-6, probes=s["probes"],
                                  validate_samples=validate,
                                  band_probe_share=s.get("band_probe_share", 0.0))
    out = runs / name
    t0 = time.perf_counter()
    if start is not None:
        from training.io import load_value_function

        vf = load_value_function(start)
    else:
        vf = load_start(name)
    res = refine(vf, evaluate, out, config, resume=True, max_rounds=max_rounds)
    wall = 0.0
    rounds = []
    for h in res.history:
        wall += h.get("evaluate_s", 0.0)
        rounds.append({"round": h["round"], "wall_s_at_evaluation": wall,
                       "learned_volume": h["learned_volume"],
                       "certified_volume": h["certified_volume"], "delta": h["delta"],
                       "validation": h.get("validation"),
                       "probe_failures_in_learned_set": h.get("probe_failures_in_learned_set"),
                       "train_losses": h.get("train_losses"), "train_s": h.get("train_s")})
        wall += h.get("train_s", 0.0) or 0.0
    record = {"system": name, "start": str(start or name.split(":")[0]),
              "settings": {"refine": config.to_dict(), "probes": s["probes"],
                                           "round_epsilon": 1e-3, "round_beta": 1e-6,
                                           "validate": validate},
              "rounds": rounds, "best_round": res.best_round,
              "best_certified_volume": res.best_certified_volume, "stopped": res.stopped,
              "session_wall_s": time.perf_counter() - t0}
    if not res.stopped.startswith("paused"):
        t1 = time.perf_counter()
        vf, final, chosen, volumes = certify_final(res, 1e-3, 1e-16, 0)
        x = vf.system.sample_domain(200_000, torch.Generator().manual_seed(11))
        with torch.no_grad():
            v = vf.value(x, torch.full((x.shape[0],), vf.system.horizon))
        learned = v > 0 if final.mode == "avoid" else v < 0
        record["paper_setting"] = {"delta": final.delta, "certified": final.certified,
                                   "round": chosen, "certified_volume": volumes[chosen],
                                   "certified_volume_by_round": {str(k): w for k, w in
                                                                 volumes.items()},
                                   "learned_volume": float(learned.float().mean()),
                                   "seconds": time.perf_counter() - t1}
        if validate_final and final.certified:
            from safety_filter.verification.validate import validate as validate_run

            rep = validate_run(vf, final, validate_final, 0, progress=False)
            record["paper_setting"]["validation"] = rep.to_dict()
    return record


def plot(results: dict, figure_dir: Path) -> None:
    """Certified and learned volume per round against wall time, every system."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name, rec in results["systems"].items():
        t = [r["wall_s_at_evaluation"] / 60 for r in rec["rounds"]]
        c = [r["certified_volume"] for r in rec["rounds"]]
        lv = [r["learned_volume"] for r in rec["rounds"]]
        line, = ax.plot(t, c, "o-", label=f"{name}: certified")
        ax.plot(t, lv, "--", color=line.get_color(), alpha=0.6, label=f"{name}: learned")
    ax.set_xlabel("wall time of refinement (min, one CPU thread)")
    ax.set_ylabel("fraction of the domain")
    ax.set_title("Verification-guided refinement: certified volume per round")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    figure_dir.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(figure_dir / FIGURE_NAME, dpi=120)


def _round_figure(name: str, vf, delta: float, title: str):
    from hj_envs import plotting

    name = name.split(":")[0]
    if name == "rocket-landing":
        return plotting.plot_rocket_slices(vf, delta, n_trajectories=3, resolution=121,
                                           title=title)
    if name == "multi-vehicle-collision":
        return plotting.plot_multivehicle_slices(vf, delta, resolution=121, title=title)
    truth = None
    gt = ROOT / "tests" / "fixtures" / "dubins3d-avoid-gt.npz"
    if gt.exists():
        from hjr.loading import load_model

        truth = load_model(str(gt))
    return plotting.plot_dubins3d_slices(learned=vf, delta=delta, truth=truth, resolution=121,
                                         title=title)


def round_figures(results: dict, runs: Path, figure_dir: Path) -> None:
    """Per system: slices of the learned and certified sets (Dubins3D: and the true boundary)
    for round 0, the best round and the last round, stacked in one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg
    import matplotlib.pyplot as plt

    from training.io import load_value_function

    for name, rec in results["systems"].items():
        rows = sorted({0, max(rec["best_round"], 0), rec["rounds"][-1]["round"]})
        images = []
        for r in rows:
            path = runs / name / "rounds" / f"round-{r:03d}"
            if not (path / "model.json").exists():
                continue
            vf = load_value_function(path)
            h = rec["rounds"][r]
            label = "best, " if r == rec["best_round"] else ""
            fig = _round_figure(name, vf, h["delta"] if h["certified_volume"] > 0 else None,
                                f"{name}, round {r} ({label}learned {h['learned_volume']:.3f}, "
                                f"certified {h['certified_volume']:.3f} of the domain)")
            tmp = figure_dir / f".refine-{name.replace(':', '-')}-{r}.png"
            fig.savefig(tmp, dpi=90)
            plt.close(fig)
            images.append(mpimg.imread(tmp))
            tmp.unlink()
        if not images:
            continue
        h = sum(im.shape[0] for im in images)
        w = max(im.shape[1] for im in images)
        fig = plt.figure(figsize=(w / 90, h / 90), dpi=90)
        y = 1.0
        for im in images:
            frac = im.shape[0] / h
            ax = fig.add_axes([0, y - frac, im.shape[1] / w, frac])
            ax.imshow(im)
            ax.axis("off")
            y -= frac
        fig.savefig(figure_dir / f"refine-{name.replace(':', '-')}-rounds.png", dpi=90)
        plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--runs", type=Path, default=ROOT / "runs" / "bench-refine")
    ap.add_argument("--validate", type=int, default=20000,
                    help="fresh states validating each round's certified set")
    ap.add_argument("--max-rounds", type=int, default=None, help="pause after this round")
    ap.add_argument("--rounds", type=int, default=None,
                    help="override the rounds of the settings (a run resumed with fewer rounds "
                         "than it has done ends there and is certified)")
    ap.add_argument("--validate-final", type=int, default=0,
                    help="fresh states validating the final (paper-setting) certificate; 0: none")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--plot-only", action="store_true")
    ap.add_argument("--figures", action="store_true",
                    help="also draw the sets of round 0, the best and the last round per system")
    add_out_argument(ap, "refine.json", merges=True)
    ap.add_argument("--figure-dir", type=Path, default=Path(default_out("")),
                    help="where the PNGs go (default bench-results; docs/figures for the "
                         "committed ones)")
    args = ap.parse_args()
    set_threads(args.threads)
    out = Path(args.out)
    say_updating(out)
    results = json.loads(out.read_text()) if out.exists() else {"systems": {}}
    if not args.plot_only:
        for name in args.systems:
            rec = run_system(name, args.runs, args.validate, args.max_rounds, args.threads,
                             args.rounds, args.validate_final)
            # re-read: another process may have written other systems meanwhile
            results = json.loads(out.read_text()) if out.exists() else {"systems": {}}
            results["systems"][name] = rec
            results["machine"] = {"cpu": platform.machine(), "torch": torch.__version__,
                                  "threads": args.threads}
            write_json_atomic(out, results)
            best = rec["rounds"][rec["best_round"]] if rec["best_round"] >= 0 else None
            print(f"{name}: {len(rec['rounds'])} evaluations, best round {rec['best_round']} "
                  f"certified {rec['best_certified_volume']:.4f} "
                  f"(learned {best['learned_volume']:.4f}) -- {rec['stopped']}"
                  if best else f"{name}: no round certified")
            if "paper_setting" in rec:
                print(f"  paper setting: {rec['paper_setting']}")
    plot(results, args.figure_dir)
    if args.figures:
        round_figures(results, args.runs, args.figure_dir)


if __name__ == "__main__":
    main()
