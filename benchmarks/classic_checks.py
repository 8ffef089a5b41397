"""The classics' acceptance figures for one model and its certificate (issue "The classics of
safe control, certified").

    python benchmarks/classic_checks.py RUN/final --certificate RUN/certificate.json \\
        --truth runs/cartpole-gt2.npz [--episodes 4096 --shipped cartpole] [--json OUT.json]

On ``--samples`` (400,000) uniform states of the domain at ``tau = T`` (seed 3, the shipped
models' convention), with the certificate's level ``delta``:

* ``learned_fraction`` = ``|{V > 0}| / |X|``, ``certified_fraction`` = ``|{V > delta}| / |X|``
  (0 unless the certificate certifies) and ``kept`` = their ratio, the share of the learned safe
  set the certificate keeps;
* with ``--truth`` (a grid ``.npz``): the BRT IoU of ``{V <= 0}`` against the grid's, the
  false-safe fraction of the learned safe set, and of the certified set
  ``{V > delta}`` (``recovered_false_safe_of_set``: the share of it the grid puts in the BRT,
  the quantity ``epsilon`` bounds), each also as a fraction of the domain.

With ``--episodes N --shipped NAME`` (a shipped model: its signed certificate and band file), the
task's greedy agent (``task.tracking_action``) runs ``N`` first episodes of the native vector env
(row ``i`` from seed ``seed + i``), bare and behind
:class:`~safety_filter.VectorSafetyFilterWrapper` at the defaults every filter entry point shares;
failures are split by whether the start lies in the certified set.

Nothing is verified here: the certificate (``hjr verify``/``hjr refine``) is read with
:func:`safety_filter.verification.result.load_certificate`, which checks its seal and that it is
bound to the model's weights and system.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch


def checks(model: str, certificate: str, truth: str | None, samples: int, seed: int) -> dict:
    from hj_envs.metrics import compare_sets, set_volumes
    from safety_filter.verification.result import load_certificate
    from training.io import load_value_function

    vf = load_value_function(model)
    res = load_certificate(certificate, vf)  # checks the seal and the binding to vf
    delta, certified = float(res.delta), bool(res.certified)
    t0 = time.perf_counter()
    vol = set_volumes(vf, delta=delta, n_samples=samples, seed=seed)
    out: dict = {"model": str(model), "certificate": str(certificate), "system": vf.system.spec(),
                 "delta": delta, "certified": certified, "epsilon": res.epsilon,
                 "beta": res.beta, "validation": (res.extra or {}).get("validation"),
                 "samples": samples, "seed": seed,
                 "learned_fraction": vol["learned_fraction"],
                 "certified_fraction": vol["recovered_fraction"] if certified else 0.0}
    out["kept"] = (out["certified_fraction"] / out["learned_fraction"]
                   if out["learned_fraction"] else 0.0)
    if truth is not None:
        from hj_envs.ground_truth import load_ground_truth

        gt = load_ground_truth(truth)
        with torch.no_grad():
            res = compare_sets(vf, gt, delta=delta, n_samples=samples, seed=seed)
        rf = res.recovered_fraction or 0.0
        out.update(truth=str(truth), brt_iou=res.iou, true_safe_fraction=res.true_fraction,
                   learned_false_safe=res.false_safe,
                   learned_false_safe_of_set=(res.false_safe / res.learned_fraction
                                              if res.learned_fraction else 0.0),
                   recovered_false_safe=res.recovered_false_safe,
                   recovered_false_safe_of_set=(res.recovered_false_safe / rf) if rf else 0.0,
                   recovered_false_unsafe=res.recovered_false_unsafe)
    out["seconds"] = time.perf_counter() - t0
    return out


def greedy_episodes(name: str, episodes: int, seed: int) -> dict:
    """``episodes`` first episodes of the shipped model ``name``'s env under its greedy agent,
    bare and behind the batched filter (module docstring)."""
    import gymnasium as gym

    import hj_envs  # noqa: F401  (registers the envs)
    from hj_envs.envs import ENV_PRESETS
    from safety_filter import VectorSafetyFilterWrapper, clopper_pearson_upper
    from safety_filter.integrations.starts import in_certified_set
    from safety_filter.integrations.vector import run_first_episodes, vector_pursuit_policy
    from safety_filter.trust.shipped import load_verified

    vf, cert = load_verified(name)
    env_id = ENV_PRESETS[name][2]

    def make():
        return gym.make_vec(env_id, num_envs=episodes, vectorization_mode="vector_entry_point")

    out: dict = {"env_id": env_id, "episodes": episodes, "seed": seed}
    for key, env in (("unfiltered", make()), ("filtered", VectorSafetyFilterWrapper(make(), vf,
                                                                                   cert))):
        level = float(env.delta) if key == "filtered" else float(cert["delta"])
        t0 = time.perf_counter()
        r = run_first_episodes(env, vector_pursuit_policy(env), seed,
                               classify=lambda s, level=level: in_certified_set(vf, level, s))
        r = {k: v for k, v in r.items() if k not in ("start_states",)}
        r["seconds"] = round(time.perf_counter() - t0, 2)
        r["level"] = level
        r["failure_upper_95"] = clopper_pearson_upper(r["failures"], episodes, 0.05)
        out[key] = r
        env.close()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("model", help="run directory or model .json")
    p.add_argument("--certificate", required=True, help="the model's certificate JSON")
    p.add_argument("--truth", default=None, help="ground-truth grid .npz (<= 4-D systems)")
    p.add_argument("--samples", type=int, default=400_000)
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--episodes", type=int, default=0, help="greedy episodes behind the filter")
    p.add_argument("--shipped", default=None, help="the shipped model the episodes use")
    p.add_argument("--json", default=None, help="write the figures here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.episodes and not args.shipped:
        p.error("--episodes needs --shipped NAME")
    out = checks(args.model, args.certificate, args.truth, args.samples, args.seed)
    if args.episodes:
        out["greedy"] = greedy_episodes(args.shipped, args.episodes, args.seed)
    text = json.dumps(out, indent=1)
    print(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
