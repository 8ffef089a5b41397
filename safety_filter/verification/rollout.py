"""Batched closed-loop rollouts under the value-induced policy, and the cost ``J`` they define.

From an initial state ``x_0`` at time-to-go ``tau = T`` the policy is

    u_k = u*(x_k, grad_x V(x_k, tau_k)),   tau_k = T - k dt,   k = 0, ..., K - 1,   K = T / dt,

(with the disturbance's best response ``d_k = d*(x_k, grad V)`` when the system has one), the state is
advanced by a fixed-step integrator (:mod:`hj_envs.integrators`), and ``l`` is evaluated at every
step ``x_0, ..., x_K``. The trajectory's cost is ``J(x_0) = min_k l(x_k)``. A rollout *fails* when

* avoid: ``J <= 0`` (the unsafe target was entered);
* reach: ``J > 0`` (the goal was never reached).

Leaving the domain (``RolloutConfig.domain_exit``). The envs end a reach episode that leaves the
domain (its non-periodic box) as a failure, so with ``"reach-fails"`` (the default) a reach
trajectory that leaves the domain before entering the target fails there: ``l`` counts as
``+inf`` from the step it is first outside (a step that is in the target counts as reached, as in
the env). Without it the rocket, whose landing zone ``|px| < 20, py < 20`` has no floor while the
domain ends at ``py = 10``, "lands" below the floor. ``"ignore"`` integrates outside the domain
(what certificates issued before this setting existed did; :meth:`RolloutConfig.from_record`
reads a missing field as ``"ignore"``). Avoid trajectories are never stopped at the domain's edge.

Two sound shortcuts make the failure flags cheap (``full=False``): a trajectory is finished as soon
as its outcome is decided. With ``(b_lo, b_up) = system.target_bounds(x_k, T - k dt, dt)``, bounds
on ``min l`` over the remaining steps of *every* admissible trajectory (the rate bound ``l - c t``
by default; Dubins-type systems add heading-aware bounds and the rocket ballistic ones,
:mod:`hj_envs.bounds`), the target is surely entered when ``l(x_k) <= 0`` or ``b_up < 0`` and
surely missed when ``b_lo > 0``. Avoid: the first is a failure, the second a success; reach: the
other way round (with ``"reach-fails"`` only ``l(x_k) <= 0`` counts as reached: a trajectory bound
to enter the target may still leave the domain first). Because the bounds hold for any inputs,
the shortcut never changes a flag (checked against ``full=True`` in the tests). Finished
trajectories leave the batch at once, so later steps evaluate the value network on fewer states.
``full=True`` runs every trajectory to the end and returns the exact ``J`` (for histograms and the
refined correction's training data). Nothing per-step is stored.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import torch

from hj_envs.integrators import INTEGRATORS, step_tensor

__all__ = ["DOMAIN_EXIT", "DomainBox", "RolloutConfig", "RolloutResult", "check_dt", "rollout"]

#: what a trajectory leaving the domain means (RolloutConfig.domain_exit)
DOMAIN_EXIT = ("reach-fails", "ignore")

#: slack of the early-exit tests, relative to ``1 + |l|``, for float32 rounding of the bounds
_BOUND_SLACK = 1e-5


@dataclass(frozen=True)
class RolloutConfig:
    """Settings of verification rollouts (stored in certificates).

    Attributes:
        dt: integration step; must divide the horizon (``T / dt`` an integer within 1e-9).
        integrator: ``"euler"`` or ``"rk4"`` (:data:`hj_envs.integrators.INTEGRATORS`).
        batch_size: states per chunk (bounds memory; chunks run one after the other).
        shortcuts: finish trajectories whose outcome is decided (see the module docstring).
        domain_exit: ``"reach-fails"`` (a reach trajectory that leaves the domain before the
            target fails, as in the envs) or ``"ignore"`` (module docstring).
    """

    dt: float = 0.0025
    integrator: str = "euler"
    batch_size: int = 65536
    shortcuts: bool = True
    domain_exit: str = "reach-fails"

    def __post_init__(self) -> None:
        if not (isinstance(self.dt, (int, float)) and math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"RolloutConfig: dt must be a finite number > 0, got {self.dt!r}")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"RolloutConfig: unknown integrator {self.integrator!r}; "
                             f"known: {sorted(INTEGRATORS)}")
        if int(self.batch_size) < 1:
            raise ValueError(f"RolloutConfig: batch_size must be >= 1, got {self.batch_size}")
        if self.domain_exit not in DOMAIN_EXIT:
            raise ValueError(f"RolloutConfig: domain_exit must be one of {DOMAIN_EXIT}, got "
                             f"{self.domain_exit!r}")

    @classmethod
    def from_record(cls, record: dict) -> RolloutConfig:
        """The config a certificate's ``rollout`` record describes; records written before
        ``domain_exit`` existed integrated outside the domain, so a missing field is
        ``"ignore"``."""
        return cls(**{"domain_exit": "ignore", **record})

    def steps(self, horizon: float) -> int:
        """``K = T / dt``; raises ``ValueError`` if ``dt`` does not divide the horizon."""
        k = round(horizon / self.dt)
        if k < 1 or abs(k * self.dt - horizon) > 1e-9 * max(1.0, horizon):
            raise ValueError(f"dt={self.dt} does not divide the horizon T={horizon}")
        return int(k)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class RolloutResult:
    """Outcome of :func:`rollout` for ``B`` initial states.

    Attributes:
        failed: ``[B]`` bool, the failure flags defined in the module docstring.
        cost: ``[B]`` exact ``J = min_k l(x_k)`` when run with ``full=True``, else None.
        state_steps: number of (state, step) value-and-gradient evaluations performed.
        steps: ``K``, the number of integration steps of a full trajectory.
    """

    failed: torch.Tensor
    cost: torch.Tensor | None
    state_steps: int
    steps: int


class DomainBox:
    """The domain's exit box (:attr:`~hj_envs.system.ControlAffineSystem.exit_dims`, by default
    every non-periodic dimension) on a device and dtype, built once per batch of rollouts."""

    def __init__(self, system, like: torch.Tensor):
        self.dims = list(system.exit_dims)
        self.lo = torch.tensor([system.domain_low[i] for i in self.dims], dtype=like.dtype,
                               device=like.device)
        self.hi = torch.tensor([system.domain_high[i] for i in self.dims], dtype=like.dtype,
                               device=like.device)

    def outside(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, n] -> [B]`` bool: outside the box in some exit dimension (the envs'
        ``Task.in_domain``, negated)."""
        xs = x[:, self.dims]
        return ((xs < self.lo) | (xs > self.hi)).any(-1)

    def mask_exits(self, x: torch.Tensor, l: torch.Tensor, dead: torch.Tensor):
        """The ``"reach-fails"`` rule on one step: a trajectory that is outside the box and not in
        the target is dead from here on, and ``l`` is ``+inf`` on dead rows. Returns
        ``(l, dead)``."""
        dead = dead | (self.outside(x) & (l > 0))
        return torch.where(dead, torch.full_like(l, math.inf), l), dead


def _policy_step(vf, system, x: torch.Tensor, tau: float, dt: float, method: str) -> torch.Tensor:
    _, grad = vf.value_and_gradient(x, tau)
    if not torch.isfinite(grad).all():
        raise ValueError(f"value function returned a non-finite gradient at tau={tau:g} "
                         f"({int((~torch.isfinite(grad)).any(-1).sum())} of {x.shape[0]} states)")
    u = system.optimal_control(x, grad)
    d = system.optimal_disturbance(x, grad)
    return step_tensor(system, x, u, dt, method, d)


def _rollout_chunk(vf, x0: torch.Tensor, config: RolloutConfig, full: bool):
    system = vf.system
    horizon = system.horizon
    K = config.steps(horizon)
    dt, method = config.dt, config.integrator
    avoid = system.mode == "avoid"
    shortcuts = config.shortcuts and not full
    B = x0.shape[0]
    failed = torch.zeros(B, dtype=torch.bool, device=x0.device)
    x = x0
    idx = torch.arange(B, device=x0.device)
    exits = config.domain_exit == "reach-fails" and not avoid
    box = DomainBox(system, x0) if exits else None
    dead = torch.zeros(B, dtype=torch.bool, device=x0.device) if exits and not shortcuts else None
    l = system.target(x)
    cost = None if shortcuts else l.clone()  # running minimum of l (no shortcuts)
    state_steps = 0
    for k in range(K + 1):
        time_left = horizon - k * dt
        if not shortcuts:
            if dead is not None and k > 0:  # left the domain outside the target: l = +inf on
                l, dead = box.mask_exits(x, l, dead)
            if k > 0:
                cost = torch.minimum(cost, l)
        else:
            lower, upper = system.target_bounds(x, time_left, dt)
            hit = l <= 0
            if lower is not None or upper is not None:
                slack = _BOUND_SLACK * (1.0 + l.abs())
            if upper is not None and not exits:  # l must reach 0 on every trajectory from here
                hit = hit | (upper < -slack)
            if lower is not None:  # l can no longer reach 0
                hopeless = lower > slack
            else:
                hopeless = torch.zeros_like(hit)
            if exits:  # left the domain before the target: failed
                hopeless = hopeless | (box.outside(x) & ~hit)
            if avoid:
                failed[idx[hit]] = True
            else:
                failed[idx[hopeless & ~hit]] = True
            keep = ~(hit | hopeless)
            if k == K:
                if not avoid:  # never reached the goal
                    failed[idx[keep]] = True
                break
            if not bool(keep.all()):
                x, idx = x[keep], idx[keep]
            if x.shape[0] == 0:
                break
        if k == K:
            break
        x = _policy_step(vf, system, x, time_left, dt, method)
        state_steps += x.shape[0]
        l = system.target(x)
    if not shortcuts:
        failed = cost <= 0 if avoid else cost > 0
    return failed, cost, state_steps, K


def rollout(vf, x0: torch.Tensor, config: RolloutConfig | None = None, *,
            full: bool = False) -> RolloutResult:
    """Roll ``x0: [B, n]`` out under ``vf``'s induced policy from ``tau = T`` to 0.

    Runs in chunks of ``config.batch_size`` under ``torch.no_grad()`` on ``x0``'s device and dtype.
    ``full=True`` returns the exact trajectory minimum ``J`` in ``cost`` (no shortcuts).
    """
    config = config or RolloutConfig()
    system = vf.system
    system._check(x0, "x0")
    failed, costs, total = [], [], 0
    K = config.steps(system.horizon)
    with torch.no_grad():
        for chunk in x0.split(int(config.batch_size)):
            f, c, s, K = _rollout_chunk(vf, chunk, config, full)
            failed.append(f)
            total += s
            if c is not None:
                costs.append(c)
    if not failed:
        empty = torch.zeros(0, dtype=torch.bool, device=x0.device)
        return RolloutResult(empty, x0.new_zeros(0) if full else None, 0, K)
    return RolloutResult(torch.cat(failed), torch.cat(costs) if full else None, total, K)


def check_dt(vf, x0: torch.Tensor, config: RolloutConfig, tolerance: float = 0.01) -> dict:
    """Halve ``dt`` on the states ``x0: [B, n]`` and compare which fail.

    Returns a JSON-ready dict with both failure counts, the number and fraction of states whose
    flag changed, the ``tolerance`` on that fraction and whether it ``passed``.
    """
    if not (0 <= tolerance <= 1):
        raise ValueError(f"dt-check tolerance must be in [0, 1], got {tolerance}")
    coarse = rollout(vf, x0, config)
    fine = rollout(vf, x0, replace(config, dt=config.dt / 2))
    changed = int((coarse.failed != fine.failed).sum())
    n = int(x0.shape[0])
    frac = changed / n if n else 0.0
    return {
        "states": n, "dt": config.dt, "half_dt": config.dt / 2,
        "failures_dt": int(coarse.failed.sum()), "failures_half_dt": int(fine.failed.sum()),
        "changed": changed, "changed_fraction": frac, "tolerance": float(tolerance),
        "passed": frac <= tolerance,
    }
