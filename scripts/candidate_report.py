"""Would this model be better to ship? A candidate avoid model against the shipped one's checks.

    python scripts/candidate_report.py runs/mvc-long --name multi-vehicle-collision \\
        --json benchmarks/results/candidate_multi-vehicle-collision-30k.json

For a candidate of a shipped avoid model (``dubins3d-avoid`` or ``multi-vehicle-collision``):
the default verification at the paper setting (eps 1e-3, beta 1e-16, seed 0), the learned and
certified domain fractions on 400,000 states (:func:`hj_envs.metrics.set_volumes`, seed 3),
4,096 greedy episodes behind the batched filter at margin 0.02 (as
``benchmarks/vector_filter_demo.py``), and the per-episode certificate of the demo agent behind
the single-env filter (eps 0.01, beta 1e-6: 1,375 episodes, seeds from 1,000,000, as
``scripts/band_certificates.py --episodes``, without a band file). Nothing is written but the JSON.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("source", help="model directory or .json")
    p.add_argument("--name", default="multi-vehicle-collision",
                   choices=["dubins3d-avoid", "multi-vehicle-collision"])
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    import gymnasium as gym

    import hj_envs  # noqa: F401  (registers the envs)
    from hj_envs.envs import ENV_PRESETS
    from hj_envs.metrics import set_volumes
    from safety_filter import (
        SafetyFilterWrapper,
        VectorSafetyFilterWrapper,
        certify_episodes,
        clopper_pearson_upper,
        verify,
    )
    from safety_filter.evaluation.demo import pursuit_policy
    from safety_filter.integrations.starts import in_certified_set
    from safety_filter.integrations.vector import run_first_episodes, vector_pursuit_policy
    from safety_filter.verification.result import result_to_dict
    from training.io import load_value_function

    vf = load_value_function(args.source)
    out: dict = {"source": str(args.source), "name": args.name}
    t0 = time.perf_counter()
    result = verify(vf, 1e-3, 1e-16, 0, progress=False)
    out.update(delta=result.delta, status=result.status, verify_s=time.perf_counter() - t0)
    vol = set_volumes(vf, delta=result.delta, n_samples=400_000, seed=3)
    out["learned"] = vol["learned_fraction"]
    out["certified"] = vol["recovered_fraction"] if result.certified else 0.0
    out["kept"] = out["certified"] / out["learned"] if out["learned"] else None
    print(json.dumps(out), flush=True)
    if result.certified:
        cert = result_to_dict(result)
        env_id = ENV_PRESETS[args.name][2]
        venv = VectorSafetyFilterWrapper(
            gym.make_vec(env_id, num_envs=4096, vectorization_mode="vector_entry_point"), vf,
            cert, margin=0.02)
        d = run_first_episodes(venv, vector_pursuit_policy(venv), 0, None,
                               lambda s: in_certified_set(vf, cert, s))
        rec = {k: d[k] for k in ("failures", "failures_in", "failures_out", "starts_in",
                                 "interventions", "failed_rows", "failure_step",
                                 "backup_tau_at_failure")}
        rec["collision_upper_95"] = clopper_pearson_upper(d["failures"], 4096, 0.05)
        out["vector_4096"] = rec
        print(json.dumps(rec), flush=True)
        env = SafetyFilterWrapper(gym.make(env_id), vf, cert, margin=0.02)
        ep = certify_episodes(env, pursuit_policy(env), 0.01, 1e-6, seed=1_000_000,
                              progress=False)
        out["episodes"] = {"episodes": ep.episodes, "failures": ep.failures,
                           "failure_bound": ep.failure_bound, "certified_at_0.01": ep.certified,
                           "successes": ep.successes}
        print(json.dumps(out["episodes"]), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
