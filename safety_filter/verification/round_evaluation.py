"""The verification side of refinement: trajectory costs-to-go and the scenario evaluator.

:func:`training.retraining.refine` improves a value function from what an *evaluator* reports about
it each round; :func:`scenario_evaluator` builds the one this package uses:

1. :func:`~safety_filter.verification.verify.verify` at a reduced setting (``epsilon``, ``beta``; the final
   certificate is issued separately, at the requested setting) gives the level ``delta``;
2. ``volume_samples`` uniform states of the domain give the learned volume
   ``|{V(x, T) > 0}| / |X|`` and the certified volume ``|{V(x, T) > delta}| / |X|`` (reach: ``<``);
3. ``probes`` states (half uniform on the domain, half uniform on the learned set) are rolled out
   under the value-induced policy with :func:`trajectory_costs`, which records every
   ``record_every``-th state ``x_k`` at ``tau_k = T - k dt`` with its cost-to-go
   ``J_k = min_{j >= k} l(x_j)``: the rollout supervision rows; the probes whose rollouts fail
   inside the learned set are the failing states, those with ``V(x, T)`` between ``delta`` and the
   learned level the band states.

Everything is seeded by ``(seed, round)``.
"""

from __future__ import annotations

import math
import time

import torch

from hj_envs.cpu import with_threads
from safety_filter.verification.rollout import DomainBox, RolloutConfig, _policy_step, rollout
from safety_filter.verification.sampling import (
    EmptyLevelSetError,
    _values,
    derive_seed,
    level_mask,
    sample_level_set,
    set_mask,
)

__all__ = ["TrajectoryCosts", "scenario_evaluator", "trajectory_costs"]


class TrajectoryCosts:
    """Recorded rollout rows: ``x [R, n]``, ``tau [R]``, ``cost [R]`` (cost-to-go), plus the
    per-start outcome ``failed [B]`` and total cost ``J0 [B]`` of the ``B`` starts."""

    def __init__(self, x, tau, cost, failed, J0):
        self.x, self.tau, self.cost, self.failed, self.J0 = x, tau, cost, failed, J0


def trajectory_costs(vf, x0: torch.Tensor, config: RolloutConfig | None = None,
                     record_every: int = 50, batch_size: int = 16384) -> TrajectoryCosts:
    """Roll ``x0 [B, n]`` out under ``vf``'s induced policy from ``tau = T`` (as
    :func:`safety_filter.verification.rollout.rollout` with ``full=True``) and record every
    ``record_every``-th step.

    Returns :class:`TrajectoryCosts`: rows for steps ``k = 0, e, 2e, ... < K`` of every start
    (``R = B * ceil(K / e)``), with ``tau_k = T - k dt`` and ``J_k = min_{j >= k} l(x_j)``; the
    start rows (``k = 0``) come first, in the order of ``x0``. With ``config.domain_exit ==
    "reach-fails"`` a reach trajectory's ``l`` is ``+inf`` once it has left the domain outside the
    target (as in :func:`~safety_filter.verification.rollout.rollout`), and rows recorded after that (cost
    ``+inf``) are dropped. ``failed`` is ``J0 <= 0`` (avoid)
    or ``J0 > 0`` (reach), exactly the verification's flags.
    """
    config = config or RolloutConfig()
    if record_every < 1:
        raise ValueError(f"record_every must be >= 1, got {record_every}")
    system = vf.system
    system._check(x0, "x0")
    T = float(system.horizon)
    K = config.steps(T)
    rec = list(range(0, K, record_every))
    rec_set = set(rec)
    xs, cs, J0s = [], [], []
    box = DomainBox(system, x0) if (config.domain_exit == "reach-fails" and
                                    system.mode == "reach") else None
    with torch.no_grad():
        for chunk in x0.split(int(batch_size)):
            x = chunk
            ls = [system.target(x)]
            kept = [x]
            dead = torch.zeros(x.shape[0], dtype=torch.bool)
            for k in range(K):
                x = _policy_step(vf, system, x, T - k * config.dt, config.dt, config.integrator)
                lk = system.target(x)
                if box is not None:  # left the domain outside the target: l = +inf from there on
                    lk, dead = box.mask_exits(x, lk, dead)
                ls.append(lk)
                if k + 1 in rec_set:
                    kept.append(x)
            L = torch.stack(ls)  # [K + 1, b]
            togo = torch.flip(torch.cummin(torch.flip(L, [0]), 0).values, [0])  # min_{j >= k}
            xs.append(torch.stack(kept))  # [len(rec), b, n]
            cs.append(togo[rec])
            J0s.append(togo[0])
    x_all = torch.cat(xs, 1)  # [len(rec), B, n]
    c_all = torch.cat(cs, 1)
    J0 = torch.cat(J0s)
    B = x0.shape[0]
    tau = torch.tensor([T - k * config.dt for k in rec], dtype=x0.dtype).repeat_interleave(B)
    failed = J0 <= 0 if system.mode == "avoid" else J0 > 0
    x_all, c_all = x_all.reshape(-1, x0.shape[1]), c_all.reshape(-1)
    ok = torch.isfinite(c_all)  # rows after a reach trajectory left the domain carry no cost
    return TrajectoryCosts(x_all[ok], tau[ok], c_all[ok], failed, J0)


def scenario_evaluator(*, epsilon: float = 1e-3, beta: float = 1e-6, method: str = "pilot",
                       probes: int = 20000, record_every: int | None = None,
                       volume_samples: int = 200_000, validate_samples: int = 0,
                       band_probe_share: float = 0.0, band_probe_volume: float = 0.05,
                       probe_level: float = 0.0, seed: int = 0,
                       rollout_config: RolloutConfig | None = None, progress: bool = False,
                       **verify_kwargs):
    """An evaluator ``(vf, round) -> training.retraining.RoundEvaluation`` (module docstring).

    Args:
        epsilon, beta, method: the reduced verification setting of each round.
        probes: states rolled out for supervision (half on the domain, half on the learned set).
        record_every: rollout steps between recorded rows (default: 8 rows per trajectory).
        volume_samples: domain states for the volume estimates.
        validate_samples: if > 0, fresh states uniform on the certified set rolled out to
            report its violation rate (``info["validation"]``: states, failures, rate).
        band_probe_share: share of the probes drawn from the band just inside the verified level
            that holds ``band_probe_volume`` of the certified set (avoid
            ``{delta < V <= q}``), where the largest failing values, which set the next round's
            level, lie; the rest is split between the domain and the learned set as before.
        probe_level: the learned-set half of the probes is drawn from ``{V(x, T) > level}``
            (reach: ``<``) at this level instead of 0: the failures that can set a certificate's
            level, for a model whose failures below it do not matter.
        seed: base seed (round ``r`` verifies with seed ``seed + r`` and samples from
            ``derive_seed(seed, 7, r)``).
        rollout_config: integrator and ``dt`` of both the verification and the probes.
        verify_kwargs: passed to :func:`~safety_filter.verification.verify.verify`.
    """
    from safety_filter.verification.verify import verify
    from training.retraining import RoundEvaluation  # the evaluator's return type

    config = rollout_config or RolloutConfig()

    def evaluate(vf, r: int) -> RoundEvaluation:
        system = vf.system
        mode, T = system.mode, float(system.horizon)
        t0 = time.perf_counter()
        res = verify(vf, epsilon, beta, seed + r, method=method, rollout_config=config,
                     dt_check_samples=0, progress=progress, **verify_kwargs)
        t_verify = time.perf_counter() - t0
        g = torch.Generator().manual_seed(derive_seed(seed, 7, r))
        with torch.no_grad():
            xv = system.sample_domain(volume_samples, g)
            v = _values(vf, xv, T)
        learned = float(level_mask(v, 0.0, mode).float().mean())
        certified = float(level_mask(v, res.delta, mode).float().mean()) if res.certified else 0.0
        n_band = int(round(band_probe_share * probes)) if res.certified else 0
        half = (probes - n_band) // 2
        parts = [system.sample_domain(probes - n_band - half, g)]
        try:
            parts.append(sample_level_set(vf, half, probe_level, g, torch.float32, "cpu")[0])
        except EmptyLevelSetError:
            pass
        if n_band:
            inside_v = v[level_mask(v, res.delta, mode)]
            if inside_v.numel():
                q = torch.quantile(inside_v.double(), band_probe_volume if mode == "avoid"
                                   else 1 - band_probe_volume).item()
                try:
                    parts.append(sample_level_set(vf, n_band, res.delta, g, torch.float32, "cpu",
                                                  width=abs(q - res.delta))[0])
                except EmptyLevelSetError:
                    pass
        x0 = torch.cat(parts)
        K = config.steps(T)
        every = record_every or max(1, math.ceil(K / 8))
        tc = trajectory_costs(vf, x0, config, every)
        with torch.no_grad():
            v0 = _values(vf, x0, T)
        inside = level_mask(v0, 0.0, mode)
        level = res.delta if res.certified else (math.inf if mode == "reach" else -math.inf)
        # the learned set's part outside the certified set: V between delta and 0 (either order)
        width = abs(level) if math.isfinite(level) else None
        band = set_mask(v0, 0.0, mode, width) if width is not None else inside
        info = {"verify_status": res.status, "verify_iterations": res.iterations,
                "verify_state_steps": int(sum(h.get("state_steps", 0) for h in res.history)),
                "verify_s": t_verify, "probes": int(x0.shape[0]),
                "probe_failures": int(tc.failed.sum()),
                "probe_failures_in_learned_set": int((tc.failed & inside).sum()),
                "probe_failures_in_certified_set": int(
                    (tc.failed & level_mask(v0, res.delta, mode)).sum()) if res.certified else None,
                "probe_states_in_learned_set": int(inside.sum())}
        if validate_samples and res.certified:
            try:
                xs = sample_level_set(vf, validate_samples, res.delta, g, torch.float32, "cpu")[0]
                fails = int(rollout(vf, xs, config).failed.sum())
                info["validation"] = {"states": validate_samples, "failures": fails,
                                      "rate": fails / validate_samples}
            except EmptyLevelSetError:
                info["validation"] = None
        return RoundEvaluation(
            delta=float(res.delta), certified=bool(res.certified), learned_volume=learned,
            certified_volume=certified, failing_states=x0[tc.failed & inside],
            band_states=x0[band], supervision_x=tc.x, supervision_tau=tc.tau,
            supervision_cost=tc.cost, info=info)

    return evaluate


@with_threads
def certify_final(refined, epsilon: float = 1e-3, beta: float = 1e-16, seed: int = 0,
                  rollout_config: RolloutConfig | None = None, volume_samples: int = 200_000,
                  progress: bool = False, candidates: int = 3, *, threads: int | None = None):
    """Certify a refinement run's result at the requested setting, never worse than its start.

    The loop picks its best round by a reduced-setting verification, which is noisy (on the
    poor Dubins3D network, the round that ranked second at beta 1e-6, 0.843 against 0.878,
    certified more at beta 1e-16, 0.868 against 0.859); so the ``candidates`` best rounds by
    that ranking *and* round 0 (the input model) are verified at ``(epsilon, beta)`` and the one
    with the largest certified volume (``volume_samples`` domain states, the same for all) is
    returned: ``(value function, VerificationResult, round, {round: volume})``. ``refined`` is a
    :class:`training.retraining.RefineResult`; rounds other than the best are compared only when
    the run kept ``rounds/`` (``keep_rounds``, the default). ``threads``: torch CPU threads,
    chosen as the CLI does (``None`` or ``0``: the cores idle now; :func:`hj_envs.cpu.use_threads`).
    """
    from safety_filter.verification.verify import verify
    from training.io import load_value_function

    if int(candidates) < 1:
        raise ValueError(f"candidates must be >= 1, got {candidates}")
    best = refined.value_function
    system = best.system
    ranked = sorted((h for h in refined.history if h.get("certified_volume") is not None),
                    key=lambda h: -float(h["certified_volume"]))
    rounds = [refined.best_round]
    for h in ranked:
        if len(rounds) >= int(candidates):
            break
        r = int(h["round"])
        if r not in rounds and (refined.out_dir / "rounds" / f"round-{r:03d}" / "model.json"
                                ).exists():
            rounds.append(r)
    if 0 not in rounds and (refined.out_dir / "rounds" / "round-000" / "model.json").exists():
        rounds.append(0)  # without keep_rounds the input is not on disk: the best round alone
    g = torch.Generator().manual_seed(derive_seed(seed, 11))
    x = system.sample_domain(volume_samples, g)
    chosen = None
    volumes = {}
    for r in rounds:
        path = refined.out_dir / "rounds" / f"round-{r:03d}"
        vf = best if r == refined.best_round else load_value_function(path, system=system)
        res = verify(vf, epsilon, beta, seed, rollout_config=rollout_config, progress=progress)
        with torch.no_grad():
            v = _values(vf, x, float(system.horizon))
        vol = float(level_mask(v, res.delta, system.mode).float().mean()) if res.certified else 0.0
        volumes[r] = vol
        if chosen is None or vol > volumes[chosen[2]]:
            chosen = (vf, res, r)
    return (*chosen, volumes)
