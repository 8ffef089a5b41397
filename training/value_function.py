"""A SIREN value function ``V(x, tau)`` with input encoding and one of three parameterisations.

Input encoding (:class:`InputEncoding`) maps a state ``x: [B, n]`` and time-to-go ``tau: [B]`` to
network features ``e: [B, d_in]``, time first:

* ``e_0 = (tau - time_mean) / time_scale``;
* an ``affine`` state dimension ``i`` gives ``(x_i - mean_i) / scale_i`` (after wrapping into the
  system's domain when ``wrap`` is set);
* a ``periodic`` dimension of period ``P`` gives the pair ``(sin(2 pi x_i / P), cos(2 pi x_i / P))``;
* optionally a last feature ``l(x) / target_scale`` (the target function itself).

Our models use ``mean = centre`` and ``scale = half-width`` of the domain (so features lie in
``[-1, 1]``), ``tau`` mapped from ``[0, T]`` to ``[-1, 1]`` and ``(sin, cos)`` for periodic dims.
Imported reference networks use their own affine encoding (see :mod:`training.reference`).

Parameterisations, with ``N = NN(e)`` the scalar network output and ``a`` ``output_scale``:

* ``vanilla``:  ``V = a N + b``                (needs a boundary loss at ``tau = 0``);
* ``residual``: ``V = l(x) + a N``;
* ``exact``:    ``V = l(x) + tau a N``          (``V(x, 0) = l(x)`` by construction);
* ``tube``:     ``V = l(x) - tau a softplus(N)``  (``V(x, 0) = l(x)`` and ``V <= l`` by
  construction: a tube's value is the minimum of ``l`` along the path, so it never exceeds
  ``l``; the exact form learns that only through the loss, and on the cart-pole it does not).

:meth:`NeuralValueFunction.value_and_gradient` returns ``V`` and ``dV/dx`` from one forward pass and
the analytic backward chain (:meth:`training.networks.Siren.forward_with_input_gradient`) composed
with the encoding's Jacobian and the ``l(x)`` / ``tau`` terms:

    dV/dx_i = [residual, exact: dl/dx_i] + c(tau) a sum_j (dN/de_j)(de_j/dx_i),
    dV/dtau = [exact: a N] + c(tau) a (dN/de_0) / time_scale,

with ``c = tau`` for ``exact`` and ``1`` otherwise; for ``tube``, with ``s = softplus(N)`` and
``s' = sigmoid(N)``, ``dV/dx_i = dl/dx_i - tau a s' sum_j (dN/de_j)(de_j/dx_i)`` and
``dV/dtau = -a s - tau a s' (dN/de_0) / time_scale``. Under ``torch.no_grad`` no graph is built (the
hot path of verification rollouts); under autograd the result is differentiable (training).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import safetensors.torch
import torch

from hj_envs.system import ControlAffineSystem
from hj_envs.value import ValueFunction, as_tau
from training.networks import Siren

__all__ = ["PARAMETERIZATIONS", "TERMINAL_BUILT_IN", "InputEncoding", "NeuralValueFunction",
           "random_value_function", "weights_bytes"]

PARAMETERIZATIONS = ("vanilla", "residual", "exact", "tube")
#: the forms with ``V(x, 0) = l(x)`` built in (no boundary loss, no pretraining)
TERMINAL_BUILT_IN = ("exact", "tube")


@dataclass(frozen=True)
class InputEncoding:
    """How ``(x, tau)`` becomes network features (module docstring).

    Attributes:
        time_mean, time_scale: ``e_0 = (tau - time_mean) / time_scale``.
        kinds: per state dimension, ``"affine"`` or ``"periodic"``.
        means, scales: per dimension (used by ``affine`` dims).
        periods: per dimension (used by ``periodic`` dims).
        wrap: per dimension, wrap into the system's domain before an affine map.
        target_scale: if > 0, a last feature ``l(x) / target_scale`` (the target function as an
            input: lets the network follow the kinks of ``l``, e.g. cancel the apex of a cone).
    """

    time_mean: float
    time_scale: float
    kinds: tuple[str, ...]
    means: tuple[float, ...]
    scales: tuple[float, ...]
    periods: tuple[float, ...]
    wrap: tuple[bool, ...]
    target_scale: float = 0.0

    def __post_init__(self) -> None:
        n = len(self.kinds)
        if any(len(t) != n for t in (self.means, self.scales, self.periods, self.wrap)):
            raise ValueError("InputEncoding: kinds, means, scales, periods, wrap need equal lengths")
        if any(k not in ("affine", "periodic") for k in self.kinds):
            raise ValueError(f"InputEncoding: kinds must be 'affine' or 'periodic', got {self.kinds}")
        if self.time_scale == 0 or any(s == 0 for s in self.scales):
            raise ValueError("InputEncoding: scales must be non-zero")
        if any(k == "periodic" and not p > 0 for k, p in zip(self.kinds, self.periods)):
            raise ValueError("InputEncoding: periodic dimensions need a period > 0")
        if not (self.target_scale >= 0 and math.isfinite(self.target_scale)):
            raise ValueError("InputEncoding: target_scale must be finite and >= 0")

    @property
    def state_dim(self) -> int:
        return len(self.kinds)

    @property
    def in_features(self) -> int:
        return 1 + sum(2 if k == "periodic" else 1 for k in self.kinds) + (self.target_scale > 0)

    @classmethod
    def for_system(cls, system: ControlAffineSystem, periodic_embedding: bool = True,
                   target_feature: bool = False) -> InputEncoding:
        """Domain -> ``[-1, 1]``, ``tau in [0, T] -> [-1, 1]``, periodic dims as ``(sin, cos)``;
        with ``target_feature``, ``l(x)`` scaled by its largest magnitude over 4096 fixed states."""
        scale = 0.0
        if target_feature:
            xs = system.sample_domain(4096, torch.Generator().manual_seed(0), dtype=torch.float64)
            scale = float(system.target(xs).abs().max())
            if not (math.isfinite(scale) and scale > 0):
                raise ValueError(f"{system.name}: cannot scale the target feature (max |l| = "
                                 f"{scale})")
        lo, hi = system.domain_low, system.domain_high
        per = set(system.periodic_dims) if periodic_embedding else set()
        n = system.state_dim
        return cls(
            time_mean=system.horizon / 2, time_scale=system.horizon / 2,
            kinds=tuple("periodic" if i in per else "affine" for i in range(n)),
            means=tuple((lo[i] + hi[i]) / 2 for i in range(n)),
            scales=tuple((hi[i] - lo[i]) / 2 for i in range(n)),
            periods=tuple(hi[i] - lo[i] for i in range(n)),
            wrap=tuple(i in system.periodic_dims and i not in per for i in range(n)),
            target_scale=scale,
        )

    def to_dict(self) -> dict:
        return {"time_mean": self.time_mean, "time_scale": self.time_scale,
                "kinds": list(self.kinds), "means": list(self.means), "scales": list(self.scales),
                "periods": list(self.periods), "wrap": list(self.wrap),
                "target_scale": self.target_scale}

    @classmethod
    def from_dict(cls, d: dict) -> InputEncoding:
        try:
            return cls(float(d["time_mean"]), float(d["time_scale"]), tuple(d["kinds"]),
                       tuple(map(float, d["means"])), tuple(map(float, d["scales"])),
                       tuple(map(float, d["periods"])), tuple(map(bool, d["wrap"])),
                       float(d.get("target_scale", 0.0)))
        except (KeyError, TypeError) as e:
            raise ValueError(f"InputEncoding: malformed encoding metadata ({e})") from None


def weights_bytes(net: Siren) -> bytes:
    """The safetensors serialisation of ``net``'s weights (what files store and sha256 hashes)."""
    sd = {k: v.detach().to("cpu").contiguous() for k, v in net.state_dict().items()}
    return safetensors.torch.save(sd)


class NeuralValueFunction(ValueFunction):
    """``V(x, tau)`` from a scalar SIREN (module docstring).

    Args:
        system: the system ``V`` belongs to (supplies ``l(x)`` and the domain).
        net: a :class:`Siren` with ``in_features == encoding.in_features`` and one output.
        parameterization: ``"vanilla" | "residual" | "exact" | "tube"``.
        encoding: input encoding; default :meth:`InputEncoding.for_system`.
        output_scale: ``a``; output_offset: ``b`` (``vanilla`` only).
        metadata: free-form dict kept with the model (training config, provenance).
    """

    kind = "siren"

    def __init__(
        self,
        system: ControlAffineSystem,
        net: Siren,
        parameterization: str = "exact",
        encoding: InputEncoding | None = None,
        output_scale: float = 1.0,
        output_offset: float = 0.0,
        metadata: dict | None = None,
    ):
        if parameterization not in PARAMETERIZATIONS:
            raise ValueError(f"unknown parameterization {parameterization!r}; "
                             f"known: {list(PARAMETERIZATIONS)}")
        if not isinstance(net, Siren):
            raise TypeError(f"net must be a training.networks.Siren, got {type(net).__name__}")
        encoding = encoding or InputEncoding.for_system(system)
        if encoding.state_dim != system.state_dim:
            raise ValueError(f"encoding has {encoding.state_dim} state dims, system "
                             f"{system.name} has {system.state_dim}")
        if net.in_features != encoding.in_features or net.out_features != 1:
            raise ValueError(f"net maps {net.in_features} -> {net.out_features}; the encoding needs "
                             f"{encoding.in_features} -> 1")
        if parameterization != "vanilla" and output_offset != 0.0:
            raise ValueError("output_offset is only used by the vanilla parameterization")
        self.system, self.net, self.parameterization = system, net, parameterization
        self.encoding = encoding
        self.output_scale, self.output_offset = float(output_scale), float(output_offset)
        self.metadata = dict(metadata or {})
        self._prepare_encoding()

    # ------------------------------------------------------------------ plumbing
    def _prepare_encoding(self) -> None:
        enc, sysm = self.encoding, self.system
        feat = 1
        self._cols: list[tuple] = []  # per state dim: (kind, feature index, mean, scale|freq)
        for i, kind in enumerate(enc.kinds):
            if kind == "affine":
                self._cols.append(("affine", feat, enc.means[i], enc.scales[i], enc.wrap[i]))
                feat += 1
            else:
                self._cols.append(("periodic", feat, 0.0, 2 * math.pi / enc.periods[i], False))
                feat += 2
        self._lo, self._hi = sysm.domain_low, sysm.domain_high

    @property
    def device(self) -> torch.device:
        return self.net.out.weight.device

    @property
    def dtype(self) -> torch.dtype:
        return self.net.out.weight.dtype

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
           ) -> NeuralValueFunction:
        """Move the network (in place) and return ``self``."""
        self.net.to(device=device, dtype=dtype)
        return self

    def parameters(self):
        return self.net.parameters()

    def _inputs(self, x: torch.Tensor, tau: float | torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self._check_x(x)
        t = as_tau(tau, x)
        x = x.to(device=self.device, dtype=self.dtype)
        t = t.to(device=self.device, dtype=self.dtype)
        return x, t

    def features(self, x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """Network input ``e: [B, d_in]`` for ``x: [B, n]`` and ``tau: [B]`` (same device/dtype)."""
        enc = self.encoding
        cols = [(tau - enc.time_mean) / enc.time_scale]
        for i, (kind, _, mean, s, wrap) in enumerate(self._cols):
            xi = x[:, i]
            if kind == "affine":
                if wrap:
                    lo, hi = self._lo[i], self._hi[i]
                    xi = torch.remainder(xi - lo, hi - lo) + lo
                cols.append((xi - mean) / s)
            else:
                cols.append(torch.sin(s * xi))
                cols.append(torch.cos(s * xi))
        if enc.target_scale > 0:
            cols.append(self.system.target(x) / enc.target_scale)
        return torch.stack(cols, dim=-1)

    def _output(self, n: torch.Tensor, x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        a = self.output_scale
        if self.parameterization == "vanilla":
            return a * n + self.output_offset
        lx = self.system.target(x)
        if self.parameterization == "tube":
            return lx - tau * a * torch.nn.functional.softplus(n)
        return lx + (tau * a * n if self.parameterization == "exact" else a * n)

    # ------------------------------------------------------------------ public API
    # value(x, tau, grad=None) is ValueFunction.value: tensors or NumPy, one state or a batch, no
    # autograd graph unless asked (hj_envs.value); it calls _value on a tensor [B, n].
    def _value(self, x: torch.Tensor, tau: float | torch.Tensor) -> torch.Tensor:
        """``V(x, tau)``: ``[B, n], float | [B] -> [B]`` (on ``x``'s device and dtype), in the
        current grad mode (under autograd differentiable in ``x``, ``tau`` and the weights)."""
        xd, t = self._inputs(x, tau)
        n = self.net(self.features(xd, t)).squeeze(-1)
        return self._output(n, xd, t).to(device=x.device, dtype=x.dtype)

    def value_gradient_dtau(
        self, x: torch.Tensor, tau: float | torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(V [B], dV/dx [B, n], dV/dtau [B])`` from one pass (module docstring for the math).

        Differentiable w.r.t. the network parameters when autograd is on.
        """
        xd, t = self._inputs(x, tau)
        e = self.features(xd, t)
        nval, ge = self.net.forward_with_input_gradient(e)
        a = self.output_scale
        cols = []
        for i, (kind, f, _, s, _) in enumerate(self._cols):
            if kind == "affine":
                cols.append(ge[:, f] / s)
            else:
                xi = xd[:, i]
                cols.append(s * (ge[:, f] * torch.cos(s * xi) - ge[:, f + 1] * torch.sin(s * xi)))
        gn_x = torch.stack(cols, dim=-1)
        gn_t = ge[:, 0] / self.encoding.time_scale
        need_l = self.parameterization != "vanilla" or self.encoding.target_scale > 0
        if need_l:
            lx, gl = self.system.target_and_gradient(xd)
            if self.encoding.target_scale > 0:
                gn_x = gn_x + (ge[:, -1] / self.encoding.target_scale).unsqueeze(-1) * gl
        if self.parameterization == "vanilla":
            v, gx, gt = a * nval + self.output_offset, a * gn_x, a * gn_t
        else:
            if self.parameterization == "residual":
                v, gx, gt = lx + a * nval, gl + a * gn_x, a * gn_t
            elif self.parameterization == "tube":
                sp = torch.nn.functional.softplus(nval)
                sg = torch.sigmoid(nval)
                v = lx - t * a * sp
                gx = gl - (t * a * sg).unsqueeze(-1) * gn_x
                gt = -a * sp - t * a * sg * gn_t
            else:
                ta = (t * a).unsqueeze(-1)
                v = lx + t * a * nval
                gx = gl + ta * gn_x
                gt = a * nval + t * a * gn_t
        out = dict(device=x.device, dtype=x.dtype)
        return v.to(**out), gx.to(**out), gt.to(**out)

    def central_difference_gradient(self, x: torch.Tensor, tau: torch.Tensor, h: float
                                    ) -> torch.Tensor:
        """``dV/dx`` by central differences, step ``h * half-width`` per dimension: ``[B, n]``.

        Equals the gradient up to ``O(h^2)`` where ``V`` is smooth; at the apex of a kink it gives
        the average slope (0 at the tip of a cone), i.e. approximately the minimal-norm element of
        the subdifferential, which is what the viscosity condition tests there. Differentiable
        under autograd (the kink term of the training loss).
        """
        cols = []
        for i in range(x.shape[1]):
            step = h * (self._hi[i] - self._lo[i]) / 2
            e = torch.zeros_like(x)
            e[:, i] = step
            cols.append((self._value(x + e, tau) - self._value(x - e, tau)) / (2 * step))
        return torch.stack(cols, dim=-1)

    def value_and_gradient(
        self, x: torch.Tensor, tau: float | torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(V [B], dV/dx [B, n])`` in one pass, no autograd graph under ``torch.no_grad``."""
        v, gx, _ = self.value_gradient_dtau(x, tau)
        return v, gx

    def gradient(self, x: torch.Tensor, tau: float | torch.Tensor) -> torch.Tensor:
        return self.value_and_gradient(x, tau)[1]

    def weights_bytes(self) -> bytes:
        return weights_bytes(self.net)

    def fingerprint(self) -> dict:
        """``{"kind": "siren", "sha256": sha256 of the safetensors weights}``."""
        return {"kind": self.kind, "sha256": hashlib.sha256(self.weights_bytes()).hexdigest()}

    def model_spec(self) -> dict:
        """Everything but the weights that rebuilds this model (stored in the JSON metadata)."""
        return {"network": {"kind": "siren", **self.net.config()},
                "parameterization": self.parameterization,
                "encoding": self.encoding.to_dict(),
                "output_scale": self.output_scale, "output_offset": self.output_offset}

    def __repr__(self) -> str:
        c = self.net.config()
        return (f"NeuralValueFunction({self.system.name}/{self.system.mode}, "
                f"{c['hidden_layers']}x{c['hidden_features']} SIREN, {self.parameterization})")


def random_value_function(
    system: ControlAffineSystem,
    width: int = 512,
    depth: int = 3,
    seed: int = 0,
    parameterization: str = "exact",
    omega_0: float = 30.0,
    output_scale: float = 1.0,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> NeuralValueFunction:
    """An untrained (SIREN-initialised, seeded) :class:`NeuralValueFunction` for ``system``.

    ``depth`` is DeepReach's number of hidden layers: the network has ``depth`` ``width x width``
    sine layers after the first one (``depth = 3``, ``width = 512`` is the paper's "3 x 512",
    the same layout as the published reference networks).
    """
    if depth < 0:
        raise ValueError(f"depth must be >= 0, got {depth}")
    enc = InputEncoding.for_system(system)
    gen = torch.Generator().manual_seed(int(seed))
    net = Siren(enc.in_features, width, depth, 1, omega_0, omega_0, generator=gen)
    net.to(device=device, dtype=dtype)
    return NeuralValueFunction(system, net, parameterization, enc, output_scale=output_scale)

