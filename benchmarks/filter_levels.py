"""Where the 9-D filter's restrictiveness comes from: one bare-trained PPO agent behind the filter at
its certified level and at lower ones (issue 24).

    python benchmarks/filter_levels.py [--model bench-results/filter_levels_ppo_bare_seed0.zip]
        [--out PATH]

Trains (once; the zip is reused) SB3 PPO on ``hj_envs/MultiVehicleCollision-v0`` bare, 250,000
steps, 16 native rows, seed 0 (:func:`safety_filter.evaluation.rl.train_agent`, as
``benchmarks/rl_filter.py`` does), then runs its deterministic policy, each row's first episode, bare
and behind :class:`~safety_filter.VectorSafetyFilterWrapper` under these settings:

* ``defaults``: the band file's level (0.2023, raised by the band certificate) and the derived
  margin, plan checks on;
* ``delta_hat``: the certificate's own level (``band=False``), derived margin;
* ``delta_hat_m0.02``: the certificate's level, margin 0.02;
* ``band_m0.02``: the band level, margin 0.02;
* ``defaults_pc0``: the defaults without plan checks.

Each from 1,024 env starts (seeds 10,000 + i: the task's own distribution, where the agent was
trained) and from 4,096 starts uniform on the certified set (seed 0: where the filter promises
safety). Records successes, failures, interventions (share of row-steps), rescues, restarts,
expired plan steps and wall time. Rows merge into ``--out`` (default
``bench-results/filter_levels.json``); the committed record is
``benchmarks/results/filter_levels_9d.json``, made with ``--model
runs/mvc-levels/ppo_bare_seed0.zip``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _output import add_out_argument, default_out, merge_row, say_updating  # noqa: E402

import hj_envs  # noqa: E402,F401  (registers the env ids)
from safety_filter import VectorSafetyFilterWrapper  # noqa: E402
from safety_filter.integrations.starts import sample_certified_starts  # noqa: E402
from safety_filter.integrations.vector import run_first_episodes  # noqa: E402
from safety_filter.trust.shipped import load_verified  # noqa: E402

ENV = "hj_envs/MultiVehicleCollision-v0"
SETTINGS = {"bare": None, "defaults": {}, "delta_hat": {"band": False},
            "delta_hat_m0.02": {"band": False, "margin": 0.02}, "band_m0.02": {"margin": 0.02},
            "defaults_pc0": {"plan_check": 0}}
COUNTS = ("episodes", "failures", "successes", "interventions", "row_steps", "rescues",
          "restarts", "expired_steps")


def main(argv: list[str] | None = None) -> int:
    from stable_baselines3 import PPO

    from safety_filter.evaluation.rl import train_agent

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=default_out("filter_levels_ppo_bare_seed0.zip"),
                   help="the bare PPO agent (trained and saved there when missing)")
    p.add_argument("--env-episodes", type=int, default=1024)
    p.add_argument("--certified-episodes", type=int, default=4096)
    add_out_argument(p, "filter_levels.json", merges=True)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    say_updating(args.out)
    vf, cert = load_verified("multi-vehicle-collision")
    path = Path(args.model)
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        rep = train_agent(ENV, "PPO", 250_000, 0, n_envs=16, progress_bar=False)
        rep.model.save(path)
    model = PPO.load(path, device="cpu")

    def policy(obs):
        return np.asarray(model.predict(obs, deterministic=True)[0], dtype=np.float32)

    starts = sample_certified_starts(vf, cert, args.certified_episodes, 0)
    for label, kw in SETTINGS.items():
        row: dict = {}
        for where, n, seed, opts in (("env", args.env_episodes, 10_000, None),
                                     ("certified", args.certified_episodes, 0,
                                      {"state": starts})):
            venv = gym.make_vec(ENV, num_envs=n, vectorization_mode="vector_entry_point")
            env = venv if kw is None else VectorSafetyFilterWrapper(venv, vf, cert, **kw)
            t0 = time.perf_counter()
            out = run_first_episodes(env, policy, seed, opts)
            row[where] = {k: out.get(k) for k in COUNTS}
            row[where]["seconds"] = round(time.perf_counter() - t0, 1)
            if kw is not None:
                row["level"], row["margin"] = float(env.filter.delta), float(env.margin)
        e, c = row["env"], row["certified"]
        print(f"{label:16s} env starts: {e['successes']}/{e['episodes']} successes, "
              f"{e['failures']} failures; certified starts: {c['failures']}/{c['episodes']} "
              f"failures", flush=True)
        merge_row(args.out, label, row)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
