"""Reductions whose result does not depend on the number of CPU threads.

torch splits a reduction of more than its grain size (32,768 elements) between threads, and the
partial sums then depend on how many there are. Training sums over the batch in three places (the
loss mean, the adaptive balance, and every bias gradient); these helpers sum in fixed blocks of
4,096 rows instead (one thread per block), then the block sums. Together with MKL's reproducible
gemm (:func:`hj_envs.cpu.reproducible_matmul`) a training run gives the same bits with any thread
count, which is what lets a run resume with another ``--threads``.
"""

from __future__ import annotations

import torch

__all__ = ["linear", "ordered_mean", "ordered_sum_rows"]

#: above this many elements torch splits a reduction between threads (its grain size)
PARALLEL_REDUCTION = 32768
BLOCK = 4096


def ordered_sum_rows(v: torch.Tensor) -> torch.Tensor:
    """``v.sum(0)`` for ``v`` of shape ``[B, ...]``, in a thread-count-independent order."""
    if v.numel() <= PARALLEL_REDUCTION:
        return v.sum(0)
    pad = (-v.shape[0]) % BLOCK
    if pad:
        v = torch.cat([v, v.new_zeros((pad, *v.shape[1:]))])
    return v.view(-1, BLOCK, *v.shape[1:]).sum(1).sum(0)


def ordered_mean(v: torch.Tensor) -> torch.Tensor:
    """``v.mean()`` over all elements, in a thread-count-independent order: ``[...] -> []``."""
    flat = v.reshape(-1)
    n = flat.numel()
    if n <= PARALLEL_REDUCTION:
        return flat.mean()
    return ordered_sum_rows(flat) / n


class _Linear(torch.autograd.Function):
    """``F.linear`` (same forward bits) whose bias gradient is :func:`ordered_sum_rows`; the
    backward is made of differentiable ops, so double backward works too."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        return torch.nn.functional.linear(x, weight, bias)

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        x, weight = ctx.saved_tensors
        gx = g @ weight if ctx.needs_input_grad[0] else None
        gw = g.t() @ x if ctx.needs_input_grad[1] else None
        gb = ordered_sum_rows(g) if ctx.needs_input_grad[2] else None
        return gx, gw, gb


def linear(x: torch.Tensor, layer: torch.nn.Linear) -> torch.Tensor:
    """``layer(x)`` for ``x`` of shape ``[B, in]`` with a thread-count-independent backward."""
    return _Linear.apply(x, layer.weight, layer.bias)
