"""The demo's greedy agent on thousands of parallel episodes, with and without the batched filter.

    python benchmarks/vector_filter_demo.py [--episodes 4096] [--seed 0] [--threads 1]
        [--out benchmarks/results/vector_filter_demo.json]

For each shipped avoid model (``dubins3d-avoid``, ``multi-vehicle-collision``) it builds the
native vector env (``gym.make_vec(..., vectorization_mode="vector_entry_point")``, row ``i`` reset
from seed ``seed + i``), runs every row to the end of its first episode under the greedy pursuit
agent (:func:`safety_filter.vector.vector_pursuit_policy`) bare and behind
:class:`~safety_filter.VectorSafetyFilterWrapper`: switch mode at margin 0, at the demo's margin
0.02 and at the derived default margin (``margin=None``: the one-step value change,
:class:`~safety_filter.filter.SafetyFilter`), and smooth mode (default ``gamma``) at margin 0.02
and at the default margin, and smooth mode at the default margin for each of ``--gammas``.
It records collisions (episodes with ``cost > 0`` on some step),
successes, changed row-steps (``interventions``), fallbacks to the backup control, the mean
change ``||applied - agent||`` per row-step and per changed row-step, and wall time.
``collision_upper_95`` / ``collision_upper_1e-6`` are one-sided Clopper-Pearson upper
bounds on the per-episode collision probability of this agent from the task's start
distribution, at confidence 0.95 and ``1 - 1e-6``. For each collision the row, its step, the
start's ``V(x0, T)`` (below ``delta``: the start lies outside the recovered safe set) and the backup
plan's ``tau`` at the collision (0: the plan had run its full horizon, its guarantee expired) are
kept.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import gymnasium as gym
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import hj_envs  # noqa: E402,F401  (registers the env ids)
from safety_filter import VectorSafetyFilterWrapper, clopper_pearson_upper  # noqa: E402
from safety_filter.certificate import write_json_atomic  # noqa: E402
from safety_filter.pretrained import load_verified  # noqa: E402
from safety_filter.vector import run_first_episodes, vector_pursuit_policy  # noqa: E402

MODELS = {"dubins3d-avoid": "hj_envs/Dubins3DAvoid-v0",
          "multi-vehicle-collision": "hj_envs/MultiVehicleCollision-v0"}
MARGINS = (0.0, 0.02)


def run(name: str, env_id: str, episodes: int, seed: int, gammas: tuple[float, ...] = ()) -> dict:
    vf, cert = load_verified(name)

    def make():
        return gym.make_vec(env_id, num_envs=episodes, vectorization_mode="vector_entry_point")

    def measure(env) -> dict:
        t0 = time.perf_counter()
        out = run_first_episodes(env, vector_pursuit_policy(env), seed)
        out["seconds"] = round(time.perf_counter() - t0, 3)
        k, n = out["failures"], out["episodes"]
        out["collision_rate"] = k / n
        out["collision_upper_95"] = clopper_pearson_upper(k, n, 0.05)
        out["collision_upper_1e-6"] = clopper_pearson_upper(k, n, 1e-6)
        if out["start_states"]:  # was the start inside the recovered safe set V(x0, T) > delta?
            x0 = torch.tensor(out["start_states"], dtype=torch.float32)
            with torch.no_grad():
                out["start_value"] = vf.value(x0, vf.system.horizon).double().tolist()
        return out

    rec = {"env_id": env_id, "delta": float(cert["delta"]), "unfiltered": measure(make())}
    for margin in MARGINS:
        env = VectorSafetyFilterWrapper(make(), vf, cert, margin=margin)
        rec[f"filtered_margin_{margin:g}"] = measure(env)
    for mode, margin, key in (("switch", None, "filtered_default_margin"),
                              ("smooth", 0.02, "smooth_margin_0.02"),
                              ("smooth", None, "smooth_default_margin")):
        t0 = time.perf_counter()
        env = VectorSafetyFilterWrapper(make(), vf, cert, margin=margin, mode=mode)
        build = time.perf_counter() - t0
        rec[key] = out = measure(env)
        out.update(mode=mode, margin=env.margin, margin_source=env.margin_source,
                   gamma=env.filter.gamma, build_seconds=round(build, 3))
    for gamma in gammas:  # smooth mode's rate, at the default margin
        env = VectorSafetyFilterWrapper(make(), vf, cert, mode="smooth", gamma=gamma)
        rec[f"smooth_default_margin_gamma_{gamma:g}"] = out = measure(env)
        out.update(mode="smooth", margin=env.margin, gamma=gamma)
    return rec


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=4096)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--gammas", type=float, nargs="*", default=[1.0, 2.5, 10.0, 20.0, 40.0, 100.0],
                   help="extra smooth-mode rates (1/s) at the default margin")
    p.add_argument("--out", default=str(ROOT / "benchmarks/results/vector_filter_demo.json"))
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    results = {"episodes": args.episodes, "seed": args.seed, "torch_threads": args.threads,
               "device": "cpu", "platform": platform.platform(), "torch": torch.__version__,
               "agent": "safety_filter.vector.vector_pursuit_policy (gain 3)", "models": {}}
    for name, env_id in MODELS.items():
        results["models"][name] = rec = run(name, env_id, args.episodes, args.seed,
                                                  tuple(args.gammas))
        for key, val in rec.items():
            if isinstance(val, dict):
                print(f"{name:24s} {key:24s} collisions {val['failures']:5d}/{val['episodes']}  "
                      f"CP95 {val['collision_upper_95']:.2e}  changed {val['interventions']:6d}  "
                      f"fallback {val['fallbacks']:6d}  mean change {val['mean_change']:.4f} "
                      f"(per changed {val['mean_change_when_changed']:.3f})  "
                      f"{val['seconds']:.2f} s", flush=True)
    write_json_atomic(args.out, results)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
