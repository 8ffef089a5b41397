"""Networks on the straight line between two trained value networks of one architecture.

    python scripts/interpolate_models.py A B --alpha 0.75 0.8 --out runs/mix
        [--samples 400000] [--seed 3]

``theta(a) = (1 - a) theta_A + a theta_B``, parameter by parameter, for each ``a`` in
``--alpha`` (any real number; 0 gives A's weights, 1 B's). The result keeps B's system
(its policy settings) and metadata, plus ``interpolated_from`` (both paths and ``a``), and is
written to ``<out>-<a>`` (``model.json`` + ``model.safetensors``). For each ``a`` it prints
the learned safe share of the domain, the fraction of ``--samples`` uniform states (seeded)
with ``V(x, T) > 0`` on avoid systems (``< 0`` on reach systems), which is what the BRT IoU
moves with. A and B must have the same network spec and parameter shapes (``ValueError``
otherwise). docs/classics.md ("Weight interpolation") used it between the cart-pole's
refined and fine-tuned networks.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hj_envs.metrics import sample_batches  # noqa: E402
from training.io import load_value_function, save_value_function  # noqa: E402
from training.value_function import NeuralValueFunction  # noqa: E402


def interpolate(a_path: str | Path, b_path: str | Path, alpha: float) -> NeuralValueFunction:
    """B's value function with parameters ``(1 - alpha) theta_A + alpha theta_B``."""
    b = load_value_function(b_path)
    a = load_value_function(a_path, system=b.system)
    if a.model_spec()["network"] != b.model_spec()["network"]:
        raise ValueError(f"{a_path} and {b_path} have different networks: "
                         f"{a.model_spec()['network']} vs {b.model_spec()['network']}")
    sa, sb = a.net.state_dict(), b.net.state_dict()
    if set(sa) != set(sb) or any(sa[k].shape != sb[k].shape for k in sb):
        raise ValueError(f"{a_path} and {b_path} have different parameter shapes")
    b.net.load_state_dict({k: (1.0 - alpha) * sa[k] + alpha * sb[k] for k in sb})
    b.metadata = {**b.metadata, "interpolated_from": {"a": str(a_path), "b": str(b_path),
                                                      "alpha": float(alpha)}}
    return b


def learned_share(vf: NeuralValueFunction, samples: int, seed: int) -> float:
    """Share of ``samples`` uniform domain states in the learned safe (avoid) or reach set."""
    t = vf.system.horizon
    inside = total = 0
    with torch.no_grad():
        for x in sample_batches(vf.system, samples, seed=seed):
            v = vf.value(x, t).reshape(-1)
            inside += int(((v > 0) if vf.system.mode == "avoid" else (v < 0)).sum())
            total += x.shape[0]
    return inside / total


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a", help="model directory or .json at alpha = 0")
    p.add_argument("b", help="model directory or .json at alpha = 1 (its system is kept)")
    p.add_argument("--alpha", type=float, nargs="+", required=True)
    p.add_argument("--out", required=True, help="output prefix: <out>-<alpha> per alpha")
    p.add_argument("--samples", type=int, default=400_000)
    p.add_argument("--seed", type=int, default=3)
    args = p.parse_args(argv)
    for alpha in args.alpha:
        vf = interpolate(args.a, args.b, alpha)
        path = save_value_function(vf, f"{args.out}-{alpha:g}")
        print(f"alpha {alpha:g}: learned share {learned_share(vf, args.samples, args.seed):.5f}"
              f" -> {path}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
