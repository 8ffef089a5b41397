"""Grow a conservative learned safe set towards the states its own policy is seen to hold.

    python scripts/lift_held_states.py benchmarks/models/cartpole-ft --out runs/cp-lift \\
        --rounds 3 --band 0.5 --ceiling 0.01 --threads 2

An avoid value network whose learned safe set ``{V(x, T) > 0}`` is much smaller than the true
one (the cart-pole's fine-tuned network: 5.35% of the domain against the grid's 8.31%) leaves
out states from which its value-induced policy ``pi_V`` does not fail. Each round:

1. draws ``--candidates`` states uniformly from the *band* ``{-b < V(x, T) <= 0}`` just outside
   the learned set and ``--probes`` states from the learned set ``{V(x, T) > 0}`` (fresh draws,
   seeded by the round), and rolls all of them out under ``pi_V`` for the horizon ``T``
   (:func:`safety_filter.verification.rollout.rollout`, the verifier's Euler step ``--dt``),
   giving ``J(x) = min_t l(x(t))``;
2. trains ``--steps`` Adam steps on

       L = w_a mean|V(u, tau) - V_0(u, tau)|           uniform (u, tau): hold V where nothing asks
         + mean relu(min(J, c) - V(h, T))              h: held band states (J > 0), lifted to <= c
         + w_d mean relu(V(f, T) - t(f))               f: failing states, t = J in the learned
                                                         set, t = V_0(f, T) in the band (do not rise)
         + w_c mean relu(V(k, T) - max(V_s(k, T), c))  k: every band candidate so far and the
                                                         uniform points: nothing rises past c

   with ``V_0`` the round's starting network and ``V_s`` the source network. A successful
   rollout is a sound lower bound, ``V*(h, T) >= J(h) > 0`` (the policy is one admissible
   control), so the lift target ``min(J, c) <= J`` never claims more than a rollout showed. The
   ceiling ``c`` is meant to keep the lifted states below the certificate's level (the cart-pole's
   ``delta-hat`` is 0.037), so that they join the learned set but not the certified one. Without the cap
   term the lift carries neighbours far past the level (cart-pole, ``c = 0.01``: after one round
   129 of 40,000 learned-set probes failed, values up to 0.29); the cap pulls every state the
   source network put at or below ``c`` (band candidates, uniform points) back towards ``c``.
   It is a penalty, not a bound: on the cart-pole (``--cap-weight 10 --steps 300``) 3,235 of the
   3,972 band states that joined the learned set still rose past ``c = 0.01``, up to 0.169, and
   ``--cap-weight 50`` shrank the learned set instead (docs/classics.md, "Lifting held states").
   Failed rows of every round are kept (newest last) and held rows too, so a later round does
   not forget an earlier round's corner.

The script certifies nothing; run ``hjr verify`` on the result. Every round's network is saved
(``OUT/rounds/round-RRR``, the last one also as ``OUT/model.json``) with the round's counts in
``OUT/lift.json``; rerunning the command goes on after the last finished round. Shapes: states
``[B, n]``, values ``[B]``. Avoid systems without a disturbance input only (a rollout against a
disturbance is not a bound).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from training.io import load_value_function, save_value_function  # noqa: E402


def draw(vf, n: int, low: float, high: float, g: torch.Generator
         ) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` states uniform on ``{low < V(x, T) <= high}`` and their values: ``-> [n, d], [n]``
    (:func:`safety_filter.verification.sampling.sample_level_set`, the verifier's rejection
    sampler; ``high = inf`` is the whole level set; an empty band raises its
    ``EmptyLevelSetError``)."""
    from safety_filter.verification.sampling import sample_level_set

    width = None if math.isinf(high) else high - low
    x, v, _, _ = sample_level_set(vf, n, low, g, torch.float32, "cpu", width=width)
    return x, v


def lift_loss(v: torch.Tensor, J: torch.Tensor, ceiling: float) -> torch.Tensor:
    """``mean relu(min(J, c) - V)``: ``[B], [B] -> []`` (held states, ``J > 0``)."""
    return torch.relu(torch.clamp(J, max=float(ceiling)) - v).mean()


def cap_loss(v: torch.Tensor, v_source: torch.Tensor, ceiling: float) -> torch.Tensor:
    """``mean relu(V - max(V_s, c))``: ``[B], [B] -> []`` (no state rises past the ceiling
    unless the source network already put it there)."""
    return torch.relu(v - torch.clamp(v_source, min=float(ceiling))).mean()


def train_round(vf, source, held_x, held_J, fail_x, fail_t, cap_x, cap_v, config,
                g: torch.Generator) -> dict:
    """``config.steps`` Adam steps on the loss of the module docstring; returns the means of
    the last tenth of the steps."""
    s, T = vf.system, float(vf.system.horizon)
    anchor = copy.deepcopy(vf)
    for q in anchor.net.parameters():
        q.requires_grad_(False)
    opt = torch.optim.Adam(vf.net.parameters(), lr=config.lr)
    tail = max(1, config.steps // 10)
    sums = {"anchor": 0.0, "lift": 0.0, "down": 0.0, "cap": 0.0}
    full_T = torch.full((config.points,), T)
    for step in range(config.steps):
        for group in opt.param_groups:
            group["lr"] = config.lr * (0.1 + 0.45 * (1 + math.cos(math.pi * step / config.steps)))
        u = s.sample_domain(config.points, g)
        tu = torch.rand(config.points, generator=g) * T
        with torch.no_grad():
            v_ref = anchor.value(u, tu)
        a = (vf.value(u, tu, grad=True) - v_ref).abs().mean()
        loss = config.anchor_weight * a
        parts = {"anchor": a}
        if config.cap_weight > 0:
            with torch.no_grad():
                u_v = source.value(u, full_T)
            j = torch.randint(cap_x.shape[0], (config.rows,), generator=g)
            c = 0.5 * (cap_loss(vf.value(u, full_T, grad=True), u_v, config.ceiling)
                       + cap_loss(vf.value(cap_x[j], full_T[:1].expand(config.rows), grad=True),
                                  cap_v[j], config.ceiling))
            loss = loss + config.cap_weight * c
            parts["cap"] = c
        for key, x, t in (("lift", held_x, held_J), ("down", fail_x, fail_t)):
            if x.shape[0] == 0:
                continue
            i = torch.randint(x.shape[0], (config.rows,), generator=g)
            v = vf.value(x[i], torch.full((config.rows,), T), grad=True)
            if key == "lift":
                part = lift_loss(v, t[i], config.ceiling)
            else:
                part = config.down_weight * torch.relu(v - t[i]).mean()
            loss = loss + part
            parts[key] = part
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite loss at step {step}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step >= config.steps - tail:
            for key, part in parts.items():
                sums[key] += float(part.detach()) / tail
    return sums


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model", help="run directory or model .json (an avoid system, no disturbance)")
    p.add_argument("--out", required=True)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--band", type=float, default=0.5, help="b: candidates from {-b < V <= 0}")
    p.add_argument("--ceiling", type=float, default=0.01, help="c: lifted states rise to <= c")
    p.add_argument("--candidates", type=int, default=40_000, help="band states per round")
    p.add_argument("--probes", type=int, default=40_000, help="learned-set states per round")
    p.add_argument("--steps", type=int, default=600, help="Adam steps per round")
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--points", type=int, default=4000, help="uniform anchor points per step")
    p.add_argument("--rows", type=int, default=2000, help="held and failed rows per step, each")
    p.add_argument("--anchor-weight", type=float, default=10.0)
    p.add_argument("--down-weight", type=float, default=1.0)
    p.add_argument("--cap-weight", type=float, default=10.0)
    p.add_argument("--dt", type=float, default=0.0025, help="rollout step (the verifier's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    for name in ("rounds", "candidates", "probes", "steps", "points", "rows"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if not (args.band > 0 and args.ceiling > 0 and args.lr > 0 and args.anchor_weight >= 0
            and args.down_weight >= 0 and args.cap_weight >= 0 and args.dt > 0):
        p.error("--band, --ceiling, --lr and --dt must be > 0, the weights >= 0")
    torch.set_num_threads(max(1, args.threads))
    from safety_filter.verification.rollout import RolloutConfig, rollout

    out = Path(args.out)
    log_path = out / "lift.json"
    log = json.loads(log_path.read_text()) if log_path.is_file() else {
        "source": str(args.model), "args": vars(args), "rounds": []}
    done = len(log["rounds"])
    src = out / "rounds" / f"round-{done:03d}" if done else Path(args.model)
    vf = load_value_function(src)
    source = load_value_function(args.model)
    for q in source.net.parameters():
        q.requires_grad_(False)
    s, T = vf.system, float(vf.system.horizon)
    if s.mode != "avoid" or s.disturbance_set is not None:
        p.error(f"{s.name}: avoid systems without a disturbance input only")
    pool_path = out / "pool.pt"
    pool = torch.load(pool_path) if pool_path.is_file() else {
        k: torch.zeros(0, s.state_dim) if k.endswith("x") else torch.zeros(0)
        for k in ("held_x", "held_J", "fail_x", "fail_t", "cap_x", "cap_v")}
    cfg = RolloutConfig(dt=args.dt)
    for r in range(done, args.rounds):
        t0 = time.perf_counter()
        g = torch.Generator().manual_seed(args.seed * 1_000_003 + 7919 * (r + 1))
        band, v_band = draw(vf, args.candidates, -args.band, 0.0, g)
        inner, v_inner = draw(vf, args.probes, 0.0, math.inf, g)
        x, v0 = torch.cat([band, inner]), torch.cat([v_band, v_inner])
        J = rollout(vf, x, cfg, full=True).cost
        in_band = torch.arange(x.shape[0]) < band.shape[0]
        held, failed = in_band & (J > 0), J <= 0
        pool["held_x"] = torch.cat([pool["held_x"], x[held]])
        pool["held_J"] = torch.cat([pool["held_J"], J[held]])
        pool["fail_x"] = torch.cat([pool["fail_x"], x[failed]])
        pool["fail_t"] = torch.cat([pool["fail_t"], torch.where(in_band, v0, J)[failed]])
        with torch.no_grad():
            vs = source.value(band, torch.full((band.shape[0],), T))
        pool["cap_x"] = torch.cat([pool["cap_x"], band])
        pool["cap_v"] = torch.cat([pool["cap_v"], vs])
        t1 = time.perf_counter()
        print(f"round {r}: band {band.shape[0]}, held {int(held.sum())}; learned-set probes "
              f"{inner.shape[0]}, failed {int((failed & ~in_band).sum())} (top value "
              f"{float(v0[failed & ~in_band].max()) if (failed & ~in_band).any() else float('nan'):.4f}); "
              f"rollouts {t1 - t0:.0f} s", flush=True)
        parts = train_round(vf, source, pool["held_x"], pool["held_J"], pool["fail_x"],
                            pool["fail_t"], pool["cap_x"], pool["cap_v"], args, g)
        save_value_function(vf, out / "rounds" / f"round-{r + 1:03d}",
                            metadata={"lift_round": r + 1, "lift_source": str(args.model)})
        torch.save(pool, pool_path)
        log["rounds"].append({
            "round": r, "band": int(band.shape[0]), "held": int(held.sum()),
            "band_failed": int((failed & in_band).sum()), "probes": int(inner.shape[0]),
            "probe_failures": int((failed & ~in_band).sum()),
            "probe_failure_values": sorted(float(v) for v in v0[failed & ~in_band])[-20:],
            "loss": parts, "rollout_s": round(t1 - t0, 1),
            "train_s": round(time.perf_counter() - t1, 1)})
        log_path.write_text(json.dumps(log, indent=1) + "\n")
        print(f"round {r}: trained {time.perf_counter() - t1:.0f} s, {parts}", flush=True)
    save_value_function(vf, out, metadata={"lift_rounds": args.rounds,
                                           "lift_source": str(args.model)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
