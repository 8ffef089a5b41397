"""A value function stored on a grid: ``V(x, tau)`` by interpolation, as torch.

Storage: ``values[k, i_1, ..., i_n] = V(axis_1[i_1], ..., axis_n[i_n], taus[k])`` on a uniform grid
with ``axis_j[i] = low_j + i * h_j``. For a non-periodic dimension the axis includes both ends
(``h_j = (high_j - low_j) / (N_j - 1)``); for a periodic one it covers ``[low_j, high_j)``
(``h_j = (high_j - low_j) / N_j``) and index ``N_j`` wraps to ``0``.

Evaluation (all batched, ``x: [B, n]``, ``tau``: float or ``[B]``):

* value: multilinear interpolation in space (periodic dims wrapped, other dims clamped to the
  grid box: a state outside the box takes the value at its projection onto the box) and linear
  interpolation in ``tau`` between stored slices (``tau`` clamped to ``[taus[0], taus[-1]]``);
* gradient: at every grid node the central difference ``(V[i+1] - V[i-1]) / (2 h)`` (one-sided
  at a non-periodic edge), multilinearly interpolated in the same way. This gradient is continuous
  in ``x``, so the value-induced policy ``u*(x, grad V)`` switches only where the node gradients
  change sign, not at every cell face as the piecewise-constant derivative of the interpolant would.

Files: :meth:`GridValueFunction.save` writes ``NAME.npz`` (compressed arrays: ``values`` float32,
``taus``) and ``NAME.json`` (metadata with a schema version, solver and versions, grid, accuracy,
system spec, horizon, sha256), each atomically. :func:`load_ground_truth` reads them back without
unpickling and checks the sha256 (and the system, if given).
"""

from __future__ import annotations

import hashlib
import io
import itertools
import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from hj_envs.fileio import atomic_write_bytes
from hj_envs.system import ControlAffineSystem
from hj_envs.value import ValueFunction, as_tau

__all__ = ["SCHEMA_VERSION", "GridValueFunction", "load_ground_truth"]

SCHEMA_VERSION = 1
FILE_KIND = "hj_envs.grid_value_function"


def _canon(obj):
    """JSON-stable canonical form (floats to 12 significant digits) for hashing metadata."""
    if isinstance(obj, dict):
        return {str(k): _canon(v) for k, v in sorted(obj.items())}
    if isinstance(obj, (list, tuple)):
        return [_canon(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(f"{float(obj):.12g}")
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


class GridValueFunction(ValueFunction):
    """``V(x, tau)`` from values on a uniform grid (see the module docstring for the math).

    Args:
        system: the system the values belong to (its domain box defines the grid box).
        values: ``[T, N_1, ..., N_n]`` array, ``V`` at the stored taus and grid nodes.
        taus: ``[T]`` increasing time-to-go of the slices (``taus[0]`` is normally 0).
        periodic_dims: dims that wrap (default: the system's).
        low, high: grid box per dim (default: the system's domain).
        metadata: extra JSON-serialisable information (solver, accuracy, ...), kept in files.
    """

    #: batches up to this size use the corner-vectorised evaluation, larger ones the corner loop
    vectorize_below: int = 4096

    def __init__(
        self,
        system: ControlAffineSystem,
        values: np.ndarray | torch.Tensor,
        taus: Sequence[float] | np.ndarray,
        periodic_dims: Sequence[int] | None = None,
        low: Sequence[float] | None = None,
        high: Sequence[float] | None = None,
        metadata: dict | None = None,
    ):
        vals = values.detach().cpu().numpy() if isinstance(values, torch.Tensor) else np.asarray(values)
        vals = np.array(vals, dtype=np.float32, order="C")  # own, writable copy
        n = system.state_dim
        if vals.ndim != n + 1:
            raise ValueError(f"values must have shape [T, *grid] with {n} grid dims, got {vals.shape}")
        taus_arr = np.asarray(taus, dtype=np.float64)
        if taus_arr.ndim != 1 or taus_arr.shape[0] != vals.shape[0]:
            raise ValueError(f"taus must have shape [{vals.shape[0]}], got {taus_arr.shape}")
        if taus_arr.shape[0] > 1 and np.any(np.diff(taus_arr) <= 0):
            raise ValueError("taus must be strictly increasing")
        if not np.all(np.isfinite(vals)):
            raise ValueError("values contain NaN or inf")
        self.system = system
        self.values = vals
        self.taus = taus_arr
        self.periodic_dims = tuple(system.periodic_dims if periodic_dims is None else periodic_dims)
        self.low = tuple(float(v) for v in (system.domain_low if low is None else low))
        self.high = tuple(float(v) for v in (system.domain_high if high is None else high))
        if len(self.low) != n or len(self.high) != n:
            raise ValueError(f"low/high need {n} entries")
        self.shape = tuple(int(s) for s in vals.shape[1:])
        if any(s < 2 for s in self.shape):
            raise ValueError(f"need >= 2 grid points per dim, got {self.shape}")
        self.spacings = tuple(
            (hi - lo) / (N if i in self.periodic_dims else N - 1)
            for i, (lo, hi, N) in enumerate(zip(self.low, self.high, self.shape))
        )
        self.metadata = dict(metadata or {})
        self._cache: dict = {}
        self._sha256: str | None = None

    # ------------------------------------------------------------------ geometry
    @property
    def horizon(self) -> float:
        return float(self.taus[-1])

    def axes(self) -> list[np.ndarray]:
        """Node coordinates per dim (float64)."""
        return [lo + h * np.arange(N) for lo, h, N in zip(self.low, self.spacings, self.shape)]

    def _tensors(self, device: torch.device, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        key = (str(device), dtype)
        if key not in self._cache:
            self._cache[key] = (
                torch.as_tensor(self.values, device=device).to(dtype).reshape(-1),
                torch.as_tensor(self.taus, device=device).to(dtype),
            )
        return self._cache[key]

    def _locate(self, x: torch.Tensor, tau: torch.Tensor):
        """Cell indices and weights: per dim ``(i0 [B], i1 [B], w1 [B])``, and the same for tau."""
        dims = []
        for j in range(x.shape[1]):
            N, h, lo = self.shape[j], self.spacings[j], self.low[j]
            p = (x[:, j] - lo) / h
            if j in self.periodic_dims:
                p = torch.remainder(p, N)
                i0 = torch.floor(p).long().clamp_(0, N - 1)
                w1 = p - i0.to(p.dtype)
                i1 = torch.remainder(i0 + 1, N)
            else:
                p = p.clamp(0.0, N - 1.0)
                i0 = torch.floor(p).long().clamp_(0, N - 2)
                w1 = p - i0.to(p.dtype)
                i1 = i0 + 1
            dims.append((i0, i1, w1))
        _, taus = self._tensors(x.device, x.dtype)
        T = len(self.taus)
        if T == 1:
            zero = torch.zeros_like(tau, dtype=torch.long)
            t_loc = (zero, zero, torch.zeros_like(tau))
        else:
            t = tau.clamp(float(self.taus[0]), float(self.taus[-1]))
            k0 = (torch.searchsorted(taus, t.contiguous(), right=True) - 1).clamp_(0, T - 2)
            w1 = (t - taus[k0]) / (taus[k0 + 1] - taus[k0])
            t_loc = (k0, k0 + 1, w1)
        return dims, t_loc

    def _strides(self) -> list[int]:
        strides, s = [], 1
        for N in reversed(self.shape):
            strides.append(s)
            s *= N
        return list(reversed(strides))  # spatial strides; the slice stride is prod(shape)

    # ------------------------------------------------------------------ the contract
    def _value(self, x: torch.Tensor, tau: float | torch.Tensor) -> torch.Tensor:
        """``V(x, tau)``: ``[B, n]``, float or ``[B]`` -> ``[B]`` (x's device and dtype; no graph:
        the grid is data). ``value`` (inherited) also takes NumPy and one state."""
        return self._evaluate(x, tau, gradient=False)[0]

    def value_and_gradient(self, x: torch.Tensor, tau: float | torch.Tensor):
        """``(V [B], dV/dx [B, n])`` (gradient: interpolated central differences)."""
        return self._evaluate(x, tau, gradient=True)

    def _geometry(self, device: torch.device):
        """Cached per device: corner bits ``[K, n]`` (``K = 2^n``), strides, sizes, periodic mask."""
        key = ("geometry", str(device))
        if key not in self._cache:
            n = len(self.shape)
            bits = torch.tensor(list(itertools.product((0, 1), repeat=n)), dtype=torch.long,
                                device=device).reshape(2**n, n)
            strides = torch.tensor(self._strides(), dtype=torch.long, device=device)
            sizes = torch.tensor(self.shape, dtype=torch.long, device=device)
            periodic = torch.tensor([j in self.periodic_dims for j in range(n)], device=device)
            self._cache[key] = (bits, strides, sizes, periodic)
        return self._cache[key]

    def _evaluate(self, x: torch.Tensor, tau, gradient: bool):
        """Interpolate (see the module docstring). Batches up to ``vectorize_below`` states are
        vectorised over the ``2^n`` cell corners (low per-call overhead, e.g. one filter step);
        larger ones loop over the corners (less memory traffic per state)."""
        self._check_x(x)
        if not x.is_floating_point():
            raise TypeError(f"x must be a floating tensor, got {x.dtype}")
        x = x.detach()
        t = as_tau(tau, x).detach()
        flat, _ = self._tensors(x.device, x.dtype)
        dims, (k0, k1, wt) = self._locate(x, t)
        if x.shape[0] > self.vectorize_below:
            return self._evaluate_looped(x, flat, dims, k0, k1, wt, gradient)
        bits, strides, sizes, periodic = self._geometry(x.device)
        i0 = torch.stack([d[0] for d in dims], -1)                  # [B, n]
        i1 = torch.stack([d[1] for d in dims], -1)
        w1 = torch.stack([d[2] for d in dims], -1)
        on = bits.unsqueeze(0).bool()                                # [1, K, n]
        idx = torch.where(on, i1.unsqueeze(1), i0.unsqueeze(1))      # [B, K, n]
        w = torch.where(on, w1.unsqueeze(1), 1 - w1.unsqueeze(1)).prod(-1)  # [B, K]
        lin = (idx * strides).sum(-1)                                # [B, K]
        slice_stride = int(np.prod(self.shape))
        b0 = (k0 * slice_stride).unsqueeze(1)                        # [B, 1]
        b1 = (k1 * slice_stride).unsqueeze(1)
        wt0, wt1 = (1 - wt).unsqueeze(1), wt.unsqueeze(1)
        v = (w * (wt0 * flat[b0 + lin] + wt1 * flat[b1 + lin])).sum(-1)
        if not gradient:
            return v, None
        # central differences at every corner node, one-sided at non-periodic edges
        ip = torch.where(periodic, torch.remainder(idx + 1, sizes), (idx + 1).clamp(max=sizes - 1))
        im = torch.where(periodic, torch.remainder(idx - 1, sizes), (idx - 1).clamp(min=0))
        h = torch.tensor(self.spacings, dtype=x.dtype, device=x.device)
        steps = torch.where(periodic, torch.full_like(idx, 2), ip - im).to(x.dtype)  # [B, K, n]
        lin_p = lin.unsqueeze(-1) + (ip - idx) * strides             # [B, K, n]
        lin_m = lin.unsqueeze(-1) + (im - idx) * strides
        b0, b1 = b0.unsqueeze(-1), b1.unsqueeze(-1)
        diff = (wt0.unsqueeze(-1) * (flat[b0 + lin_p] - flat[b0 + lin_m])
                + wt1.unsqueeze(-1) * (flat[b1 + lin_p] - flat[b1 + lin_m]))
        g = (w.unsqueeze(-1) * diff / (steps * h)).sum(1)            # [B, n]
        return v, g

    def _evaluate_looped(self, x, flat, dims, k0, k1, wt, gradient: bool):
        """One corner at a time: less memory per state, faster for large batches."""
        strides = self._strides()
        slice_stride = int(np.prod(self.shape))
        n = x.shape[1]
        v = torch.zeros(x.shape[0], dtype=x.dtype, device=x.device)
        g = torch.zeros_like(x) if gradient else None
        for t_sel in (0, 1):
            kt, w_t = (k0, 1 - wt) if t_sel == 0 else (k1, wt)
            base_t = kt * slice_stride
            for corner in itertools.product((0, 1), repeat=n):
                w = w_t
                lin = base_t
                idx = []
                for j, c in enumerate(corner):
                    i0, i1, w1 = dims[j]
                    ij = i1 if c else i0
                    w = w * (w1 if c else 1 - w1)
                    lin = lin + ij * strides[j]
                    idx.append(ij)
                v = v + w * flat[lin]
                if gradient:
                    for j in range(n):
                        N, h = self.shape[j], self.spacings[j]
                        ij = idx[j]
                        if j in self.periodic_dims:
                            ip, im = torch.remainder(ij + 1, N), torch.remainder(ij - 1, N)
                            denom = 2.0 * h
                        else:
                            ip, im = (ij + 1).clamp(max=N - 1), (ij - 1).clamp(min=0)
                            denom = (ip - im).to(x.dtype) * h
                        lin_p = lin + (ip - ij) * strides[j]
                        lin_m = lin + (im - ij) * strides[j]
                        g[:, j] += w * (flat[lin_p] - flat[lin_m]) / denom
        return v, g

    # ------------------------------------------------------------------ identity and files
    def _meta_for_hash(self) -> dict:
        return {"shape": list(self.shape), "low": list(self.low), "high": list(self.high),
                "periodic_dims": list(self.periodic_dims), "taus": self.taus.tolist(),
                "system": self.system.spec()}

    def sha256(self) -> str:
        """sha256 over the float32 values (C order) and the canonical grid/system metadata."""
        if self._sha256 is None:
            self._sha256 = _hash(self.values, self._meta_for_hash())
        return self._sha256

    def fingerprint(self) -> dict:
        return {"kind": "grid", "sha256": self.sha256()}

    def metadata_dict(self) -> dict:
        """The JSON metadata written beside the arrays."""
        meta = {
            "schema_version": SCHEMA_VERSION,
            "kind": FILE_KIND,
            "system": self.system.spec(),
            "horizon": self.horizon,
            "grid": {"shape": list(self.shape), "low": list(self.low), "high": list(self.high),
                     "periodic_dims": list(self.periodic_dims), "spacings": list(self.spacings)},
            "taus": self.taus.tolist(),
            "dtype": "float32",
            "sha256": self.sha256(),
        }
        for k, val in self.metadata.items():
            meta.setdefault(k, val)
        return meta

    def save(self, path: str | os.PathLike) -> tuple[Path, Path]:
        """Write ``PATH`` (``.npz`` added if missing) and its ``.json``; returns both paths."""
        npz, js = _paths(path)
        npz.parent.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        np.savez_compressed(buf, values=self.values, taus=self.taus)
        atomic_write_bytes(npz, buf.getvalue())
        text = json.dumps(self.metadata_dict(), indent=1, sort_keys=True) + "\n"
        atomic_write_bytes(js, text.encode())
        return npz, js

    def __repr__(self) -> str:
        return (f"GridValueFunction({self.system.name}/{self.system.mode}, grid={self.shape}, "
                f"taus={len(self.taus)} in [{self.taus[0]:g}, {self.taus[-1]:g}])")


def _paths(path: str | os.PathLike) -> tuple[Path, Path]:
    p = Path(path)
    if p.suffix == ".json":
        p = p.with_suffix(".npz")
    if p.suffix != ".npz":
        p = p.with_name(p.name + ".npz")
    return p, p.with_suffix(".json")


def _hash(values: np.ndarray, meta: dict) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(values, dtype="<f4").tobytes())
    h.update(json.dumps(_canon(meta), sort_keys=True).encode())
    return h.hexdigest()


def load_ground_truth(
    path: str | os.PathLike, system: ControlAffineSystem | None = None
) -> GridValueFunction:
    """Read a saved :class:`GridValueFunction` (``.npz`` + ``.json``), verifying its sha256.

    Args:
        path: the ``.npz`` (or ``.json``, or the stem) written by :meth:`GridValueFunction.save`.
        system: if given, must be the same system (name, mode, parameters) as the stored spec;
            otherwise the system is rebuilt from the stored spec via the registry.

    Raises:
        FileNotFoundError: a file is missing. ValueError: wrong schema, sha256 mismatch or a
        different system.
    """
    from hj_envs.systems import system_from_spec

    npz, js = _paths(path)
    for p in (npz, js):
        if not p.exists():
            raise FileNotFoundError(f"ground-truth file not found: {p}")
    meta = json.loads(js.read_text())
    if meta.get("kind") != FILE_KIND:
        raise ValueError(f"{js} is not a grid value function (kind={meta.get('kind')!r})")
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"{js}: unsupported schema_version {meta.get('schema_version')!r}, "
                         f"expected {SCHEMA_VERSION}")
    stored = system_from_spec(meta["system"]) if system is None else None
    if system is not None:  # compare specs directly: a user's own system need not be registered
        if _canon(system.spec()) != _canon(meta["system"]):
            # a grid does not depend on the policy's parameters (POLICY_PARAMS): the caller's
            # system with its own stabiliser may use a grid solved for the same dynamics
            try:
                stored = system_from_spec(meta["system"])
            except ValueError:
                stored = None
            if stored is None or not stored.same_dynamics_as(system):
                raise ValueError(f"{npz} was solved for {meta['system']}, not {system.spec()}")
    else:
        system = stored
    with np.load(npz, allow_pickle=False) as data:
        values, taus = data["values"], data["taus"]
    grid = meta["grid"]
    other = {k: v for k, v in meta.items()
             if k not in ("schema_version", "kind", "system", "horizon", "grid", "taus", "dtype",
                          "sha256")}
    vf = GridValueFunction(system, values, taus, periodic_dims=grid["periodic_dims"],
                           low=grid["low"], high=grid["high"], metadata=other)
    # the file's identity is the hash over what it stores: a system rebuilt from an older spec
    # (parameters added since take their LEGACY_PARAMS values) or the caller's system with other
    # policy parameters keeps the file's sha256, checked against the stored spec
    sha = _hash(vf.values, {**vf._meta_for_hash(), "system": meta["system"]})
    if sha != meta.get("sha256"):
        raise ValueError(f"{npz}: sha256 mismatch (file {sha[:12]}..., metadata "
                         f"{str(meta.get('sha256'))[:12]}...): the data or metadata were altered")
    vf._sha256 = sha
    return vf
