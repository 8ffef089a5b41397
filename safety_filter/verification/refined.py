"""The refined (binned) error correction of Lin & Bansal, Sec. IV-B (end).

A uniform correction shifts the whole learned level set by one ``delta_hat``, so a region with large
errors shrinks the recovered set everywhere. The refined correction verifies regions separately:

1. ``n_train`` states ``x`` uniform on the domain are rolled out in full (no shortcuts) to get their
   costs ``J(x) = min_k l(x_k)``;
2. a small MLP ``p(x)`` is fit (mean squared error on the standardised target; inputs are the state
   scaled to ``[-1, 1]`` with ``(sin, cos)`` for periodic dimensions) to either
   ``target="cost"``: ``J(x)`` itself, the paper's choice (how close to failure a state is), or
   ``target="error"``: ``s (V(x, T) - J(x))`` with ``s = +1`` avoid / ``-1`` reach, how optimistic
   the learned value is at ``x`` (since ``J <= V`` holds for the true value, a large positive
   error marks where the network claims more safety than the policy delivers). Bins of the error
   separate "low value but safe" from "high value but failing" states, which bins of ``J`` (closely
   aligned with ``V`` itself) do not; the default is ``"error"``;
3. its output is split into ``bins`` bins at the quantiles of ``p`` over the training states, so
   each bin ``X_b = {x : e_b <= p(x) < e_{b+1}}`` holds about ``1 / bins`` of the domain;
4. Algorithm 1 runs independently in each bin (``X = X_b``), giving ``delta_b``;
5. the refined recovered set is ``union_b {x in X_b : V(x, T) > delta_b}`` (reach: ``<``), over
   the bins whose run converged; a bin that did not converge contributes nothing.

Guarantee: each converged bin's recovered part fails on at most ``epsilon`` of its volume with
probability ``>= 1 - beta``; by a union bound over the bins, with probability ``>= 1 - bins * beta``
the failure fraction of the union, a volume-weighted average of the bins', is at most ``epsilon``.
The result reports the recovered volume (as a fraction of the domain, from fresh samples) against the
uniform correction's.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from hj_envs.cpu import with_threads
from safety_filter.verification.result import VerificationResult
from safety_filter.verification.rollout import RolloutConfig, rollout
from safety_filter.verification.sampling import _values, check_value_function, derive_seed, level_mask
from safety_filter.verification.verify import verify

__all__ = ["BinRegion", "FailurePredictor", "RefinedResult", "refined_verify"]


class FailurePredictor(nn.Module):
    """MLP ``p(x)``: ``[B, n] -> [B]``, the predicted (standardised) cost or value error."""

    def __init__(self, low, high, periodic_dims, hidden: int = 64, layers: int = 2):
        super().__init__()
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))
        self.periodic = tuple(int(i) for i in periodic_dims)
        n = self.low.numel()
        in_f = n + len(self.periodic)  # periodic dims -> (sin, cos)
        mods: list[nn.Module] = []
        width = in_f
        for _ in range(layers):
            mods += [nn.Linear(width, hidden), nn.Tanh()]
            width = hidden
        mods.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*mods)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        lo, hi = self.low.to(x), self.high.to(x)
        z = 2 * (x - lo) / (hi - lo) - 1
        cols = []
        for i in range(x.shape[-1]):
            if i in self.periodic:
                ang = math.pi * z[:, i]
                cols += [torch.sin(ang), torch.cos(ang)]
            else:
                cols.append(z[:, i])
        return torch.stack(cols, dim=-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(self.features(x).to(self.low.dtype)).squeeze(-1)


class BinRegion:
    """``x -> [B] bool``: ``x`` falls in bin ``b`` of the predictor's output (picklable)."""

    def __init__(self, predictor: FailurePredictor, edges: torch.Tensor, b: int):
        self.predictor, self.edges, self.b = predictor, edges, int(b)

    def bin_of(self, x: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            p = self.predictor(x.to(torch.float32).cpu())
        return torch.bucketize(p, self.edges).to(x.device)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return self.bin_of(x) == self.b


@dataclass
class RefinedResult:
    """Per-bin corrections and the recovered volume against the uniform correction."""

    edges: list[float]
    bins: list[VerificationResult]
    uniform: VerificationResult
    uniform_fraction: float
    refined_fraction: float
    bin_fractions: list[float]
    volume_samples: int
    train: dict
    predictor: FailurePredictor = field(repr=False)

    @property
    def deltas(self) -> list[float]:
        return [r.delta for r in self.bins]

    @property
    def volume_gain(self) -> float:
        """Refined recovered volume / uniform recovered volume - 1 (inf if uniform is empty)."""
        if self.uniform_fraction == 0:
            return math.inf if self.refined_fraction > 0 else 0.0
        return self.refined_fraction / self.uniform_fraction - 1.0

    @property
    def guarantee(self) -> str:
        ok = sum(r.certified for r in self.bins)
        eps, beta = self.uniform.epsilon, self.uniform.beta
        return (f"{ok} of {len(self.bins)} bins converged; with probability at least 1 - "
                f"{len(self.bins)} x {beta:g}, at most a fraction {eps:g} of the refined recovered "
                f"set (union of the converged bins' super-delta_b sets) fails under the policy.")

    def bin_region(self, b: int = 0) -> BinRegion:
        """The :class:`BinRegion` of bin ``b`` (its ``bin_of`` gives every state's bin)."""
        return BinRegion(self.predictor, torch.tensor(self.edges), b)

    def recovered_mask(self, vf, x: torch.Tensor) -> torch.Tensor:
        """``[B, n] -> [B]`` bool membership of the refined recovered set."""
        b = self.bin_region().bin_of(x)
        v = _values(vf, x, vf.system.horizon)
        out = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
        for j, r in enumerate(self.bins):
            if r.certified:
                out |= (b == j) & level_mask(v, r.delta, r.mode)
        return out

    def to_dict(self) -> dict:
        from safety_filter.verification.result import result_to_dict  # noqa: PLC0415

        sd = self.predictor.state_dict()
        h = hashlib.sha256()
        for k in sorted(sd):
            h.update(k.encode())
            h.update(sd[k].detach().cpu().contiguous().numpy().tobytes())
        return {"edges": self.edges, "deltas": self.deltas,
                "bins": [result_to_dict(r) for r in self.bins],
                "uniform": result_to_dict(self.uniform),
                "uniform_fraction": self.uniform_fraction,
                "refined_fraction": self.refined_fraction, "volume_gain": self.volume_gain,
                "bin_fractions": self.bin_fractions, "volume_samples": self.volume_samples,
                "train": self.train, "predictor_sha256": h.hexdigest(),
                "guarantee": self.guarantee}


def _fit_predictor(x: torch.Tensor, cost: torch.Tensor, system, seed: int, hidden: int,
                   layers: int, epochs: int, lr: float) -> tuple[FailurePredictor, dict]:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = FailurePredictor(system.domain_low, system.domain_high, system.periodic_dims,
                                 hidden, layers)
    xs = x.to(torch.float32).cpu()
    y = cost.to(torch.float32).cpu()
    mu, sd = y.mean(), y.std().clamp_min(1e-8)
    target = (y - mu) / sd
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs)
    loss = torch.tensor(math.nan)
    # a tiny model: one thread is faster than a contended pool (restored afterwards)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.enable_grad():
            for _ in range(epochs):
                opt.zero_grad()
                loss = ((model(xs) - target) ** 2).mean()
                loss.backward()
                opt.step()
                sched.step()
    finally:
        torch.set_num_threads(threads)
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model, {"final_mse_standardised": float(loss.detach()), "cost_mean": float(mu),
                   "cost_std": float(sd)}


@with_threads
def refined_verify(vf, epsilon: float = 1e-3, beta: float = 1e-16, seed: int = 0, *,
                   bins: int = 10, n_train: int = 20_000, hidden: int = 64, layers: int = 2,
                   epochs: int = 400, lr: float = 1e-2, target: str = "error",
                   uniform: VerificationResult | None = None,
                   volume_samples: int = 200_000, rollout_config: RolloutConfig | None = None,
                   device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32,
                   progress: bool = True, threads: int | None = None,
                   **verify_kwargs) -> RefinedResult:
    """Refined correction (see the module docstring); ``verify_kwargs`` go to every
    :func:`~safety_filter.verification.verify.verify` call (e.g. ``n_samples``, ``exact_n``, ``executor``).
    ``threads``: torch CPU threads of the whole run, chosen once as the CLI does (``None`` or ``0``:
    the cores idle now; :func:`hj_envs.cpu.use_threads`)."""
    check_value_function(vf)
    if isinstance(bins, bool) or int(bins) < 1:
        raise ValueError(f"bins must be an integer >= 1, got {bins!r}")
    if target not in ("cost", "error"):
        raise ValueError(f"target must be 'cost' or 'error', got {target!r}")
    if int(n_train) < 10 * int(bins):
        raise ValueError(f"n_train={n_train} is too small for {bins} bins (need >= 10 per bin)")
    config = rollout_config or RolloutConfig()
    system = vf.system
    gen = torch.Generator(device=device)
    gen.manual_seed(derive_seed(seed, 3_000_000))
    x = system.sample_domain(int(n_train), generator=gen, dtype=dtype, device=device)
    res = rollout(vf, x, config, full=True)
    y = res.cost
    if target == "error":
        y = system.sign * (_values(vf, x, system.horizon) - res.cost)
    predictor, train = _fit_predictor(x, y, system, derive_seed(seed, 3_000_001) % 2**31,
                                      hidden, layers, epochs, lr)
    train["target"] = target
    with torch.no_grad():
        p = predictor(x.to(torch.float32).cpu())
    qs = torch.linspace(0, 1, int(bins) + 1)[1:-1]
    edges = torch.quantile(p, qs) if bins > 1 else torch.zeros(0)
    train.update({"n_train": int(n_train), "train_failure_fraction": float(res.failed.float().mean())})
    common = {"rollout_config": config, "device": device, "dtype": dtype, "progress": progress}
    common.update(verify_kwargs)
    if uniform is None:
        uniform = verify(vf, epsilon, beta, seed, **common)
    results = []
    for b in range(int(bins)):
        region = BinRegion(predictor, edges, b)
        results.append(verify(vf, epsilon, beta, derive_seed(seed, 3_000_100 + b), region=region,
                              **common))
    gen.manual_seed(derive_seed(seed, 3_000_002))
    xv = system.sample_domain(int(volume_samples), generator=gen, dtype=dtype, device=device)
    vv = _values(vf, xv, system.horizon)
    bv = BinRegion(predictor, edges, 0).bin_of(xv)
    uni = level_mask(vv, uniform.delta, system.mode) if uniform.certified \
        else torch.zeros_like(vv, dtype=torch.bool)
    ref = torch.zeros_like(uni)
    for b, r in enumerate(results):
        if r.certified:
            ref |= (bv == b) & level_mask(vv, r.delta, system.mode)
    nv = max(int(volume_samples), 1)
    bin_fracs = [float(np.mean((bv == b).cpu().numpy())) for b in range(int(bins))]
    return RefinedResult(edges=[float(e) for e in edges], bins=results, uniform=uniform,
                         uniform_fraction=int(uni.sum()) / nv, refined_fraction=int(ref.sum()) / nv,
                         bin_fractions=bin_fracs, volume_samples=int(volume_samples), train=train,
                         predictor=predictor)
