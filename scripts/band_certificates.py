"""Band certificates and episode-long records of the shipped models, and the 9-D filter's episodes.

For each shipped verified model: the band width ``w = margin + the largest one-step value change``
(the env's own step, ``safety_filter.verification.band.band_width``), the band certificate at the shipped
certificate's ``(epsilon, beta)`` and rollout settings (``certify_band``), written as the sealed
band file ``safety_filter/certificates/<name>.band.json`` beside the (signed, unchanged)
certificate, signed with the project's private key (``--key``, default ``.keys/hjr-project.pem``:
shipped band files must carry a trusted signature, :mod:`safety_filter.trust.policy`). Each band
file also carries the default filter's episode-long record (``episode``,
:func:`safety_filter.evaluation.promise.episode_promise`: what backs the statement over a whole
episode, and the zero, random and greedy agents' first episodes from ``--promise-episodes``
certified starts, seed 0), which ``hjr audit NAME`` replays; ``--promise-only`` keeps each band
certificate as it is and (re)writes only that record (``--no-promise``: none). With
``--episodes``: the filtered greedy agent of ``hjr demo --model multi-vehicle-collision`` behind
the band-aware filter, certified per episode (``certify_episodes``, epsilon 0.01, beta 1e-6:
1,375 episodes, seeds from 1,000,000 as the demo uses). Results JSON in
benchmarks/results/band_certificates.json.

    python scripts/band_certificates.py                      # every shipped model, then
    python scripts/band_certificates.py --promise-only       # only the episode-long records
    python scripts/band_certificates.py --models multi-vehicle-collision --episodes --no-write
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "band_certificates.json"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    from safety_filter.trust.registry import verified_names

    p.add_argument("--models", nargs="+", default=verified_names())
    p.add_argument("--margin", type=float, default=None,
                   help="the filter's margin (default: the derived margin every filter entry point "
                        "takes by default, SafetyFilter.default_margin, per model)")
    p.add_argument("--no-write", action="store_true", help="do not (re)write the band files")
    p.add_argument("--key", default=str(Path(__file__).resolve().parents[1] / ".keys" / "hjr-project.pem"),
                   help="private key that signs the band files (default .keys/hjr-project.pem)")
    p.add_argument("--episodes", action="store_true",
                   help="also certify the 9-D filtered demo agent's episodes (band-aware filter)")
    p.add_argument("--json", default=str(RESULTS))
    p.add_argument("--promise-episodes", type=int, default=4096,
                   help="certified starts per agent of the episode-long record (default 4096)")
    p.add_argument("--promise-only", action="store_true",
                   help="keep the band certificates; (re)write only the episode-long records")
    p.add_argument("--no-promise", action="store_true", help="write no episode-long record")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    args = p.parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    import gymnasium as gym

    import hj_envs  # noqa: F401  (registers the envs)
    from hj_envs.envs import ENV_PRESETS
    from safety_filter.evaluation.promise import episode_promise
    from safety_filter.trust.shipped import certificate_path, load_verified
    from safety_filter.trust.signing import load_private_key
    from safety_filter.verification.band import band_path, band_width, certify_band, load_band, write_band

    key = None if args.no_write else load_private_key(args.key)  # a bad key fails before the work
    out = json.loads(Path(args.json).read_text()) if Path(args.json).is_file() else {}
    out.setdefault("models", {})
    for name in args.models:
        t0 = time.perf_counter()
        bpath = band_path(certificate_path(name))
        if not args.promise_only and not args.no_write and bpath.is_file():
            digest = json.loads(certificate_path(name).read_text())["integrity"]["digest"]
            if json.loads(bpath.read_text()).get("certificate_digest") != digest:
                print(f"{name}: {bpath.name} belongs to an earlier certificate; replacing it",
                      flush=True)  # a reshipped model (scripts/ship_model.py): re-band it
                bpath.unlink()
        vf, cert = load_verified(name)
        env_id = ENV_PRESETS[name][2]
        env = gym.make(env_id)
        if args.promise_only:
            if not bpath.is_file():
                raise SystemExit(f"{name}: no band file to add the episode-long record to")
            band = load_band(bpath, cert, vf)["band"]
        else:
            margin = args.margin
            if margin is None:  # the default filter's margin (at its level: the shipped band's)
                from safety_filter import SafetyFilter

                margin = SafetyFilter.for_env(env, vf, cert).margin
            wd = band_width(vf, env, float(cert["delta"]), margin)
            band = certify_band(vf, cert, wd["width"], margin=wd["margin"],
                                step_change=wd["step_change"])
            if not args.no_write:  # the band first: the default filter's level reads it
                write_band(bpath, cert, band, private_key=key)
        episode = None
        if not args.no_promise:
            episode = episode_promise(vf, cert, env_id, args.promise_episodes, 0, progress=True)
            print(f"{name}: {episode['statement']}", flush=True)
            if not args.no_write:
                write_band(bpath, cert, band, private_key=key, episode=episode)
        rec = {k: band[k] for k in ("width", "margin", "step_change", "delta", "epsilon", "beta",
                                    "samples", "failures_at_delta", "bound_at_delta",
                                    "band_fraction_at_delta", "filter_delta", "raised", "status",
                                    "state_steps", "statement")}
        rec["whole_set_epsilon"] = cert["epsilon"]
        rec["whole_set_validation"] = (cert.get("extra") or {}).get("validation")
        rec["tests"] = [(h["level"], h["failures"], h["samples"]) for h in band["history"]]
        if episode is not None:
            rec["episode"] = {k: episode[k] for k in ("backing", "horizons", "filter", "evidence",
                                                      "statement")}
        rec["seconds"] = time.perf_counter() - t0
        out["models"][name] = rec
        print(f"{name}: w = {band['width']:.4g} (margin {band['margin']:g} + step "
              f"{band['step_change']:.4g}); band at delta-hat {rec['failures_at_delta']} failures in "
              f"{rec['samples']}, bound {rec['bound_at_delta']}; filter level "
              f"{rec['filter_delta']:.6g} ({rec['status']}{', raised' if rec['raised'] else ''}); "
              f"{rec['state_steps']:,d} state-steps, {rec['seconds']:.0f} s", flush=True)
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1))
    if args.episodes:
        from safety_filter import SafetyFilterWrapper, certify_episodes
        from safety_filter.evaluation.demo import pursuit_policy

        name = "multi-vehicle-collision"
        vf, cert = load_verified(name)
        bpath = band_path(certificate_path(name))
        band = load_band(bpath, cert, vf)["band"] if bpath.is_file() else \
            out["models"][name]
        t0 = time.perf_counter()
        env = SafetyFilterWrapper(gym.make(ENV_PRESETS[name][2]), vf, cert, margin=args.margin,
                                  band=band)  # margin None: the derived default
        ep = certify_episodes(env, pursuit_policy(env), 0.01, 1e-6, seed=1_000_000)
        out["episodes_9d"] = {"filter_delta": env.delta, "certified_delta": env.certified_delta,
                              "band_delta": env.band_delta, "margin": env.margin,
                              "episodes": ep.episodes, "failures": ep.failures,
                              "failure_bound": ep.failure_bound, "beta": ep.beta,
                              "certified_at_0.01": ep.certified, "successes": ep.successes,
                              "seconds": time.perf_counter() - t0}
        print(f"9-D filtered demo agent (band-aware filter, level {env.delta:.6g}): "
              f"{ep.failures} failures in {ep.episodes} episodes, bound {ep.failure_bound:.4g} "
              f"at confidence 1 - {ep.beta:g}; {ep.successes} successes", flush=True)
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
