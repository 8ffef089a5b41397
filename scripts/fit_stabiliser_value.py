"""Fit a tube value network to the rollout value of a system's nominal stabiliser.

    hjr train quadrotor2d --preset cpu --parameterization tube --steps 1 --curriculum-steps 0 \\
        --out runs/q0                      # an untrained network of the right shape
    python scripts/fit_stabiliser_value.py runs/q0 --out runs/qfit --rollouts 400000 \\
        --steps 6000 --lr 1e-4 --over 5 --level-only --threads 2
    python scripts/fit_stabiliser_value.py runs/qfit --out runs/qfit-wind --wind 0.3 \
        --adversary runs/qfit ...           # the windy system, wind from runs/qfit's value

The stabiliser's value is ``J(x, tau) = min_{0 <= s <= tau} l(x(s))`` along the Euler rollout
(``--dt``, default 2.5 ms, the verifier's) of ``u = system.nominal_control(x)`` from ``x``:
``[n, K + 1]`` for ``tau_k = k dt``, ``K = T / dt``. It is a lower bound of the avoid value
(the stabiliser is one admissible control), ``J(x, 0) = l(x)`` and ``J`` falls with ``tau``, as
the tube form ``V = l - tau a softplus(N)`` does. The network is fitted to it by the loss
``mean(over * relu(V - J) + relu(J - V))`` on rows ``(x_i, tau_k)`` drawn at random, half of
them at ``tau = T`` where the certificate reads ``V``; ``--over > 1`` punishes overestimates
more, because an overestimate is what a verification fails on. ``--level-only`` stores the
system with ``nominal_rate = None``, so the value-induced policy runs the stabiliser wherever
``V > nominal_level`` (hj_envs.policy). This is a supervised fit, not DeepReach's HJB training:
docs/classics.md ("A network fitted to the hover stabiliser") has what it certified. With
``--wind W`` the fitted system has a wind bound ``W`` and the rollouts blow the wind's best
response to the value of ``--adversary`` (:func:`stabiliser_value`).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hj_envs.integrators import step_tensor  # noqa: E402
from hj_envs.systems import make_system  # noqa: E402
from training.io import load_value_function, save_value_function  # noqa: E402


def stabiliser_value(system, x0: torch.Tensor, steps: int, dt: float, adversary=None,
                     chunk: int = 100_000, hold: int = 1) -> torch.Tensor:
    """``J[i, k] = min_{j <= k} l(x_j)`` along the Euler rollout of the nominal stabiliser from
    ``x0[i]``: ``[n, d] -> [n, steps + 1]``. On a system with a disturbance input, ``adversary``
    (a value function of the same state space) blows its best response to that value,
    ``d_j = d*(x_j, grad V_adv(x_j, T))`` (``ControlAffineSystem.optimal_disturbance``), a
    feedback that does not depend on time, so that ``J[:, k]`` is the value of the horizon
    ``k dt`` under it. ``hold`` keeps each best response for that many steps (the adversary's
    gradient is most of the cost: ``hold = 8`` is a wind redrawn every 20 ms at ``dt = 2.5`` ms)."""
    if hold < 1:
        raise ValueError(f"hold must be >= 1 step, got {hold}")
    if (adversary is None) != (system.disturbance_set is None):
        raise ValueError("a system with a disturbance input needs an adversary, and one without "
                         f"takes none ({system.name}, wind {getattr(system, 'wind', None)})")
    J = torch.empty(x0.shape[0], steps + 1, dtype=x0.dtype)
    for a in range(0, x0.shape[0], chunk):
        x = x0[a:a + chunk].clone()
        with torch.no_grad():
            m = system.target(x)
        J[a:a + chunk, 0] = m
        d = None
        for k in range(steps):
            if adversary is not None and k % hold == 0:
                _, grad = adversary.value_and_gradient(x, system.horizon)
                d = system.optimal_disturbance(x, grad.detach())
            with torch.no_grad():
                x = step_tensor(system, x, system.nominal_control(x), dt, "euler", d)
                m = torch.minimum(m, system.target(x))
            J[a:a + chunk, k + 1] = m
    return J


def lr_at(it: int, steps: int, lr: float, lr_end: float | None) -> float:
    """The step size at step ``it`` of ``steps``: ``lr`` throughout when ``lr_end`` is None, else
    the cosine from ``lr`` (step 0) to ``lr_end`` (the last step)."""
    if lr_end is None or steps <= 1:
        return lr
    c = 0.5 * (1.0 + math.cos(math.pi * it / (steps - 1)))
    return lr_end + (lr - lr_end) * c


def fit(vf, x0: torch.Tensor, J: torch.Tensor, dt: float, steps: int, lr: float, over: float,
        batch: int = 8192, log=print, lr_end: float | None = None) -> list[float]:
    """Adam on the asymmetric L1 loss of the module docstring (step size :func:`lr_at`);
    returns the loss per step."""
    opt = torch.optim.Adam(vf.net.parameters(), lr=lr)
    n, K = J.shape[0], J.shape[1] - 1
    losses = []
    t0 = time.perf_counter()
    for it in range(steps):
        for group in opt.param_groups:
            group["lr"] = lr_at(it, steps, lr, lr_end)
        i = torch.randint(0, n, (batch,))
        k = torch.randint(0, K + 1, (batch,))
        k[: batch // 2] = K
        e = vf._value(x0[i], k.to(x0.dtype) * dt) - J[i, k]
        loss = torch.where(e > 0, over * e, -e).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if it % 500 == 0 or it == steps - 1:
            log(f"step {it} loss {loss.item():.4f} ({time.perf_counter() - t0:.0f} s)")
    return losses


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("init", help="a tube-form model directory or .json to start from")
    p.add_argument("--out", required=True)
    p.add_argument("--rollouts", type=int, default=400_000)
    p.add_argument("--steps", type=int, default=6000)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--lr-end", type=float, default=None,
                   help="cosine-decay the step size to this by the last step (default: constant)")
    p.add_argument("--over", type=float, default=5.0, help="weight of an overestimate")
    p.add_argument("--dt", type=float, default=0.0025)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--level-only", action="store_true", help="store nominal_rate = None")
    p.add_argument("--wind", type=float, default=None,
                   help="fit for this wind bound (m/s^2 per axis) instead of the init's")
    p.add_argument("--adversary", default=None,
                   help="value function whose best response blows the wind in the rollouts "
                        "(needed when the system has a wind)")
    p.add_argument("--adversary-hold", type=int, default=1, metavar="STEPS",
                   help="keep each best response of the adversary for this many steps")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    vf = load_value_function(args.init)
    if vf.parameterization != "tube":
        raise ValueError(f"{args.init} is a {vf.parameterization!r} network; the fit needs 'tube'")
    if args.wind is not None:
        vf.system = make_system(vf.system.name, **{**vf.system.params(), "wind": args.wind})
    s = vf.system
    adversary = load_value_function(args.adversary) if args.adversary else None
    if adversary is not None and adversary.system.state_dim != s.state_dim:
        raise ValueError(f"--adversary {args.adversary} is a {adversary.system.state_dim}-D value; "
                         f"{s.name} is {s.state_dim}-D")
    K = int(round(s.horizon / args.dt))
    if abs(K * args.dt - s.horizon) > 1e-9 * s.horizon:
        raise ValueError(f"--dt {args.dt} does not divide the horizon {s.horizon}")
    x0 = s.sample_domain(args.rollouts)  # the global generator, seeded by --seed above
    t0 = time.perf_counter()
    J = stabiliser_value(s, x0, K, args.dt, adversary, hold=args.adversary_hold)
    share = [round(float((J[:, -1] > c).float().mean()), 4) for c in (0.0, 0.05, 0.1, 0.2)]
    print(f"{args.rollouts} rollouts of {K} steps in {time.perf_counter() - t0:.0f} s; share of "
          f"the domain with J(x, T) > 0, 0.05, 0.1, 0.2: {share}", flush=True)
    losses = fit(vf, x0, J, args.dt, args.steps, args.lr, args.over, lr_end=args.lr_end)
    if args.level_only:
        vf.system = make_system(s.name, **{**s.params(), "nominal_rate": None})
    meta = {"fit": {"target": "nominal stabiliser rollout value", "rollouts": args.rollouts,
                    "steps": args.steps, "lr": args.lr, "lr_end": args.lr_end, "over": args.over,
                    "dt": args.dt, "seed": args.seed,
                    "final_loss": losses[-1] if losses else None, "from": str(args.init),
                    "adversary": None if adversary is None else {
                        "kind": "best response to a value", "model": str(args.adversary),
                        "hold_steps": args.adversary_hold,
                        "sha256": adversary.fingerprint()}}}
    earlier = (vf.metadata or {}).get("fit")
    if earlier is not None:  # a fit continued from an earlier fit keeps that one's record
        meta["fit"]["continues"] = earlier
    print(f"wrote {save_value_function(vf, args.out, metadata=meta)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
