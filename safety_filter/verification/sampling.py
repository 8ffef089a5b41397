"""Sampling of the sets that verification tests: level sets and bands of ``V(x, T)``.

Avoid: the level set of ``level`` is ``{x in X : V(x, T) > level}`` and its band of width ``w`` is
``{level < V(x, T) <= level + w}``; reach mirrors both (``V < level``, ``level - w <= V < level``).
``X`` is the system's domain box, optionally restricted by a region ``[B, n] -> [B]`` bool.
States are drawn i.i.d. uniform on the set by rejection sampling from the domain.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

__all__ = [
    "MIN_ACCEPTANCE", "EmptyLevelSetError", "check_value_function", "derive_seed", "level_mask",
    "sample_level_set", "set_mask",
]

#: default smallest acceptance rate of rejection sampling; below it the level set is treated as
#: numerically empty (its recovered set is then empty and nothing is certified)
MIN_ACCEPTANCE = 1e-3


class EmptyLevelSetError(RuntimeError):
    """Rejection sampling found no state of the requested level set (it is, numerically, empty)."""


def derive_seed(seed: int, *key: int) -> int:
    """A 63-bit seed derived from the run seed and a spawn key (iteration, shard, ...)."""
    ss = np.random.SeedSequence(entropy=int(seed), spawn_key=tuple(int(k) for k in key))
    a, b = ss.generate_state(2, dtype=np.uint32)
    return int((int(a) << 31) ^ int(b)) & ((1 << 63) - 1)


def level_mask(values: torch.Tensor, level: float, mode: str) -> torch.Tensor:
    """Membership of the tested level set: ``V > level`` (avoid) or ``V < level`` (reach)."""
    return values > level if mode == "avoid" else values < level


def set_mask(values: torch.Tensor, level: float, mode: str,
             width: float | None = None) -> torch.Tensor:
    """The level set (``width`` None) or its band ``{level < V <= level + width}`` (avoid;
    reach: ``{level - width <= V < level}``)."""
    keep = level_mask(values, level, mode)
    if width is None:
        return keep
    return keep & (values <= level + width if mode == "avoid" else values >= level - width)


def check_value_function(vf) -> None:
    """``TypeError`` unless ``vf`` has a system, ``value`` and ``value_and_gradient``."""
    for attr in ("system", "value", "value_and_gradient"):
        if not hasattr(vf, attr):
            raise TypeError(f"value function {type(vf).__name__} has no attribute {attr!r}; "
                            "expected the hj_envs.value.ValueFunction contract")


def _values(vf, x: torch.Tensor, tau: float) -> torch.Tensor:
    with torch.no_grad():
        v = vf.value(x, tau)
    if v.shape != x.shape[:1]:
        raise ValueError(f"value function returned shape {tuple(v.shape)} for {x.shape[0]} states")
    bad = ~torch.isfinite(v)
    if bool(bad.any()):
        raise ValueError(f"value function returned {int(bad.sum())} non-finite (NaN/inf) values "
                         f"of {v.numel()} at tau={tau:g}; first bad state {x[bad][0].tolist()}")
    return v


def _describe(level: float, mode: str, width: float | None) -> str:
    op = ">" if mode == "avoid" else "<"
    if width is None:
        return f"V(x, T) {op} {level:.6g}"
    if mode == "avoid":
        return f"{level:.6g} < V(x, T) <= {level + width:.6g}"
    return f"{level - width:.6g} <= V(x, T) < {level:.6g}"


def sample_level_set(vf, n: int, level: float, generator: torch.Generator,
                     dtype: torch.dtype, device: torch.device | str,
                     region: Callable[[torch.Tensor], torch.Tensor] | None = None,
                     max_batch: int = 262144, min_acceptance: float = MIN_ACCEPTANCE,
                     width: float | None = None):
    """Rejection-sample ``n`` states uniform on ``{x in X : V(x, T) > level}`` (reach: ``<``), or on
    its band of width ``width`` (:func:`set_mask`).

    ``X`` is the system's domain box, restricted by ``region(x: [B, n]) -> [B] bool`` when given.
    Raises :class:`EmptyLevelSetError` once more than ``max(n, 100) / min_acceptance`` candidates
    were drawn without finding ``n`` states (the set then holds less than about
    ``min_acceptance`` of the domain). Returns ``(x [n, dim], V(x, T) [n], candidates drawn,
    candidates accepted)``.
    """
    budget = max(n, 100) / float(min_acceptance)
    system = vf.system
    T = system.horizon
    xs, vs = [], []
    have, drawn, accepted = 0, 0, 0
    while have < n:
        need = n - have
        rate = accepted / drawn if accepted else (1.0 if drawn == 0 else 1.0 / (drawn + 1))
        m = int(min(max_batch, max(256, math.ceil(1.2 * need / rate) + 64)))
        cand = system.sample_domain(m, generator=generator, dtype=dtype, device=device)
        drawn += m
        if region is not None:  # V only where the region admits the candidate
            cand = cand[region(cand)]
        v = _values(vf, cand, T)
        keep = set_mask(v, level, system.mode, width)
        accepted += int(keep.sum())
        xs.append(cand[keep][:need])
        vs.append(v[keep][:need])
        have += int(xs[-1].shape[0])
        if have < n and drawn >= budget:
            raise EmptyLevelSetError(
                f"only {accepted} states with {_describe(level, system.mode, width)} among "
                f"{drawn} candidates (acceptance below {min_acceptance:g}): the level set is "
                "numerically empty")
    return torch.cat(xs), torch.cat(vs), drawn, accepted
