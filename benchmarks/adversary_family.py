"""Does the adversary matter? Certificates against the learned best response and against a family,
scored by a game grid.

For each row (a learned value function, the system it is verified for, and that system's game
grid from ``hjr ground-truth``):

1. ``verify`` twice at the same setting and seed: against the disturbance's best response to the
   learned value alone (the paper's rollout), and against the family (best response, ``R``
   random bang-bang signals, the cross-entropy falsifier; :mod:`safety_filter.verification.rollout`);
2. for each level: the recovered set's false-safe fraction of the domain against the grid's true
   safe set (:func:`hj_envs.metrics.compare_sets`, ``--states`` uniform states), and the
   fraction of ``--captures`` states sampled in the recovered set that the grid's *optimal*
   pursuer (``d*(x, grad V_grid)``) captures under the value-induced control;
3. the cost of each certificate in state-steps, split by family member.

Rows (``--rows``; each needs its files, made by the commands below):

* ``air3d``: ``runs/air3d`` (``hjr train air3d --preset cpu --out runs/air3d``), pursuer turn
  rate 3, grid ``runs/air3d-gt101.npz`` (``hjr ground-truth air3d --grid 101 --out ...``);
* ``air3d-wp1``, ``air3d-wp0``: a short training (the 4-minute run a new user tries) with
  ``--param pursuer_omega=1.0`` (``0.0``): ``hjr train air3d --preset cpu --param
  pursuer_omega=1.0 --steps 2000 --curriculum-steps 1500 --points 4000 --out runs/air3d-wp1s``,
  verified for the full game (``omega_p = 3``): a network that under-estimates the pursuer;
* ``air3d-perturbed``: ``runs/air3d`` with every weight perturbed by 5% of its layer's standard
  deviation (seeded): a deliberately wrong gradient;
* ``windy-car``: ``runs/d3a-wind`` (``hjr train dubins3d-avoid-wind --preset cpu ...``), grid
  ``runs/d3a-wind-gt101.npz``;
* ``air3d-shipped``: the shipped ``air3d`` model (``training/pretrained/air3d.json``; its
  fine-tuning commands are in its metadata), grid ``runs/air3d-gt101.npz``.

    python benchmarks/adversary_family.py --rows air3d windy-car      # bench-results/...
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _output import add_out_argument, merge_row  # noqa: E402

ROWS = {
    "air3d": ("runs/air3d/model.json", {}, "runs/air3d-gt101.npz", None),
    "air3d-wp1": ("runs/air3d-wp1s/model.json", {}, "runs/air3d-gt101.npz", None),
    "air3d-wp0": ("runs/air3d-wp0s/model.json", {}, "runs/air3d-gt101.npz", None),
    "air3d-perturbed": ("runs/air3d/model.json", {}, "runs/air3d-gt101.npz", 0.05),
    "windy-car": ("runs/d3a-wind/model.json", {}, "runs/d3a-wind-gt101.npz", None),
    "air3d-shipped": ("training/pretrained/air3d.json", {}, "runs/air3d-gt101.npz", None),
}


def _perturb(vf, scale: float, seed: int = 0):
    out = copy.deepcopy(vf)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in out.net.parameters():
            spread = p.std(correction=0) if p.numel() > 1 else p.abs().mean()
            p.add_(scale * spread * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return out


def _captures(vf, grid, delta: float, n: int, config, seed: int = 1) -> dict:
    """The grid's optimal pursuer against the value-induced control, from ``n`` states of the
    recovered set: the fraction captured within the horizon."""
    from safety_filter.verification.rollout import _rollout_chunk
    from safety_filter.verification.sampling import sample_level_set

    system = vf.system
    x = sample_level_set(vf, n, delta, torch.Generator().manual_seed(seed), torch.float32,
                         "cpu")[0]
    horizon = float(system.horizon)

    def optimal(k, idx, xs):
        _, grad = grid.value_and_gradient(xs.float(), max(horizon - k * config.dt, 0.0))
        return system.optimal_disturbance(xs.float(), grad).to(xs.dtype)

    with torch.no_grad():
        failed, _, _, _ = _rollout_chunk(vf, x, config, False, optimal)
    return {"states": int(x.shape[0]), "captured": int(failed.sum()),
            "fraction": float(failed.float().mean())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    p.add_argument("--epsilon", type=float, default=1e-2)
    p.add_argument("--beta", type=float, default=1e-6)
    p.add_argument("--states", type=int, default=400_000, help="grid comparison states")
    p.add_argument("--captures", type=int, default=20_000, help="optimal-pursuer rollouts")
    p.add_argument("--random-signals", type=int, default=4)
    p.add_argument("--falsifier-iterations", type=int, default=1)
    p.add_argument("--falsifier-samples", type=int, default=8)
    p.add_argument("--falsifier-pieces", type=int, default=5)
    add_out_argument(p, "adversary_family.json", merges=True)
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    from hj_envs.ground_truth import load_ground_truth
    from hj_envs.metrics import compare_sets
    from hj_envs.systems import make_system
    from safety_filter import verify
    from safety_filter.verification.rollout import RolloutConfig
    from training.io import load_value_function

    base = RolloutConfig()
    family = RolloutConfig(random_signals=args.random_signals, signal_period=0.1,
                           falsifier_iterations=args.falsifier_iterations,
                           falsifier_samples=args.falsifier_samples,
                           falsifier_pieces=args.falsifier_pieces)
    for name in args.rows:
        model, params, grid_path, noise = ROWS[name]
        if not (ROOT / model).is_file() or not (ROOT / grid_path).is_file():
            print(f"{name}: missing {model} or {grid_path}; skipped", flush=True)
            continue
        vf = load_value_function(ROOT / model)
        if name.startswith("air3d-wp"):  # verify for the full game, whatever it was trained on
            vf.system = make_system("air3d", **params)
        if noise:
            vf = _perturb(vf, noise)
        grid = load_ground_truth(ROOT / grid_path)
        row = {"model": model, "grid": grid_path, "system": vf.system.spec(),
               "epsilon": args.epsilon, "beta": args.beta, "perturbation": noise}
        for label, cfg in (("best-response", base), ("family", family)):
            t0 = time.perf_counter()
            res = verify(vf, args.epsilon, args.beta, seed=0, rollout_config=cfg,
                         progress=False, dt_check_samples=0)
            secs = time.perf_counter() - t0
            steps = sum(h.get("state_steps", 0) for h in res.history)
            cmp = compare_sets(vf, grid, delta=res.delta, n_samples=args.states, seed=7)
            row[label] = {
                "delta": res.delta, "certified": res.certified, "n_samples": res.n_samples,
                "state_steps": steps, "seconds": secs, "adversary": res.adversary,
                "recovered_fraction": cmp.recovered_fraction,
                "recovered_false_safe": cmp.recovered_false_safe,
                "learned_false_safe": cmp.false_safe, "iou": cmp.iou,
                "optimal_pursuer": _captures(vf, grid, res.delta, args.captures, cfg),
            }
            print(f"{name} [{label}]: delta {res.delta:.5g}, recovered {cmp.recovered_fraction:.4f}"
                  f", false-safe {cmp.recovered_false_safe:.2e} (grid), optimal pursuer captures "
                  f"{row[label]['optimal_pursuer']['captured']}/"
                  f"{row[label]['optimal_pursuer']['states']}, {steps:,d} state-steps, "
                  f"{secs:.0f} s", flush=True)
        merge_row(args.out, name, row)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
