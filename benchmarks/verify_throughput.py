"""Verification rollout throughput: the batched rollout against a straightforward implementation.

For a randomly initialised 3 x 512 SIREN (``training.random_value_function``) on Dubins3D (avoid) and
on the 9-D multi-vehicle collision system it measures, in one process and with the same thread count:

* ``fast``: :func:`safety_filter.verification.rollout.rollout` -- value and gradient from one analytic pass
under
  ``no_grad``, decided trajectories dropped at once (failed, or decided either way by the system's
  heading-aware ``target_bounds``), nothing stored;
* ``baseline``: per step ``x.requires_grad_()``, ``V = vf.value``, ``autograd.grad``, optimal control,
  Euler step, every state of every step stored; afterwards ``l`` on the stored trajectories and
  ``J = min``; no early exit (the way reference implementations are commonly written);
* the machine's float32 matmul rate (``[B, 512] @ [512, 512]``, best of several), and the network's
  matmul FLOPs per state-step: forward ``2 (d_in H + depth H^2 + H)`` plus input-gradient backward
  ``2 (depth H^2 + H d_in)`` (element-wise ``sin``/``cos`` not counted);
* the wall time of a paper-setting verification (``N = 75,683``, ``dt = 0.0025``): estimated from the
  measured rollout time of the uniform batch times ``N / B`` times the iteration count (4, as in the
  paper), unless ``--full`` runs one for real.

Timings are the best of ``--repeats`` runs by process CPU time (``--clock cpu``, exact for one thread
and robust when other processes share the cores) or by wall clock; the matmul rate is re-measured
after each system and the best observed rate is the reference. Both implementations must give
the same failure flags (checked). Rates are reported as *evaluated*
state-steps per second and as *effective* state-steps per second (``B * K`` over wall time, the
work a full rollout represents).

    python benchmarks/verify_throughput.py                 # about 10 minutes on one core

The default 4,096 states per system keep late-rollout batches (the few undecided trajectories)
from being dominated by per-step overhead, as they are not in a real verification (75,683 states
in 65,536-state chunks); with ``--states 1024`` it fell to 38 % of the matmul rate for Dubins3D,
whose trajectories are decided fastest, and 52 % for the 9-D system (one run, one thread).
    python benchmarks/verify_throughput.py --states 4096 --threads 2 --clock wall --json out.json

``--json`` writes the figures (an existing file is refused unless ``--force``); the committed
record: ``python benchmarks/verify_throughput.py --json benchmarks/results/verify_throughput.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import torch
from _output import add_force_argument, check_new


def _timed(fn, repeats: int):
    """Run ``fn`` ``repeats`` times; return its last result and the best wall and CPU seconds.

    On a shared machine the minimum over repeats, and the process CPU time (exact for one
    thread), filter out the time the process spent descheduled.
    """
    wall, cpu, out = float("inf"), float("inf"), None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall = min(wall, time.perf_counter() - w0)
        cpu = min(cpu, time.process_time() - c0)
    return out, wall, cpu


def matmul_rate(threads: int, b: int = 8192, h: int = 512, repeats: int = 10) -> dict:
    """Best float32 GEMM rate ``[b, h] @ [h, h]`` in FLOP/s (by wall and by CPU time)."""
    a = torch.randn(b, h)
    w = torch.randn(h, h)
    out = torch.empty(b, h)
    torch.mm(a, w, out=out)
    _, wall, cpu = _timed(lambda: torch.mm(a, w, out=out), repeats)
    flops = 2.0 * b * h * h
    return {"wall": flops / wall, "cpu": flops / (cpu * threads)}


def network_flops(vf) -> int:
    """Matmul FLOPs of one forward + input-gradient pass of the SIREN, per state."""
    layers = list(vf.net.layers)
    f = 0
    for lin in layers:
        f += 2 * lin.in_features * lin.out_features  # forward
    f += 2 * vf.net.out.in_features  # output layer
    for lin in layers:
        f += 2 * lin.in_features * lin.out_features  # backward (input gradient)
    f += 2 * vf.net.out.in_features
    return f


def baseline_rollout(vf, x0: torch.Tensor, dt: float):
    """Per-step autograd, stored trajectories, no early exit. Returns failure flags ``[B]``."""
    from hj_envs.integrators import step_tensor

    system = vf.system
    K = round(system.horizon / dt)
    traj = [x0.clone()]
    x = x0.clone()
    for k in range(K):
        tau = system.horizon - k * dt
        xg = x.detach().requires_grad_(True)
        v = vf.value(xg, tau)
        (g,) = torch.autograd.grad(v.sum(), xg)
        u = system.policy_control(x, v.detach(), g.detach())
        x = step_tensor(system, x.detach(), u, dt, "euler")
        traj.append(x)
    stored = torch.stack(traj)  # [K+1, B, n]
    ls = torch.stack([system.target(s) for s in stored])
    J = ls.min(0).values
    return J <= 0 if system.mode == "avoid" else J > 0


def bench_system(name: str, states: int, dt: float, seed: int, baseline: bool,
                 repeats: int, clock: str) -> dict:
    from hj_envs.systems import make_system
    from safety_filter.verification.rollout import RolloutConfig, rollout
    from training import random_value_function

    system = make_system(name)
    vf = random_value_function(system, width=512, depth=3, seed=seed)
    x0 = system.sample_domain(states, torch.Generator().manual_seed(seed))
    cfg = RolloutConfig(dt=dt, integrator="euler", batch_size=max(states, 1))
    K = cfg.steps(system.horizon)
    flops = network_flops(vf)
    pick = (lambda w, c: c * torch.get_num_threads()) if clock == "cpu" else (lambda w, c: w)
    xb = x0[: min(states, 8192)]
    with torch.no_grad():
        vf.value_and_gradient(xb, 0.5)
        _, w, c = _timed(lambda: vf.value_and_gradient(xb, 0.5), 5)
    t_pass = pick(w, c)
    fast, w, c = _timed(lambda: rollout(vf, x0, cfg), repeats)
    t_fast = pick(w, c)
    full, w, c = _timed(lambda: rollout(vf, x0, cfg, full=True), repeats)
    t_full = pick(w, c)
    out = {
        "system": name, "state_dim": system.state_dim, "states": states, "dt": dt, "steps": K,
        "clock": clock, "repeats": repeats, "flops_per_state_step": flops,
        "network_pass_state_steps_per_s": xb.shape[0] / t_pass,
        "network_pass_flop_rate": xb.shape[0] * flops / t_pass,
        "fast_seconds": t_fast, "fast_evaluated_state_steps": fast.state_steps,
        "fast_evaluated_per_s": fast.state_steps / t_fast,
        "fast_effective_per_s": states * K / t_fast,
        "fast_flop_rate": fast.state_steps * flops / t_fast,
        "full_seconds": t_full, "full_state_steps": full.state_steps,
        "full_per_s": full.state_steps / t_full,
        "full_flop_rate": full.state_steps * flops / t_full,
        "failures": int(fast.failed.sum()),
        "shortcut_flags_equal_full": bool(torch.equal(fast.failed, full.failed)),
    }
    if baseline:
        base, w, c = _timed(lambda: baseline_rollout(vf, x0, dt), repeats)
        t_base = pick(w, c)
        out.update({
            "baseline_seconds": t_base, "baseline_per_s": states * K / t_base,
            "baseline_flags_equal": bool(torch.equal(base, fast.failed)),
            "baseline_flag_mismatches": int((base != fast.failed).sum()),
            "speedup_vs_baseline": t_base / t_fast,
            "speedup_full_vs_baseline": t_base / t_full,
        })
    # paper-setting verification estimate: N / B batches per iteration, 4 iterations
    n_paper = 75683
    out["paper_iteration_estimate_s"] = t_fast * n_paper / states
    out["paper_verification_estimate_s"] = 4 * out["paper_iteration_estimate_s"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=4096, help="initial states per system")
    ap.add_argument("--repeats", type=int, default=2, help="timing repeats (best is kept)")
    ap.add_argument("--clock", choices=("cpu", "wall"), default="cpu",
                    help="time by process CPU time (robust on a shared machine; exact for one "
                         "thread) or by wall clock")
    ap.add_argument("--dt", type=float, default=0.0025, help="Euler step (paper: 0.0025)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--systems", nargs="+", default=["dubins3d-avoid", "multi-vehicle-collision"])
    ap.add_argument("--no-baseline", action="store_true", help="skip the slow baseline")
    ap.add_argument("--full", action="store_true",
                    help="also run one real paper-setting verification (minutes to hours)")
    ap.add_argument("--json", default=None, help="write the figures to this JSON file")
    add_force_argument(ap)
    args = ap.parse_args(argv)
    check_new(args.json, force=args.force)
    torch.set_num_threads(args.threads)
    report = {"threads": args.threads, "torch": torch.__version__,
              "machine": platform.processor() or platform.machine(),
              "load_average_start": os.getloadavg()}
    rates = [matmul_rate(args.threads)[args.clock]]
    report["matmul_flop_rate_first"] = rates[0]
    print(f"float32 matmul rate ({args.threads} thread(s), {args.clock} clock): "
          f"{rates[0] / 1e9:.1f} GFLOP/s")
    report["systems"] = []
    for name in args.systems:
        r = bench_system(name, args.states, args.dt, args.seed, not args.no_baseline,
                         args.repeats, args.clock)
        rates.append(matmul_rate(args.threads)[args.clock])  # re-measured: a shared machine
        rate = max(rates)  # the best observed: the machine's rate, not a contended one
        r["matmul_flop_rate"] = rate
        for key in ("network_pass", "fast", "full"):
            r[f"{key}_fraction_of_matmul"] = r[f"{key}_flop_rate"] / rate
        report["systems"].append(r)
        print(f"\n{name} (n={r['state_dim']}), {r['states']} states x {r['steps']} steps, "
              f"{r['flops_per_state_step'] / 1e6:.2f} MFLOP per state-step")
        print(f"  network pass: {r['network_pass_state_steps_per_s']:.0f} state-steps/s = "
              f"{r['network_pass_flop_rate'] / rate:.0%} of matmul rate")
        print(f"  fast rollout: {r['fast_seconds']:.1f} s, {r['fast_evaluated_state_steps']} "
              f"evaluated ({r['fast_evaluated_per_s']:.0f}/s, "
              f"{r['fast_flop_rate'] / rate:.0%} of matmul rate), effective "
              f"{r['fast_effective_per_s']:.0f} state-steps/s")
        print(f"  full rollout (no shortcuts): {r['full_seconds']:.1f} s, {r['full_per_s']:.0f} "
              f"state-steps/s ({r['full_flop_rate'] / rate:.0%} of matmul rate)")
        if "baseline_seconds" in r:
            print(f"  baseline (autograd, stored): {r['baseline_seconds']:.1f} s, "
                  f"{r['baseline_per_s']:.0f} state-steps/s; speedup {r['speedup_vs_baseline']:.1f}x"
                  f" (full mode {r['speedup_full_vs_baseline']:.1f}x); flags equal: "
                  f"{r['baseline_flags_equal']} ({r['baseline_flag_mismatches']} differ)")
        print(f"  paper-setting verification (N=75683, 4 iterations) estimate: "
              f"{r['paper_verification_estimate_s'] / 60:.1f} min on {args.threads} thread(s)")
    if args.full:
        from hj_envs.systems import make_system
        from safety_filter import RolloutConfig, verify
        from training import random_value_function

        vf = random_value_function(make_system(args.systems[0]), 512, 3, seed=args.seed)
        t0 = time.perf_counter()
        res = verify(vf, 1e-3, 1e-16, seed=args.seed, rollout_config=RolloutConfig(dt=args.dt))
        report["full_verification"] = {"system": args.systems[0],
                                       "seconds": time.perf_counter() - t0,
                                       "iterations": res.iterations, "delta": res.delta,
                                       "status": res.status}
        print(f"\nfull verification: {report['full_verification']}")
    report["matmul_flop_rates"] = rates
    report["matmul_flop_rate"] = max(rates)
    report["load_average_end"] = os.getloadavg()
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
