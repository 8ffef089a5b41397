"""Control-affine reachability systems.

A system is ``dx/dt = f(x) + G(x) u + E(x) d`` with control ``u`` in a set ``U`` and an optional
disturbance ``d`` in a set ``D``, a target function ``l(x)`` whose sub-zero level set is the target,
and a mode:

* ``"avoid"``: the target is unsafe; the control maximises ``<p, f>`` and the disturbance minimises.
* ``"reach"``: the target is the goal; the control minimises and the disturbance maximises.

The Hamiltonian and the optimal inputs are derived here, once, from the sets' ``extreme_point``:

    H(x, p) = <p, f(x)> + s * <G(x)^T p, u*> + ...,  u* = U.extreme_point(s * G(x)^T p),

with ``s = +1`` for avoid and ``s = -1`` for reach (then ``H`` is the min over ``u``). A subclass
writes only the open-loop drift, the input matrices and the target, on *columns* (see
:mod:`hj_envs.ops`), so the same code serves one float state, a NumPy batch and a torch batch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import torch

from hj_envs.ops import TorchOps
from hj_envs.ops import stack_columns as _stack
from hj_envs.policy import StabilisedPolicy
from hj_envs.sets import InputSet

__all__ = ["ControlAffineSystem", "Column", "MODES", "canonical"]

Column = Any  # a float, a NumPy array [B] or a torch tensor [B]
MODES = ("avoid", "reach")


def _is_zero(v: Column) -> bool:
    return isinstance(v, (int, float)) and v == 0


def _is_one(v: Column) -> bool:
    return isinstance(v, (int, float)) and v == 1


def _add(a: Column, b: Column) -> Column:
    """``a + b`` without an array operation when either side is a structural zero."""
    if _is_zero(a):
        return b
    if _is_zero(b):
        return a
    return a + b


def _lin_comb(coeffs: Sequence[Column], cols: Sequence[Column]) -> Column:
    """``sum_i coeffs[i] * cols[i]``, skipping structural zeros and unit factors (hot path)."""
    total: Column = 0.0
    for c, v in zip(coeffs, cols):
        if _is_zero(c) or _is_zero(v):
            continue
        term = v if _is_one(c) else (c if _is_one(v) else c * v)
        total = _add(total, term)
    return total


def _apply_matrix(acc: list[Column], M: list[list[Column]], v: Sequence[Column],
                  structure: tuple) -> list[Column]:
    """``acc + M v`` row by row, visiting only the structural non-zeros of ``M``."""
    out = list(acc)
    for i, terms in enumerate(structure):
        total = out[i]
        for j, c in terms:
            vj = v[j]
            term = vj if c == 1.0 else (M[i][j] * vj if c is None else c * vj)
            total = term if _is_zero(total) else total + term
        out[i] = total
    return out


class ControlAffineSystem(StabilisedPolicy):
    """Base class of every system. Subclasses set the class attributes and the four column methods.

    Class attributes:
        name: registry name, e.g. ``"dubins3d"``.
        state_names: one name per state dimension.
        control_names: one name per control dimension.
        periodic_dims: indices of angular dimensions (wrapped to their domain ``[low, high)``).
        param_dims: indices of parameter dimensions: states with zero dynamics (a layout's
            obstacle centre and radius, say) that the env draws per episode, the agent observes,
            the filter reads with the state, and training and verification sample like states;
            slices and plots fix them (:meth:`fixed_state`).

    Instance attributes set by ``__init__`` of the subclass via :meth:`_setup`:
        mode, horizon, control_set, disturbance_set, domain bounds.
    """

    name: ClassVar[str] = "system"
    state_names: ClassVar[tuple[str, ...]] = ()
    control_names: ClassVar[tuple[str, ...]] = ()
    periodic_dims: ClassVar[tuple[int, ...]] = ()
    param_dims: ClassVar[tuple[int, ...]] = ()

    mode: str
    horizon: float
    control_set: InputSet
    disturbance_set: InputSet | None
    domain_low: tuple[float, ...]
    domain_high: tuple[float, ...]
    #: sup over the domain and inputs of ``-dl/dt`` (how fast l can fall), if known; lets rollouts
    #: stop a trajectory early once it can no longer reach ``l <= 0`` in the remaining time.
    target_rate_bound: float | None = None

    def _setup(
        self,
        *,
        mode: str,
        horizon: float,
        control_set: InputSet,
        domain: tuple[Sequence[float], Sequence[float]],
        disturbance_set: InputSet | None = None,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"{type(self).__name__}: mode must be one of {MODES}, got {mode!r}")
        if not (math.isfinite(horizon) and horizon > 0):
            raise ValueError(f"{type(self).__name__}: horizon must be finite and > 0, got {horizon}")
        low = tuple(float(v) for v in domain[0])
        high = tuple(float(v) for v in domain[1])
        n = len(self.state_names)
        if len(low) != n or len(high) != n:
            raise ValueError(f"{type(self).__name__}: domain needs {n} bounds per side")
        if any(a >= b for a, b in zip(low, high)):
            raise ValueError(f"{type(self).__name__}: domain needs low < high, got {low}, {high}")
        if control_set.dim != len(self.control_names):
            raise ValueError(f"{type(self).__name__}: control set has dim {control_set.dim}")
        self.mode, self.horizon = mode, float(horizon)
        self.control_set, self.disturbance_set = control_set, disturbance_set
        self.domain_low, self.domain_high = low, high

    # ----------------------------------------------------------------- to be written by a system
    def drift(self, s: Sequence[Column], ops: type) -> list[Column]:
        """Open-loop dynamics ``f(x)``: n columns."""
        raise NotImplementedError

    def control_matrix(self, s: Sequence[Column], ops: type) -> list[list[Column]]:
        """Control Jacobian ``G(x)``: n rows of m entries (columns or constants)."""
        raise NotImplementedError

    def disturbance_matrix(self, s: Sequence[Column], ops: type) -> list[list[Column]] | None:
        """Disturbance Jacobian ``E(x)`` (n rows of d entries), or None without disturbance."""
        return None

    def target_columns(self, s: Sequence[Column], ops: type) -> Column:
        """Target function ``l(x)``; the target set is ``{l <= 0}``."""
        raise NotImplementedError

    def params(self) -> dict:
        """Constructor arguments that rebuild this system (JSON-serialisable)."""
        raise NotImplementedError

    # ----------------------------------------------------------------- state constraint (optional)
    @property
    def bounded_dims(self) -> tuple[int, ...]:
        """The non-periodic dimensions: those the domain box bounds."""
        return tuple(i for i in range(self.state_dim) if i not in self.periodic_dims)

    @property
    def exit_dims(self) -> tuple[int, ...]:
        """Dimensions whose domain bounds are physical limits: an env episode ends when the state
        leaves them, and reach rollouts under ``domain_exit="reach-fails"`` fail there. Default:
        :attr:`bounded_dims` (the whole box); a system whose other bounds only delimit where
        states are sampled and trained (the rocket's velocities and rate) narrows it. Parameter
        dimensions never exit (they do not move)."""
        return tuple(i for i in self.bounded_dims if i not in self.param_dims)

    @property
    def param_names(self) -> tuple[str, ...]:
        """The names of :attr:`param_dims`, in order."""
        return tuple(self.state_names[i] for i in self.param_dims)

    def check_fixed(self, fixed: dict[str, float] | None) -> dict[int, float]:
        """``{name: value}`` of state dimensions to hold fixed (parameters, usually) as
        ``{dim: value}``, after checking each name is a state and each value finite and inside
        the domain (a fixed value outside it has no training or certificate behind it)."""
        out: dict[int, float] = {}
        for name, value in (fixed or {}).items():
            if name not in self.state_names:
                raise ValueError(f"{self.name}: cannot fix {name!r}: no such state "
                                 f"(states: {', '.join(self.state_names)})")
            i = self.state_names.index(name)
            v = float(value)
            if not math.isfinite(v):
                raise ValueError(f"{self.name}: fixed {name} must be finite, got {value}")
            if not self.domain_low[i] <= v <= self.domain_high[i]:
                raise ValueError(f"{self.name}: fixed {name} = {v} lies outside its domain "
                                 f"[{self.domain_low[i]}, {self.domain_high[i]}]")
            out[i] = v
        return out

    def fixed_state(self, x: torch.Tensor, fixed: dict[str, float] | None) -> torch.Tensor:
        """``x`` ``[B, n]`` with the dimensions named in ``fixed`` set to their values (a new
        tensor; :meth:`check_fixed` checks the names and values)."""
        dims = self.check_fixed(fixed)
        if not dims:
            return x
        x = x.clone()
        for i, v in dims.items():
            x[..., i] = v
        return x

    #: reach mode: the value is a reach-avoid value that must also keep the state inside the
    #: exit box, ``c(x) = max_{i in exit_dims} max(low_i - x_i, x_i - high_i) <= 0`` along the
    #: path (:meth:`constraint`); the target is then ``max(l, c)`` (the system's
    #: ``target_columns`` returns it) and training adds the constraint term to the HJB-VI
    #: (:func:`training.losses.hjb_residual`).
    state_constrained: bool = False

    def exit_violation_columns(self, s: Sequence[Column], ops: type) -> Column:
        """``c(x) = max_{i in exit_dims} max(low_i - x_i, x_i - high_i)``: ``<= 0`` inside the exit
        box, the distance outside it along the worst dimension."""
        out: Column | None = None
        for i in self.exit_dims:
            v = ops.maximum(self.domain_low[i] - s[i], s[i] - self.domain_high[i])
            out = v if out is None else ops.maximum(out, v)
        if out is None:
            raise ValueError(f"{self.name}: no exit dimensions, so no exit box")
        return out

    def constraint(self, x: torch.Tensor) -> torch.Tensor | None:
        """``c(x)`` (:meth:`exit_violation_columns`), ``[B, n] -> [B]``, for a state-constrained
        system; None otherwise."""
        if not self.state_constrained:
            return None
        self._check(x)
        out = self.exit_violation_columns(x.unbind(-1), TorchOps)
        return out if isinstance(out, torch.Tensor) else torch.full(x.shape[:-1], float(out))

    # ----------------------------------------------------------------- derived, column form
    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def control_dim(self) -> int:
        return self.control_set.dim

    @property
    def disturbance_dim(self) -> int:
        return 0 if self.disturbance_set is None else self.disturbance_set.dim

    @property
    def sign(self) -> int:
        """+1 when the control maximises (avoid), -1 when it minimises (reach)."""
        return 1 if self.mode == "avoid" else -1

    def dynamics_columns(
        self, s: Sequence[Column], u: Sequence[Column], ops: type, d: Sequence[Column] | None = None
    ) -> list[Column]:
        """``f(x) + G(x) u (+ E(x) d)`` on columns."""
        out = self.drift(s, ops)
        out = _apply_matrix(out, self.control_matrix(s, ops), u, self._structure("control"))
        if d is not None:
            E = self.disturbance_matrix(s, ops)
            if E is not None:
                out = _apply_matrix(out, E, d, self._structure("disturbance"))
        return out

    def _structure(self, which: str) -> tuple:
        """Sparsity of ``G`` (or ``E``), found once per instance: for each row, the pairs
        ``(j, c)`` of its non-zero entries, ``c`` the constant or None for a state-dependent one.
        Evaluated on a torch batch, where constants come back as numbers and the rest as tensors;
        it lets the hot float path skip zero and unit factors without testing each one."""
        key = "_structure_" + which
        cached = self.__dict__.get(key)
        if cached is None:
            lo = torch.tensor(self.domain_low, dtype=torch.float64)
            hi = torch.tensor(self.domain_high, dtype=torch.float64)
            probe = list((0.5 * (lo + hi)).unsqueeze(0).unbind(-1))
            M = (self.control_matrix(probe, TorchOps) if which == "control"
                 else self.disturbance_matrix(probe, TorchOps))
            cached = tuple(
                tuple((j, None if isinstance(g, torch.Tensor) else float(g))
                      for j, g in enumerate(row)
                      if isinstance(g, torch.Tensor) or g != 0)
                for row in M)
            self.__dict__[key] = cached
        return cached

    def wrap_columns(self, s: list[Column]) -> list[Column]:
        """Wrap periodic components into ``[low, high)`` of the domain."""
        for i in self.periodic_dims:
            lo, hi = self.domain_low[i], self.domain_high[i]
            period = hi - lo
            v = s[i]
            if isinstance(v, torch.Tensor):
                w = torch.remainder(v - lo, period)
                w = torch.where(w >= period, w - period, w)
            elif isinstance(v, np.ndarray):
                w = np.remainder(v - lo, period)
                w = np.where(w >= period, w - period, w)
            else:
                w = (v - lo) % period
                if w >= period:
                    w -= period
            s[i] = w + lo
        return s

    # ----------------------------------------------------------------- derived, batched torch API
    @property
    def domain(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(low, high)`` float32 tensors ``[n]``: where states are sampled."""
        return torch.tensor(self.domain_low), torch.tensor(self.domain_high)

    @property
    def control_low(self) -> torch.Tensor:
        return torch.tensor(self.control_set.bounds[0])

    @property
    def control_high(self) -> torch.Tensor:
        return torch.tensor(self.control_set.bounds[1])

    def _check(self, x: torch.Tensor, name: str = "x", dim: int | None = None) -> None:
        dim = self.state_dim if dim is None else dim
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{self.name}: {name} must be a torch.Tensor, got {type(x).__name__}")
        if x.ndim != 2 or x.shape[-1] != dim:
            raise ValueError(f"{self.name}: {name} must have shape [B, {dim}], got {tuple(x.shape)}")

    def dynamics(self, x: torch.Tensor, u: torch.Tensor, d: torch.Tensor | None = None) -> torch.Tensor:
        """``dx/dt``: ``[B, n], [B, m] (, [B, d]) -> [B, n]``."""
        self._check(x)
        self._check(u, "u", self.control_dim)
        dc = None if d is None else d.unbind(-1)
        return _stack(self.dynamics_columns(x.unbind(-1), u.unbind(-1), TorchOps, dc), x)

    def target(self, x: torch.Tensor) -> torch.Tensor:
        """``l(x)``: ``[B, n] -> [B]``."""
        self._check(x)
        out = self.target_columns(x.unbind(-1), TorchOps)
        return out if isinstance(out, torch.Tensor) else torch.full(x.shape[:-1], float(out))

    def target_and_gradient(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(l(x) [B], dl/dx [B, n])``, detached. By autograd here; systems may override it with
        the closed form (value functions with the exact parameterization need it at every call)."""
        self._check(x)
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            lx = self.target(xg)
            (gl,) = torch.autograd.grad(lx.sum(), xg)
        return lx.detach(), gl.detach()

    def target_bounds(
        self, x: torch.Tensor, time_left: float, dt: float
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """Bounds ``(lower, upper)``, each ``[B]`` or None, on ``J = min_k l(x_k)`` for ``x: [B, n]``.

        ``lower <= J <= upper`` for *every* admissible trajectory ``x_0 = x, ..., x_K`` of a
        fixed-step Euler or RK4 integration with step ``dt`` and ``K = round(time_left / dt)``, the
        inputs held over each step and anywhere in their sets, so the bounds hold under any policy.
        Rollouts use them to stop trajectories whose outcome is decided (``lower > 0``: ``l`` never
        reaches 0; ``upper < 0``: it must). The default is the rate bound
        ``lower = l(x) - c * time_left`` with ``c = target_rate_bound`` (None when no rate is known)
        and no upper bound; Dubins-type systems and the rocket override it with heading-aware
        and ballistic bounds (:mod:`hj_envs.bounds`).
        """
        if self.target_rate_bound is None:
            return None, None
        return self.target(x) - self.target_rate_bound * float(time_left), None

    def _input_directions(self, x: torch.Tensor, p: torch.Tensor):
        s, pc = x.unbind(-1), p.unbind(-1)
        f = self.drift(s, TorchOps)
        G = self.control_matrix(s, TorchOps)
        p_f = _lin_comb(pc, f)
        # G^T p: m columns
        pG = [_lin_comb(pc, [row[j] for row in G]) for j in range(self.control_dim)]
        pE = None
        if self.disturbance_set is not None:
            E = self.disturbance_matrix(s, TorchOps)
            pE = [_lin_comb(pc, [row[j] for row in E]) for j in range(self.disturbance_dim)]
        return p_f, pG, pE

    def optimal_control(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """``argmax_u <p, f(x, u)>`` (avoid) or ``argmin`` (reach): ``[B, n], [B, n] -> [B, m]``."""
        self._check(x)
        self._check(p, "p")
        _, pG, _ = self._input_directions(x, p)
        return self.control_set.extreme_point(self.sign * _stack(pG, x))

    def optimal_disturbance(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor | None:
        """The disturbance's best response (opposing the control): ``[B, d]``, or None."""
        if self.disturbance_set is None:
            return None
        self._check(x)
        self._check(p, "p")
        _, _, pE = self._input_directions(x, p)
        return self.disturbance_set.extreme_point(-self.sign * _stack(pE, x))

    def hamiltonian(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """``H(x, p) = max_u min_d <p, f(x, u, d)>`` (avoid) / ``min_u max_d`` (reach): ``[B]``."""
        self._check(x)
        self._check(p, "p")
        p_f, pG, pE = self._input_directions(x, p)
        pG_t = _stack(pG, x)
        u = self.control_set.extreme_point(self.sign * pG_t)
        h = p_f + (pG_t * u).sum(-1)
        if pE is not None:
            pE_t = _stack(pE, x)
            h = h + (pE_t * self.disturbance_set.extreme_point(-self.sign * pE_t)).sum(-1)
        if not isinstance(h, torch.Tensor) or h.shape != x.shape[:-1]:
            h = torch.as_tensor(h, dtype=x.dtype, device=x.device).expand(x.shape[:-1]).clone()
        return h

    def wrap(self, x: torch.Tensor) -> torch.Tensor:
        """Wrap periodic dims of ``[B, n]`` into the domain."""
        if not self.periodic_dims:
            return x
        return torch.stack(self.wrap_columns(list(x.unbind(-1))), dim=-1)

    def sample_domain(
        self, n: int, generator: torch.Generator | None = None, dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> torch.Tensor:
        """``n`` states uniform over the domain box: ``[n, state_dim]``."""
        lo = torch.tensor(self.domain_low, dtype=dtype, device=device)
        hi = torch.tensor(self.domain_high, dtype=dtype, device=device)
        r = torch.rand(n, self.state_dim, generator=generator, dtype=dtype, device=device)
        return lo + (hi - lo) * r

    def in_domain(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, n] -> [B]`` bool: inside the domain box."""
        lo = torch.tensor(self.domain_low, dtype=x.dtype, device=x.device)
        hi = torch.tensor(self.domain_high, dtype=x.dtype, device=x.device)
        return ((x >= lo) & (x <= hi)).all(-1)

    # ----------------------------------------------------------------- identity
    def spec(self) -> dict:
        """``{"name": ..., "mode": ..., "params": ...}``: what certificates and checkpoints store."""
        return {"name": self.name, "mode": self.mode, "params": self.params()}

    def same_as(self, other: ControlAffineSystem) -> bool:
        return canonical(self.spec()) == canonical(other.spec())

    def same_dynamics_as(self, other: ControlAffineSystem) -> bool:
        """The same system but for :attr:`POLICY_PARAMS` (which set only the value-induced
        policy, not ``f``, ``G``, ``l``, the domain or the horizon): a grid solved for one is the
        ground truth of the other."""
        def strip(spec: dict) -> dict:
            params = {k: v for k, v in spec.get("params", {}).items()
                      if k not in self.POLICY_PARAMS}
            return canonical({**spec, "params": params})
        return strip(self.spec()) == strip(other.spec())

    def describe(self) -> str:
        return (
            f"{self.name} ({self.mode}), n={self.state_dim} {self.state_names}, "
            f"m={self.control_dim} {self.control_set}, horizon={self.horizon}"
        )

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params().items())
        return f"{type(self).__name__}({args})"


def canonical(obj: Any) -> Any:
    """Canonical form for comparison: floats rounded to 12 significant digits."""
    if isinstance(obj, dict):
        return {k: canonical(v) for k, v in sorted(obj.items())}
    if isinstance(obj, (list, tuple)):
        return [canonical(v) for v in obj]
    if isinstance(obj, float):
        return float(f"{obj:.12g}")
    return obj
