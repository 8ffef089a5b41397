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

Adversary families (systems with a disturbance input ``d`` in a box ``D``). The rollout above plays
the disturbance's best response to the *learned* value, ``d_k = d*(x_k, grad V)``: a failure it
finds is real, but a state it passes is only safe against that one learned adversary. With
``random_signals = R > 0`` and/or ``falsifier_iterations = I > 0`` a state fails if its rollout
(the same value-induced control policy) fails against *any* member of the family

* (a) ``"best-response"``: ``d*(x_k, grad V(x_k, tau_k))``, as above;
* (b) ``"random"``: ``R`` open-loop bang-bang signals, piecewise constant over
  ``signal_period`` seconds, each piece a corner of ``D`` drawn uniformly, signal ``j`` from a
  generator seeded by ``(adversary_seed, j)``: the same ``R`` signals for every state, fixed
  before any state is sampled;
* (c) ``"falsifier"``: per state, a cross-entropy search over bang-bang sequences of
  ``falsifier_pieces`` equal pieces of the horizon. Each piece and disturbance axis picks the
  upper corner with probability ``q`` (initially 1/2); each of ``I`` iterations draws
  ``falsifier_samples`` sequences per state, rolls them out (with the shortcuts: a sequence stops
  once its outcome is decided) scoring each by the smallest ``l`` it reached, and moves ``q``
  towards the ``falsifier_elite`` sequences that came closest to failing (avoid: lowest score;
  reach: highest), ``q <- 0.7 q_elite + 0.3 q`` clipped to ``[0.05, 0.95]`` (with ``full`` every
  sequence runs to the end and the score is its exact ``J``). Its randomness comes from a
  generator seeded by ``(adversary_seed, chunk)``, independent of the state sample.

States that already failed against an earlier member are not rolled out again (with ``full``
every member runs on every state and ``cost`` is the minimum, avoid, or maximum, reach, over the
family). A certificate verified this way says: with confidence ``1 - beta``, at most ``epsilon``
of the set fails against *this family*. It is not a worst case over all disturbance signals:
sampling tests finitely many signals per state, and a signal that no member tries can still
defeat the policy (the HJ value of the game is what would bound them all).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import torch

from hj_envs.integrators import INTEGRATORS, step_tensor

__all__ = ["ADVERSARIES", "DOMAIN_EXIT", "DomainBox", "RolloutConfig", "RolloutResult", "check_dt",
           "random_signals", "rollout"]

#: what a trajectory leaving the domain means (RolloutConfig.domain_exit)
DOMAIN_EXIT = ("reach-fails", "ignore")

#: slack of the early-exit tests, relative to ``1 + |l|``, for float32 rounding of the bounds
_BOUND_SLACK = 1e-5
#: the members of an adversary family, in the order a rollout tries them (module docstring)
ADVERSARIES = ("best-response", "random", "falsifier")
#: stream tags of the adversaries' generators
_RANDOM_TAG, _FALSIFIER_TAG = 0xB4B4, 0xFA15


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
        random_signals, signal_period, falsifier_iterations, falsifier_samples,
            falsifier_pieces, falsifier_elite, adversary_seed: the adversary family (module
            docstring); the defaults (no random signals, no falsifier) are the best response
            alone, which is what certificates issued before families existed used.
    """

    dt: float = 0.0025
    integrator: str = "euler"
    batch_size: int = 65536
    shortcuts: bool = True
    domain_exit: str = "reach-fails"
    random_signals: int = 0
    signal_period: float = 0.05
    falsifier_iterations: int = 0
    falsifier_samples: int = 8
    falsifier_pieces: int = 10
    falsifier_elite: int = 2
    adversary_seed: int = 0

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
        for name, low in (("random_signals", 0), ("falsifier_iterations", 0),
                          ("falsifier_samples", 2), ("falsifier_pieces", 1),
                          ("falsifier_elite", 1), ("adversary_seed", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"RolloutConfig: {name} must be an integer >= {low}, got {v!r}")
        if self.falsifier_elite >= self.falsifier_samples:
            raise ValueError("RolloutConfig: falsifier_elite must be below falsifier_samples")
        if not (isinstance(self.signal_period, (int, float)) and math.isfinite(self.signal_period)
                and self.signal_period > 0):
            raise ValueError(f"RolloutConfig: signal_period must be > 0, got {self.signal_period!r}")

    @property
    def has_family(self) -> bool:
        """Whether members beyond the best response are tried (random signals or a falsifier)."""
        return self.random_signals > 0 or self.falsifier_iterations > 0

    def adversary(self) -> dict:
        """The family in words and numbers, as a certificate records it (``"members"`` in the
        order tried; module docstring)."""
        members = ["best-response"]
        out: dict = {"members": members, "seed": self.adversary_seed}
        if self.random_signals:
            members.append("random")
            out["random"] = {"signals": self.random_signals, "period": self.signal_period,
                             "kind": "bang-bang, uniform corners"}
        if self.falsifier_iterations:
            members.append("falsifier")
            out["falsifier"] = {"method": "cross-entropy over bang-bang sequences",
                                "iterations": self.falsifier_iterations,
                                "samples": self.falsifier_samples,
                                "pieces": self.falsifier_pieces, "elite": self.falsifier_elite}
        return out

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
        state_steps: number of (state, step) value-and-gradient evaluations performed (every
            member of the adversary family included).
        steps: ``K``, the number of integration steps of a full trajectory.
        member_steps: the same count split by family member.
    """

    failed: torch.Tensor
    cost: torch.Tensor | None
    state_steps: int
    steps: int
    #: state-steps per family member (``"best-response"``, ``"random"``, ``"falsifier"``)
    member_steps: dict | None = None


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


def _policy_step(vf, system, x: torch.Tensor, tau: float, dt: float, method: str,
                 d: torch.Tensor | None = None) -> torch.Tensor:
    """One step of the value-induced control
    (:meth:`~hj_envs.system.ControlAffineSystem.policy_control`); the disturbance is ``d``
    (``[B, k]``) when given, else its best response to the learned value."""
    value, grad = vf.value_and_gradient(x, tau)
    if not torch.isfinite(grad).all():
        raise ValueError(f"value function returned a non-finite gradient at tau={tau:g} "
                         f"({int((~torch.isfinite(grad)).any(-1).sum())} of {x.shape[0]} states)")
    u = system.policy_control(x, value, grad)
    if d is None:
        d = system.optimal_disturbance(x, grad)
    return step_tensor(system, x, u, dt, method, d)


def _rollout_chunk(vf, x0: torch.Tensor, config: RolloutConfig, full: bool, disturbance=None,
                   running_min: torch.Tensor | None = None):
    """Roll one chunk out; ``disturbance(k, idx, x) -> [len(idx), k]`` (step ``k``, the live rows'
    indices in ``x0`` and their states) replaces the best response when given. ``running_min``
    (``[B]``, filled with ``+inf`` by the caller) receives ``min l`` over the steps each row was
    simulated for (with shortcuts, a row stops once its outcome is decided: an upper bound on
    ``J``, the falsifier's score)."""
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
        if running_min is not None:
            running_min[idx] = torch.minimum(running_min[idx], l.to(running_min.dtype))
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
        d = None if disturbance is None else disturbance(k, idx, x).to(x.dtype)
        x = _policy_step(vf, system, x, time_left, dt, method, d)
        state_steps += x.shape[0]
        l = system.target(x)
    if not shortcuts:
        failed = cost <= 0 if avoid else cost > 0
    return failed, cost, state_steps, K


def _corners(system, bits: torch.Tensor) -> torch.Tensor:
    """Bang-bang disturbances: ``bits`` (0/1, ``[..., k]``) -> ``lo + bits (hi - lo)``."""
    lo, hi = (torch.as_tensor(b, dtype=torch.float64, device=bits.device)
              for b in system.disturbance_set.bounds)
    return lo + bits.to(torch.float64) * (hi - lo)


def random_signals(system, config: RolloutConfig, device=None) -> torch.Tensor:
    """The family's ``R`` open-loop signals: ``[R, P, k]`` corners of the disturbance box, piece
    ``p`` covering ``[p T_s, (p + 1) T_s)`` with ``T_s = signal_period``; signal ``j`` from a
    generator seeded by ``(adversary_seed, j)``, so the same signals for every state."""
    pieces = max(1, math.ceil(system.horizon / config.signal_period - 1e-9))
    k = system.disturbance_dim
    out = []
    for j in range(config.random_signals):
        g = torch.Generator().manual_seed(hash((_RANDOM_TAG, config.adversary_seed, j))
                                          & 0x7FFF_FFFF_FFFF_FFFF)
        out.append(torch.randint(0, 2, (pieces, k), generator=g))
    if not out:
        return torch.zeros(0, pieces, k, dtype=torch.float64, device=device)
    return _corners(system, torch.stack(out).to(device))


def _piece(k: int, dt: float, period: float, pieces: int) -> int:
    return min(int(math.floor(k * dt / period + 1e-9)), pieces - 1)


def _fails(cost: torch.Tensor, avoid: bool) -> torch.Tensor:
    return cost <= 0 if avoid else cost > 0


def _falsify(vf, x0: torch.Tensor, config: RolloutConfig, chunk: int, full: bool = False
             ) -> tuple[torch.Tensor, torch.Tensor, int]:
    """The cross-entropy falsifier (module docstring) on ``x0 [B, n]``: ``(failed [B], worst
    score [B], state-steps)``; the score is the lowest ``min l`` a sequence reached before its
    outcome was decided (reach: the highest), so for a failing state it is ``<= 0``."""
    system = vf.system
    avoid = system.mode == "avoid"
    b, k = x0.shape[0], system.disturbance_dim
    p_n, m = config.falsifier_pieces, config.falsifier_samples
    period = system.horizon / p_n
    g = torch.Generator().manual_seed(hash((_FALSIFIER_TAG, config.adversary_seed, chunk))
                                      & 0x7FFF_FFFF_FFFF_FFFF)
    q = torch.full((b, p_n, k), 0.5, dtype=torch.float64)
    failed = torch.zeros(b, dtype=torch.bool, device=x0.device)
    worst = torch.full((b,), math.inf if avoid else -math.inf, dtype=x0.dtype, device=x0.device)
    steps = 0
    live = torch.arange(b)
    dt = config.dt
    for _ in range(config.falsifier_iterations):
        if not live.numel():
            break
        bits = (torch.rand((live.numel(), m, p_n, k), generator=g, dtype=torch.float64)
                < q[live, None]).to(torch.float64)  # [L, M, P, k]
        seq = _corners(system, bits.reshape(-1, p_n, k)).to(x0.device)  # [L * M, P, k]
        xs = x0[live.to(x0.device)].repeat_interleave(m, 0)

        def dist(step: int, idx: torch.Tensor, x: torch.Tensor, seq=seq) -> torch.Tensor:
            return seq[idx, _piece(step, dt, period, p_n)]

        runmin = torch.full((xs.shape[0],), math.inf, dtype=xs.dtype, device=xs.device)
        fl, exact, s, _ = _rollout_chunk(vf, xs, config, full, dist, None if full else runmin)
        steps += s
        cost = (exact if full else runmin).reshape(live.numel(), m)
        score = cost if avoid else -cost  # lower: closer to failing
        best = score.min(1).values
        hit = fl.reshape(live.numel(), m).any(1)
        lv = live.to(x0.device)
        worst[lv] = torch.minimum(worst[lv], best) if avoid else torch.maximum(worst[lv], -best)
        failed[lv[hit]] = True
        elite = score.topk(config.falsifier_elite, dim=1, largest=False).indices.cpu()
        chosen = torch.gather(bits, 1, elite[:, :, None, None].expand(-1, -1, p_n, k))
        q[live] = (0.7 * chosen.mean(1) + 0.3 * q[live]).clamp(0.05, 0.95)
        live = live[~hit.cpu()]
    return failed, worst, steps


def _family_chunk(vf, chunk: torch.Tensor, config: RolloutConfig, full: bool, index: int,
                  signals: torch.Tensor | None):
    """Best response, then the random signals and the falsifier on the states still passing."""
    system = vf.system
    avoid = system.mode == "avoid"
    f, c, s, K = _rollout_chunk(vf, chunk, config, full)
    members = {"best-response": s, "random": 0, "falsifier": 0}
    if signals is not None and signals.shape[0]:
        pieces = signals.shape[1]
        for sig in signals:
            todo = torch.arange(chunk.shape[0], device=chunk.device) if full else \
                torch.nonzero(~f).flatten()
            if not todo.numel():
                break

            def dist(step: int, idx: torch.Tensor, x: torch.Tensor, sig=sig) -> torch.Tensor:
                return sig[_piece(step, config.dt, config.signal_period, pieces)].expand(
                    idx.shape[0], -1)

            fj, cj, sj, _ = _rollout_chunk(vf, chunk[todo], config, full, dist)
            f[todo] |= fj
            if full:
                c = torch.minimum(c, cj) if avoid else torch.maximum(c, cj)
            members["random"] += sj
    if config.falsifier_iterations:
        todo = torch.arange(chunk.shape[0], device=chunk.device) if full else \
            torch.nonzero(~f).flatten()
        if todo.numel():
            ff, worst, sf = _falsify(vf, chunk[todo], config, index, full)
            f[todo] |= ff
            if full:
                c[todo] = torch.minimum(c[todo], worst) if avoid else torch.maximum(c[todo], worst)
            members["falsifier"] += sf
    return f, c, sum(members.values()), K, members


def rollout(vf, x0: torch.Tensor, config: RolloutConfig | None = None, *,
            full: bool = False) -> RolloutResult:
    """Roll ``x0: [B, n]`` out under ``vf``'s induced policy from ``tau = T`` to 0.

    Runs in chunks of ``config.batch_size`` under ``torch.no_grad()`` on ``x0``'s device and dtype.
    ``full=True`` returns the exact trajectory minimum ``J`` in ``cost`` (no shortcuts). With an
    adversary family (``config.has_family``) a state fails against any member (module
    docstring), and ``member_steps`` splits the cost by member.
    """
    config = config or RolloutConfig()
    system = vf.system
    system._check(x0, "x0")
    if config.has_family and system.disturbance_set is None:
        raise ValueError(f"an adversary family (random_signals, falsifier_iterations) needs a "
                         f"system with a disturbance input; {system.name} has none")
    failed, costs, total = [], [], 0
    members = {m: 0 for m in ADVERSARIES}
    K = config.steps(system.horizon)
    signals = (random_signals(system, config, x0.device) if config.random_signals else None)
    with torch.no_grad():
        for i, chunk in enumerate(x0.split(int(config.batch_size))):
            if config.has_family:
                f, c, s, K, per = _family_chunk(vf, chunk, config, full, i, signals)
                for key, v in per.items():
                    members[key] += v
            else:
                f, c, s, K = _rollout_chunk(vf, chunk, config, full)
                members["best-response"] += s
            failed.append(f)
            total += s
            if c is not None:
                costs.append(c)
    if not failed:
        empty = torch.zeros(0, dtype=torch.bool, device=x0.device)
        return RolloutResult(empty, x0.new_zeros(0) if full else None, 0, K, members)
    return RolloutResult(torch.cat(failed), torch.cat(costs) if full else None, total, K,
                         members)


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
