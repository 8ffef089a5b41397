"""The demo's greedy agent on thousands of parallel episodes, with and without the batched filter.

    python benchmarks/vector_filter_demo.py [--episodes 4096] [--seed 0] [--threads 1]
        [--gammas 1 2.5 10 20 40 100] [--holds 0 1 2]
        [--out PATH] [--force]

Writes ``--out`` (default ``bench-results/vector_filter_demo.json``; an existing file is refused
unless ``--force``). The committed record: ``python benchmarks/vector_filter_demo.py --out
benchmarks/results/vector_filter_demo.json``.

For each shipped avoid model (``dubins3d-avoid``, ``multi-vehicle-collision``) it builds the
native vector env (``gym.make_vec(..., vectorization_mode="vector_entry_point")``, row ``i`` reset
from seed ``seed + i``), runs every row to the end of its first episode under the greedy pursuit
agent (:func:`safety_filter.integrations.vector.vector_pursuit_policy`) bare and behind
:class:`~safety_filter.VectorSafetyFilterWrapper` at the shipped band's level (``filter_delta``,
as ``hjr demo`` switches; :func:`safety_filter.verification.band.shipped_band`): switch mode at margin 0, at
the demo's margin 0.02 and at the derived default margin (``margin=None``: the one-step value change,
:class:`~safety_filter.filtering.core.SafetyFilter`); smooth mode (default ``hold``) at margin 0.02 and at
the default margin; barrier mode (default ``gamma``) at margin 0.02 and at the default margin,
and barrier mode at the default margin for each of ``--gammas``; smooth mode at margin 0.02 for
each of ``--holds``; switch mode at margin 0.02 with
the rule before plan restarts for plans that ran out outside the certified set (``tau = 0``, the
optimal control of ``l``; key ``expired_plan_tau0_margin_0.02``); switch and smooth mode at margin
0.02 with plan checks (``plan_check=2``: each new backup plan simulated for two horizons, rows
whose plan fails rescued; keys ``*_plan_check_2``); and switch and smooth mode at margin 0.02,
without and with plan checks, from ``--episodes`` starts sampled uniformly on the certified set
(:func:`safety_filter.integrations.starts.sample_certified_starts`, seed ``seed``; keys
``certified_starts_*``).

It records collisions (episodes with ``cost > 0`` on some step), successes, changed row-steps
(``interventions``), fallbacks to the backup control, plan restarts and expired row-steps
(plans that ran their horizon outside the certified set), the total change ``change_sum`` =
sum of ``||applied - agent||`` over row-steps, its mean per row-step and per changed row-step,
and wall time. ``collision_upper_95`` / ``collision_upper_1e-6`` are one-sided Clopper-Pearson
upper bounds on the per-episode collision probability of this agent from the task's start
distribution, at confidence 0.95 and ``1 - 1e-6``. Starts are split by
:func:`safety_filter.integrations.starts.in_certified_set` (``V(x0, T) > delta``): ``starts_in`` of them lie
in the certified set, ``failures_in`` / ``failures_out`` collided from inside / outside, with
95% bounds ``collision_upper_95_in`` / ``collision_upper_95_out`` (the filter guarantees nothing
from outside). For each collision the row, its step, the start's ``V(x0, T)`` and the backup
plan's ``tau`` at the collision are kept.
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

from _output import add_force_argument, add_out_argument, check_new  # noqa: E402

import hj_envs  # noqa: E402,F401  (registers the env ids)
from safety_filter import VectorSafetyFilterWrapper, clopper_pearson_upper  # noqa: E402
from safety_filter.filtering.core import SafetyFilter  # noqa: E402
from safety_filter.integrations.starts import in_certified_set, sample_certified_starts  # noqa: E402
from safety_filter.integrations.vector import run_first_episodes, vector_pursuit_policy  # noqa: E402
from safety_filter.trust.certificate import write_json_atomic  # noqa: E402
from safety_filter.trust.shipped import load_verified  # noqa: E402
from safety_filter.verification.band import shipped_band  # noqa: E402

MODELS = {"dubins3d-avoid": "hj_envs/Dubins3DAvoid-v0",
          "multi-vehicle-collision": "hj_envs/MultiVehicleCollision-v0"}
MARGINS = (0.0, 0.02)


class ExpiredTau0Filter(SafetyFilter):
    """The rule before plan restarts, for comparison: a plan that ran its horizon outside the
    certified set keeps ``tau = 0`` (the optimal control of ``l``) instead of ``tau = T``."""

    def _backup_plan(self, backup, elapsed, t_left, states):
        rows, started, tau, backup_tau, new_elapsed, restarted, expired = super()._backup_plan(
            backup, elapsed, t_left, states)
        tau = torch.where(expired[rows], torch.zeros_like(tau), tau)
        backup_tau[rows] = tau
        return rows, started, tau, backup_tau, new_elapsed, restarted, expired


def run(name: str, env_id: str, episodes: int, seed: int, gammas: tuple[float, ...] = (),
        holds: tuple[int, ...] = ()) -> dict:
    vf, cert = load_verified(name)
    band = shipped_band(name, cert, vf)  # the filter switches at the band's level, as hjr demo

    def make():
        return gym.make_vec(env_id, num_envs=episodes, vectorization_mode="vector_entry_point")

    def classify(states):
        return in_certified_set(vf, cert, states)

    def measure(env, options=None) -> dict:
        t0 = time.perf_counter()
        out = run_first_episodes(env, vector_pursuit_policy(env), seed, options, classify)
        out["seconds"] = round(time.perf_counter() - t0, 3)
        k, n = out["failures"], out["episodes"]
        out["collision_rate"] = k / n
        out["collision_upper_95"] = clopper_pearson_upper(k, n, 0.05)
        out["collision_upper_1e-6"] = clopper_pearson_upper(k, n, 1e-6)
        n_in = out["starts_in"]
        out["collision_upper_95_in"] = (clopper_pearson_upper(out["failures_in"], n_in, 0.05)
                                        if n_in else None)
        out["collision_upper_95_out"] = (
            clopper_pearson_upper(out["failures_out"], n - n_in, 0.05) if n - n_in else None)
        if out["start_states"]:  # was the start inside the recovered safe set V(x0, T) > delta?
            x0 = torch.tensor(out["start_states"], dtype=torch.float32)
            with torch.no_grad():
                out["start_value"] = vf.value(x0, vf.system.horizon).double().tolist()
        return out

    rec = {"env_id": env_id, "delta": float(cert["delta"]),
           "filter_delta": float(band["band"]["filter_delta"]) if band else float(cert["delta"]),
           "unfiltered": measure(make())}
    for margin in MARGINS:
        env = VectorSafetyFilterWrapper(make(), vf, cert, band=band, margin=margin)
        rec[f"filtered_margin_{margin:g}"] = measure(env)
    for mode, margin, key in (("switch", None, "filtered_default_margin"),
                              ("smooth", 0.02, "smooth_margin_0.02"),
                              ("smooth", None, "smooth_default_margin"),
                              ("barrier", 0.02, "barrier_margin_0.02"),
                              ("barrier", None, "barrier_default_margin")):
        t0 = time.perf_counter()
        env = VectorSafetyFilterWrapper(make(), vf, cert, band=band, margin=margin, mode=mode)
        build = time.perf_counter() - t0
        rec[key] = out = measure(env)
        out.update(mode=mode, margin=env.margin, margin_source=env.margin_source,
                   gamma=env.filter.gamma, hold=env.filter.hold, build_seconds=round(build, 3))
    for gamma in gammas:  # barrier mode's rate, at the default margin
        env = VectorSafetyFilterWrapper(make(), vf, cert, band=band, mode="barrier", gamma=gamma)
        rec[f"barrier_default_margin_gamma_{gamma:g}"] = out = measure(env)
        out.update(mode="barrier", margin=env.margin, gamma=gamma)
    for hold in holds:  # smooth mode's hold, at margin 0.02
        env = VectorSafetyFilterWrapper(make(), vf, cert, band=band, margin=0.02, mode="smooth",
                                        hold=hold)
        rec[f"smooth_margin_0.02_hold_{hold}"] = out = measure(env)
        out.update(mode="smooth", margin=0.02, hold=hold)
    env = VectorSafetyFilterWrapper(make(), vf, cert, band=band, margin=0.02)
    env.filter.__class__ = ExpiredTau0Filter
    rec["expired_plan_tau0_margin_0.02"] = out = measure(env)
    out.update(mode="switch", margin=0.02, expired_plan_tau=0.0)
    for mode in ("switch", "smooth"):  # plan checks: each new plan simulated for 2 horizons
        env = VectorSafetyFilterWrapper(make(), vf, cert, band=band, margin=0.02, mode=mode,
                                        plan_check=2)
        rec[f"{'filtered' if mode == 'switch' else mode}_margin_0.02_plan_check_2"] = out = \
            measure(env)
        out.update(mode=mode, margin=0.02, plan_check=2)
    starts = sample_certified_starts(vf, cert, episodes, seed)
    for mode in ("switch", "smooth"):
        env = VectorSafetyFilterWrapper(make(), vf, cert, band=band, margin=0.02, mode=mode)
        rec[f"certified_starts_{mode}_margin_0.02"] = out = measure(env, {"state": starts})
        out.update(mode=mode, margin=0.02, starts="sample_certified_starts(seed=seed)")
        env = VectorSafetyFilterWrapper(make(), vf, cert, band=band, margin=0.02, mode=mode,
                                        plan_check=2)
        rec[f"certified_starts_{mode}_margin_0.02_plan_check_2"] = out = measure(
            env, {"state": starts})
        out.update(mode=mode, margin=0.02, plan_check=2,
                   starts="sample_certified_starts(seed=seed)")
    rec["certified_starts_unfiltered"] = measure(make(), {"state": starts})
    return rec


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=4096)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--gammas", type=float, nargs="*", default=[1.0, 2.5, 10.0, 20.0, 40.0, 100.0],
                   help="extra barrier-mode rates (1/s) at the default margin")
    p.add_argument("--holds", type=int, nargs="*", default=[0, 1, 2],
                   help="extra smooth-mode holds at margin 0.02")
    add_out_argument(p, "vector_filter_demo.json")
    add_force_argument(p)
    args = p.parse_args(argv)
    check_new(args.out, force=args.force)
    torch.set_num_threads(args.threads)
    results = {"episodes": args.episodes, "seed": args.seed, "torch_threads": args.threads,
               "device": "cpu", "platform": platform.platform(), "torch": torch.__version__,
               "agent": "safety_filter.integrations.vector.vector_pursuit_policy (gain 3)", "models": {}}
    for name, env_id in MODELS.items():
        results["models"][name] = rec = run(name, env_id, args.episodes, args.seed,
                                                  tuple(args.gammas), tuple(args.holds))
        for key, val in rec.items():
            if isinstance(val, dict):
                print(f"{name:24s} {key:46s} collisions {val['failures']:5d}/{val['episodes']} "
                      f"(in {val['failures_in']}/{val['starts_in']}, out {val['failures_out']}) "
                      f"CP95 {val['collision_upper_95']:.2e}  changed {val['interventions']:6d}  "
                      f"fallback {val['fallbacks']:6d}  restarts {val['restarts']} expired "
                      f"{val['expired_steps']} rescues {val['rescues']} unsafe "
                      f"{val['unsafe_plans']}  total change {val['change_sum']:.1f}  mean "
                      f"{val['mean_change']:.4f} (per changed "
                      f"{val['mean_change_when_changed']:.3f})  {val['seconds']:.2f} s",
                      flush=True)
    write_json_atomic(args.out, results)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
