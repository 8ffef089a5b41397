"""Seeded Monte-Carlo comparison of value functions (or sets) over a system's domain.

Sets compared (``V`` a value function at time-to-go ``tau``, default the horizon ``T``):

* BRT: ``{x : V(x, tau) <= level}`` (``level = 0``; for a recovered set ``level = delta``).
* Assured set, the one a guarantee is about: for avoid the *safe set* ``{V > level}`` (the
  complement of the BRT); for reach the *reach set* ``{V < level}`` (the BRT up to its boundary,
  which has measure zero).

For a learned ``V`` against the truth ``V*`` (another value function, or a predicate
``x [B, n] -> bool [B]`` that is True on the true BRT):

* ``iou = vol(B ∩ B*) / vol(B ∪ B*)`` for the BRTs ``B``, ``B*``;
* ``false_safe = vol(A \\ A*) / vol(domain)``: claimed assured but not (the dangerous error;
  for avoid, labelled safe but inside the true BRT; for reach, labelled reachable but not);
* ``false_unsafe = vol(A* \\ A) / vol(domain)``: assured in truth but not claimed (conservatism);
* volumes of the learned, recovered (``level = delta``) and true assured sets, as domain fractions
  and in the state space's units (``fraction * prod(high - low)``).

All estimates are means of indicators over ``n_samples`` states drawn uniformly from the domain box
with a ``torch.Generator`` seeded by ``seed`` (same seed, same states on the same device),
evaluated in batches of ``batch_size`` on ``device`` (default CPU). The standard error of a
fraction ``p`` is ``sqrt(p (1 - p) / n_samples)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass

import torch

from hj_envs.system import ControlAffineSystem
from hj_envs.value import ValueFunction

__all__ = ["SetComparison", "brt_iou", "brt_volume_fraction", "compare_sets", "in_brt",
           "policy_rollout", "sample_batches", "sample_in_set", "set_volumes", "value_error"]

SetLike = ValueFunction | Callable[[torch.Tensor], torch.Tensor]


def sample_batches(
    system: ControlAffineSystem, n_samples: int, seed: int, batch_size: int = 65536,
    dtype: torch.dtype = torch.float32, device: torch.device | str | None = None,
) -> Iterator[torch.Tensor]:
    """Uniform states over the domain box, ``[b, n]`` batches totalling ``n_samples`` (seeded)."""
    if int(n_samples) < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples}")
    if int(batch_size) < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    gen = torch.Generator(device=device if device is not None else "cpu").manual_seed(int(seed))
    left = int(n_samples)
    while left > 0:
        b = min(left, int(batch_size))
        yield system.sample_domain(b, generator=gen, dtype=dtype, device=device)
        left -= b


def _horizon(obj: SetLike, system: ControlAffineSystem, tau: float | None) -> float:
    return float(system.horizon if tau is None else tau)


def in_brt(s: SetLike, x: torch.Tensor, tau: float, level: float = 0.0) -> torch.Tensor:
    """``[B]`` bool: ``V(x, tau) <= level`` for a value function, or the predicate's answer."""
    if isinstance(s, ValueFunction) or hasattr(s, "value"):
        return s.value(x, tau) <= level
    if callable(s):
        out = s(x)
        if not isinstance(out, torch.Tensor) or out.shape != x.shape[:1]:
            raise ValueError("a set predicate must return a bool tensor of shape [B]")
        return out.bool()
    raise TypeError(f"expected a value function or a predicate, got {type(s).__name__}")


def _in_assured(s: SetLike, x: torch.Tensor, tau: float, level: float, mode: str) -> torch.Tensor:
    """Assured set membership: safe ``V > level`` (avoid) / reach ``V < level`` (reach)."""
    if isinstance(s, ValueFunction) or hasattr(s, "value"):
        v = s.value(x, tau)
        return v > level if mode == "avoid" else v < level
    brt = in_brt(s, x, tau, level)
    return ~brt if mode == "avoid" else brt


def _brt_and_assured(s: SetLike, x: torch.Tensor, tau: float, mode: str
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """``(BRT [B], assured set [B], V [B] or None)`` at level 0 from one evaluation of ``s``."""
    if isinstance(s, ValueFunction) or hasattr(s, "value"):
        v = s.value(x, tau)
        return v <= 0.0, (v > 0.0 if mode == "avoid" else v < 0.0), v
    brt = in_brt(s, x, tau)
    return brt, (~brt if mode == "avoid" else brt), None


def _system_of(*objs: SetLike) -> ControlAffineSystem:
    for o in objs:
        if getattr(o, "system", None) is not None:
            return o.system
    raise ValueError("at least one argument must be a value function (it supplies the system)")


def _domain_volume(system: ControlAffineSystem) -> float:
    return math.prod(h - l for l, h in zip(system.domain_low, system.domain_high))


@dataclass
class SetComparison:
    """Results of :func:`compare_sets` (fractions are of the domain volume unless noted)."""

    mode: str
    tau: float
    n_samples: int
    seed: int
    iou: float
    false_safe: float
    false_unsafe: float
    learned_fraction: float
    true_fraction: float
    learned_brt_fraction: float
    true_brt_fraction: float
    domain_volume: float
    delta: float | None = None
    recovered_fraction: float | None = None
    recovered_iou: float | None = None
    recovered_false_safe: float | None = None
    recovered_false_unsafe: float | None = None

    @property
    def learned_volume(self) -> float:
        return self.learned_fraction * self.domain_volume

    @property
    def true_volume(self) -> float:
        return self.true_fraction * self.domain_volume

    @property
    def recovered_volume(self) -> float | None:
        return None if self.recovered_fraction is None else self.recovered_fraction * self.domain_volume

    def to_dict(self) -> dict:
        d = asdict(self)
        d.update(learned_volume=self.learned_volume, true_volume=self.true_volume,
                 recovered_volume=self.recovered_volume)
        return d


@torch.no_grad()
def compare_sets(
    learned: ValueFunction,
    truth: SetLike,
    delta: float | None = None,
    n_samples: int = 200_000,
    seed: int = 0,
    tau: float | None = None,
    batch_size: int = 65536,
    device: torch.device | str | None = None,
) -> SetComparison:
    """IoU, false-safe / false-unsafe fractions and volumes of ``learned`` against ``truth``.

    Args:
        learned: the value function under test (its ``system`` gives the domain and mode).
        truth: the reference, a value function or a predicate True on the true BRT.
        delta: if given, also score the recovered set (level ``delta`` instead of 0).
        n_samples, seed, batch_size: the Monte-Carlo sample (uniform over the domain box).
        tau: time-to-go of the comparison (default: the system's horizon).
        device: where the states are sampled and evaluated (default CPU).
    """
    system = learned.system
    t = _horizon(learned, system, tau)
    mode = system.mode
    counts = dict(inter=0, union=0, fs=0, fu=0, a=0, a_true=0, b=0, b_true=0,
                  r=0, r_inter=0, r_union=0, r_fs=0, r_fu=0)
    dtype = torch.float32
    for x in sample_batches(system, n_samples, seed, batch_size, dtype=dtype, device=device):
        b_l, a_l, v = _brt_and_assured(learned, x, t, mode)
        b_t, a_t, _ = _brt_and_assured(truth, x, t, mode)
        counts["inter"] += int((b_l & b_t).sum())
        counts["union"] += int((b_l | b_t).sum())
        counts["fs"] += int((a_l & ~a_t).sum())
        counts["fu"] += int((a_t & ~a_l).sum())
        counts["a"] += int(a_l.sum())
        counts["a_true"] += int(a_t.sum())
        counts["b"] += int(b_l.sum())
        counts["b_true"] += int(b_t.sum())
        if delta is not None:
            a_r = v > delta if mode == "avoid" else v < delta
            b_r = v <= delta
            counts["r"] += int(a_r.sum())
            counts["r_inter"] += int((b_r & b_t).sum())
            counts["r_union"] += int((b_r | b_t).sum())
            counts["r_fs"] += int((a_r & ~a_t).sum())
            counts["r_fu"] += int((a_t & ~a_r).sum())
    n = int(n_samples)
    res = SetComparison(
        mode=mode, tau=t, n_samples=n, seed=int(seed),
        iou=counts["inter"] / counts["union"] if counts["union"] else 1.0,
        false_safe=counts["fs"] / n, false_unsafe=counts["fu"] / n,
        learned_fraction=counts["a"] / n, true_fraction=counts["a_true"] / n,
        learned_brt_fraction=counts["b"] / n, true_brt_fraction=counts["b_true"] / n,
        domain_volume=_domain_volume(system),
    )
    if delta is not None:
        res.delta = float(delta)
        res.recovered_fraction = counts["r"] / n
        res.recovered_iou = counts["r_inter"] / counts["r_union"] if counts["r_union"] else 1.0
        res.recovered_false_safe = counts["r_fs"] / n
        res.recovered_false_unsafe = counts["r_fu"] / n
    return res


@torch.no_grad()
def brt_iou(a: SetLike, b: SetLike, n_samples: int = 200_000, seed: int = 0,
            tau: float | None = None, batch_size: int = 65536,
            device: torch.device | str | None = None) -> float:
    """``vol(B_a ∩ B_b) / vol(B_a ∪ B_b)`` for the BRTs ``{V <= 0}`` (or predicates) at ``tau``."""
    system = _system_of(a, b)
    t = _horizon(a, system, tau)
    inter = union = 0
    for x in sample_batches(system, n_samples, seed, batch_size, device=device):
        ia, ib = in_brt(a, x, t), in_brt(b, x, t)
        inter += int((ia & ib).sum())
        union += int((ia | ib).sum())
    return inter / union if union else 1.0


@torch.no_grad()
def brt_volume_fraction(s: SetLike, system: ControlAffineSystem | None = None,
                        n_samples: int = 200_000, seed: int = 0, tau: float | None = None,
                        level: float = 0.0, batch_size: int = 65536,
                        device: torch.device | str | None = None) -> float:
    """Fraction of the domain volume in ``{V(x, tau) <= level}`` (or the predicate's set)."""
    system = system if system is not None else _system_of(s)
    t = _horizon(s, system, tau)
    hits = 0
    for x in sample_batches(system, n_samples, seed, batch_size, device=device):
        hits += int(in_brt(s, x, t, level).sum())
    return hits / int(n_samples)


@torch.no_grad()
def set_volumes(learned: ValueFunction, truth: SetLike | None = None, delta: float | None = None,
                n_samples: int = 200_000, seed: int = 0, tau: float | None = None,
                batch_size: int = 65536, device: torch.device | str | None = None) -> dict:
    """Domain fractions and volumes of the learned, recovered (given ``delta``) and true assured
    sets (safe set for avoid, reach set for reach). Keys: ``learned_fraction``,
    ``recovered_fraction``, ``true_fraction`` (None when not asked) and the same ``*_volume``."""
    system = learned.system
    t = _horizon(learned, system, tau)
    mode = system.mode
    c = {"learned": 0, "recovered": 0, "true": 0}
    for x in sample_batches(system, n_samples, seed, batch_size, device=device):
        v = learned.value(x, t)
        c["learned"] += int((v > 0 if mode == "avoid" else v < 0).sum())
        if delta is not None:
            c["recovered"] += int((v > delta if mode == "avoid" else v < delta).sum())
        if truth is not None:
            c["true"] += int(_in_assured(truth, x, t, 0.0, mode).sum())
    n, vol = int(n_samples), _domain_volume(system)
    out = {}
    for key, asked in (("learned", True), ("recovered", delta is not None),
                       ("true", truth is not None)):
        f = c[key] / n if asked else None
        out[f"{key}_fraction"] = f
        out[f"{key}_volume"] = None if f is None else f * vol
    return out


@torch.no_grad()
def value_error(a: ValueFunction, b: ValueFunction, n_samples: int = 100_000, seed: int = 0,
                tau: float | None = None, batch_size: int = 65536,
                device: torch.device | str | None = None) -> dict:
    """Statistics of ``V_a(x, tau) - V_b(x, tau)`` over uniform states.

    With ``tau=None`` each sample also draws its own ``tau`` uniformly in ``[0, T]`` (``T`` the
    system's horizon); otherwise all samples use ``tau``. Returns ``mean_abs``, ``max_abs``,
    ``rmse``, ``mean`` (signed, ``a - b``) and ``n_samples``.
    """
    system = a.system
    T = float(system.horizon)
    gen_tau = torch.Generator().manual_seed(int(seed) + 1_000_003)
    s_abs = s_sq = s = 0.0
    m = 0.0
    for x in sample_batches(system, n_samples, seed, batch_size, dtype=torch.float64,
                            device=device):
        if tau is None:
            t = T * torch.rand(x.shape[0], generator=gen_tau, dtype=x.dtype).to(x.device)
        else:
            t = float(tau)
        d = a.value(x, t).double() - b.value(x, t).double()
        s_abs += float(d.abs().sum())
        s_sq += float((d * d).sum())
        s += float(d.sum())
        m = max(m, float(d.abs().max()))
    n = int(n_samples)
    return {"mean_abs": s_abs / n, "max_abs": m, "rmse": math.sqrt(s_sq / n), "mean": s / n,
            "n_samples": n}


def policy_rollout(
    vf: ValueFunction, x0: torch.Tensor, horizon: float | None = None, dt: float = 0.01,
    method: str = "rk4", record: bool = True,
) -> tuple[torch.Tensor | None, torch.Tensor]:
    """Roll out the value-induced policy ``u = u*(x, grad V(x, tau))`` from ``x0`` (against the
    disturbance's best response ``d*(x, grad V)`` when the system has one).

    The rollout starts at ``tau = T`` and steps ``ceil(T / dt)`` times with a zero-order hold on the
    control (the last step is shortened to end at ``tau = 0``). It is a small, self-contained helper
    for figures and metrics; the verification rollouts live in ``safety_filter``.

    Args:
        vf: any value function (its ``system`` supplies dynamics, optimal control and ``l``).
        x0: initial states ``[B, n]``.
        horizon: ``T`` (default: the system's horizon); dt: step; method: "euler" or "rk4".
        record: keep the whole trajectory.

    Returns:
        ``(trajectory [S + 1, B, n] or None, J [B])`` with ``J = min_k l(x_k)`` over all steps.
    """
    from hj_envs.integrators import step_tensor

    system = vf.system
    T = float(system.horizon if horizon is None else horizon)
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    steps = max(1, math.ceil(T / dt - 1e-9))
    x = x0.detach().clone()
    J = system.target(x)
    traj = [x] if record else None
    tau = T
    for _ in range(steps):
        h = min(dt, tau)
        value, grad = vf.value_and_gradient(x, tau)
        u = system.policy_control(x, value, grad)
        d = system.optimal_disturbance(x, grad)  # the worst case, as in verification rollouts
        x = step_tensor(system, x, u, h, method, d)
        J = torch.minimum(J, system.target(x))
        tau = max(tau - h, 0.0)
        if record:
            traj.append(x)
    return (torch.stack(traj) if record else None), J


@torch.no_grad()
def sample_in_set(
    vf: ValueFunction, n: int, seed: int = 0, level: float = 0.0, tau: float | None = None,
    assured: bool = True, max_draws: int = 10_000_000, batch_size: int = 65536,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """``n`` states uniform over ``{V(x, tau) > level}`` (avoid, assured) / ``{V < level}``
    (reach, assured), or over the BRT ``{V <= level}`` with ``assured=False``, by rejection."""
    system = vf.system
    t = float(system.horizon if tau is None else tau)
    out, have, drawn = [], 0, 0
    gen = torch.Generator(device=device if device is not None else "cpu").manual_seed(int(seed))
    while have < n:
        if drawn >= max_draws:
            raise ValueError(f"fewer than {n} of {drawn} draws fell in the set (level {level})")
        x = system.sample_domain(batch_size, generator=gen, device=device)
        drawn += batch_size
        v = vf.value(x, t)
        if assured:
            keep = v > level if system.mode == "avoid" else v < level
        else:
            keep = v <= level
        out.append(x[keep])
        have += int(keep.sum())
    return torch.cat(out)[:n]
