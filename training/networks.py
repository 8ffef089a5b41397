"""SIREN: a multilayer perceptron with sine activations (Sitzmann et al., NeurIPS 2020).

Layer ``k`` of ``L = hidden_layers + 1`` sine layers computes ``h_k = sin(omega_k * (W_k h_{k-1} + b_k))``
(``omega_1 = first_omega_0``, the others ``omega_0``); a last affine layer maps ``h_L`` to the
output. Initialisation (the SIREN scheme): first layer ``W ~ U(-1/d_in, 1/d_in)``, every later
layer ``W ~ U(-sqrt(6/d)/omega_0, sqrt(6/d)/omega_0)`` with ``d`` its fan-in; biases as PyTorch's
default ``U(-1/sqrt(d), 1/sqrt(d))``.

Besides the plain forward pass, :meth:`Siren.forward_with_input_gradient` returns the output and its
gradient with respect to the input from one forward sweep (storing ``omega cos(omega z)`` per layer)
and the analytic backward chain

    dy/dh_0 = W_1^T D_1 W_2^T D_2 ... W_L^T D_L w_out,    D_k = diag(omega_k cos(omega_k z_k)),

which needs no autograd graph under ``torch.no_grad`` and stays differentiable under autograd
(training uses it with the graph on, which is cheaper than double backward).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from training.ordered import linear

__all__ = ["Siren"]


class Siren(nn.Module):
    """SIREN MLP ``R^{in_features} -> R^{out_features}``.

    Args:
        in_features: input width ``d_in``.
        hidden_features: width ``H`` of every sine layer.
        hidden_layers: number of ``H x H`` sine layers after the first ``d_in x H`` one (so the
            network has ``hidden_layers + 1`` sine layers and ``hidden_layers + 2`` affine maps).
        out_features: output width.
        omega_0: frequency of the hidden sine layers.
        first_omega_0: frequency of the first sine layer.
        generator: optional ``torch.Generator`` for the initialisation (seeded init).
    """

    def __init__(
        self,
        in_features: int,
        hidden_features: int,
        hidden_layers: int,
        out_features: int = 1,
        omega_0: float = 30.0,
        first_omega_0: float = 30.0,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        for label, v in (("in_features", in_features), ("hidden_features", hidden_features),
                         ("out_features", out_features)):
            if int(v) != v or v < 1:
                raise ValueError(f"Siren: {label} must be a positive integer, got {v!r}")
        if int(hidden_layers) != hidden_layers or hidden_layers < 0:
            raise ValueError(f"Siren: hidden_layers must be an integer >= 0, got {hidden_layers!r}")
        if not (omega_0 > 0 and first_omega_0 > 0):
            raise ValueError("Siren: omega_0 and first_omega_0 must be > 0")
        self.in_features, self.hidden_features = int(in_features), int(hidden_features)
        self.hidden_layers, self.out_features = int(hidden_layers), int(out_features)
        self.omega_0, self.first_omega_0 = float(omega_0), float(first_omega_0)
        widths = [self.in_features] + [self.hidden_features] * (self.hidden_layers + 1)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))
        self.out = nn.Linear(self.hidden_features, self.out_features)
        self.omegas = [self.first_omega_0] + [self.omega_0] * self.hidden_layers
        self.reset_parameters(generator)

    def config(self) -> dict:
        """Constructor arguments (JSON-serialisable)."""
        return {"in_features": self.in_features, "hidden_features": self.hidden_features,
                "hidden_layers": self.hidden_layers, "out_features": self.out_features,
                "omega_0": self.omega_0, "first_omega_0": self.first_omega_0}

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """The SIREN initialisation (see the module docstring)."""
        for k, lin in enumerate([*self.layers, self.out]):
            fan_in = lin.in_features
            bound = 1.0 / fan_in if k == 0 else math.sqrt(6.0 / fan_in) / self.omega_0
            lin.weight.uniform_(-bound, bound, generator=generator)
            lin.bias.uniform_(-1.0 / math.sqrt(fan_in), 1.0 / math.sqrt(fan_in), generator=generator)

    def forward(self, e: torch.Tensor) -> torch.Tensor:
        """``[B, d_in] -> [B, out_features]``."""
        h = e
        if not torch.is_grad_enabled():
            for ws, b in self._scaled_weights():
                h = torch.addmm(b, h, ws.t()).sin_()
            return self.out(h)
        for lin, w in zip(self.layers, self.omegas):
            h = torch.sin(w * linear(h, lin))
        return linear(h, self.out)

    def forward_with_input_gradient(self, e: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Output and input gradient of a scalar-output SIREN: ``[B, d_in] -> ([B], [B, d_in])``.

        One forward sweep keeps ``D_k = omega_k cos(omega_k z_k)`` (``[B, H]`` per layer), then the
        backward chain of the module docstring runs as ``L`` matrix products. Under
        ``torch.no_grad`` no graph is built; under autograd the result is differentiable.
        """
        if self.out_features != 1:
            raise ValueError("Siren.forward_with_input_gradient needs out_features == 1")
        if not torch.is_grad_enabled():
            return self._value_and_input_gradient_inplace(e)
        h = e
        derivs: list[torch.Tensor] = []
        for lin, w in zip(self.layers, self.omegas):
            z = w * linear(h, lin)
            h = torch.sin(z)
            derivs.append(w * torch.cos(z))
        y = linear(h, self.out).squeeze(-1)
        g = derivs[-1] * self.out.weight[0]  # [B, H]
        for k in range(len(self.layers) - 1, 0, -1):
            g = (g @ self.layers[k].weight) * derivs[k - 1]
        g = g @ self.layers[0].weight  # [B, d_in]
        return y, g

    def _scaled_weights(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """``(omega_k W_k, omega_k b_k)`` per sine layer, cached until a parameter changes.

        The cache key holds each parameter's storage, version counter (bumped by every in-place
        update, e.g. an optimiser step), dtype and device, so a stale copy is never used.
        """
        key = tuple((p.data_ptr(), p._version, p.dtype, p.device)
                    for lin in self.layers for p in (lin.weight, lin.bias))
        cached = getattr(self, "_scaled_cache", None)
        if cached is None or cached[0] != key:
            scaled = [(lin.weight * w, lin.bias * w)
                      for lin, w in zip(self.layers, self.omegas)]
            self._scaled_cache = cached = (key, scaled)
        return cached[1]

    def _value_and_input_gradient_inplace(self, e: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """No-grad twin of :meth:`forward_with_input_gradient` with fused/in-place kernels.

        With ``W'_k = omega_k W_k`` and ``b'_k = omega_k b_k`` (cached) the layer is
        ``h_k = sin(z'_k)``, ``z'_k = W'_k h_{k-1} + b'_k``, and the chain becomes
        ``dy/dh_0 = W'_1^T C_1 ... W'_L^T C_L w_out`` with ``C_k = diag(cos z'_k)``: no scaling
        passes. Each layer's pre-activation buffer is reused for ``sin`` and its ``cos`` buffer
        for the backward chain.
        """
        h = e
        derivs: list[torch.Tensor] = []
        scaled = self._scaled_weights()
        for ws, b in scaled:
            z = torch.addmm(b, h, ws.t())
            derivs.append(torch.cos(z))
            h = z.sin_()
        y = torch.addmm(self.out.bias, h, self.out.weight.t()).squeeze(-1)
        g = derivs[-1].mul_(self.out.weight[0])
        for k in range(len(self.layers) - 1, 0, -1):
            g = torch.mm(g, scaled[k][0]).mul_(derivs[k - 1])
        return y, torch.mm(g, scaled[0][0])
