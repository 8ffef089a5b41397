"""Verification-guided refinement of a learned value function: ``refine(vf, evaluate, ...)``.

Each round has two halves:

1. **Evaluate** the current model with ``evaluate(vf, round) -> RoundEvaluation`` (supplied by the
   caller; :func:`safety_filter.verification.round_evaluation.scenario_evaluator` runs the scenario
   verification at a
   reduced setting and rolls out probe states). It reports the learned volume
   ``|{V(x, T) > 0}| / |X|`` (reach: ``< 0``), the certified volume (the same at the verified
   level ``delta``), the states whose rollouts failed, the states in the band of values between
   ``delta`` and the learned level, and *rollout supervision*: states ``x_k`` at time-to-go
   ``tau_k`` along the probe trajectories with their cost-to-go
   ``J_k = min_{j >= k} l(x_j)`` under the value-induced policy.
2. **Train** ``steps_per_round`` Adam steps on

       L = mean |r_HJB|  over  uniform points  +  focus points (jittered failing states)
                                                +  band points
         + w_sup * mean s(V(x_k, tau_k), J_k)   over supervision rows,

   (plus ``mean |V(x, 0) - l(x)|`` for the vanilla and residual forms, where the terminal
   condition is not built in), where ``r_HJB`` is the HJB-VI residual
   (:func:`training.losses.hjb_residual`) and ``s`` the one-sided rollout loss
   (:func:`training.losses.rollout_bound_loss`): a successful rollout bounds the true value
   (avoid: ``V* >= J``; reach: ``V* <= J``), so ``V`` is pulled to that side of ``J``; a failed
   rollout says the induced policy fails from there, so ``V`` is pulled to ``J``'s side of
   failure (which is what the verification will find). Sound bound rows are kept across rounds
   (the bound holds whatever policy produced it, up to ``supervision_pool`` rows);
   failed-rollout rows only from the latest round, since they describe that round's policy
   (``failure_pool > 0`` keeps that many across rounds instead, newest first: a rare failure
   seen once then stays in the loss after the next round's probes miss it). With
   ``anchor_weight = w_a > 0`` the loss also has ``w_a * mean |V(x, tau) - V_0(x, tau)|`` over
   the uniform points, ``V_0`` the model at the round's start: the round then moves ``V``
   where the failures and the residual ask and little elsewhere, so fixing one corner does not
   redraw the policy everywhere.

The loop keeps the model with the largest certified volume (``best/model.json``), never a worse
one, and stops when the certified volume has not grown for ``patience`` rounds or after
``rounds`` training rounds. Every round is resumable: the checkpoint after each training half
(``refine_state.json``, ``current/``, ``pool.safetensors``; ``rounds/`` keeps every evaluated
model) holds everything the next round
needs; each round's sampling is seeded from ``(seed, round)`` and each round starts a fresh Adam,
so a resumed run repeats an uninterrupted one exactly (evaluations are seeded by the round index).

``training`` does not import the verification (``safety_filter`` sits above it); the evaluator
is passed in. Shapes: states ``[B, n]``, times and values ``[B]``.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from hj_envs.cpu import use_threads
from hj_envs.fileio import atomic_write_json
from training.io import load_value_function, save_value_function
from training.losses import failure_ceiling_loss, hjb_residual, reduce, rollout_bound_loss
from training.rollout_rows import Pool as _Pool
from training.rollout_rows import jitter as _jitter
from training.rollout_rows import succeeded as _succeeded
from training.value_function import TERMINAL_BUILT_IN, NeuralValueFunction

__all__ = ["RefineConfig", "RefineResult", "RoundEvaluation", "refine"]

STATE_FILE = "refine_state.json"
STATE_SCHEMA = "hj-envs/refine-state"


@dataclass(frozen=True)
class RefineConfig:
    """Settings of :func:`refine` (all but ``threads`` and ``progress`` fix the result).

    Attributes:
        rounds: training rounds at most (``rounds + 1`` evaluations).
        steps_per_round: Adam steps per round.
        lr: learning rate of round 0; round ``r`` uses ``lr * lr_decay ** r``, cosine-decayed to
            a tenth within the round.
        points: uniform collocation points per step (states uniform on ``X``, ``tau ~ U(0, T)``).
        focus_points: points per step drawn around the latest failing states (jitter: normal with
            standard deviation ``focus_scale`` times each domain width).
        band_points: points per step drawn from the latest band states (the same jitter).
        supervision_points: rollout supervision rows per step; 0 turns the rollout loss off.
        supervision_weight: ``w_sup``.
        failure_weight: ``None``: one mean over all supervision rows (failed rollouts are rare, so
            the sound bounds dominate it); a number ``w_f``: class-balanced, ``w_sup`` times the
            mean over sound rows plus ``w_f`` times the mean over failed-rollout rows, half of
            ``supervision_points`` drawn from each.
        supervision_pool: most sound rollout rows kept across rounds (newest first).
        failure_pool: most failed-rollout rows kept across rounds (newest first); 0: only the
            latest round's.
        failure_ceiling: ``c`` (avoid, with ``failure_weight``; None: off): failed rows pull ``V``
            to ``max(J, c)``, not ``J`` (:func:`training.losses.failure_ceiling_loss`).
        anchor_weight: ``w_a``, weight of the pull towards the round's starting model on the
            uniform points (0: off).
        pde_weight: weight of the HJB residual (1; 0 turns it off and skips the gradients: a
            round then only moves ``V`` where the rollout rows ask, held elsewhere by the anchor).
        boundary_weight: weight of the terminal loss ``mean |V(x, 0) - l(x)|`` on a quarter of the
            uniform points, for the ``vanilla`` and ``residual`` forms (``exact`` has it built in).
        patience: rounds without growth of the certified volume before the loop stops.
        min_gain: growth smaller than this (absolute volume fraction) counts as none.
        loss_norm: ``"l1"`` or ``"l2"`` for both losses.
        keep_rounds: save every evaluated model in ``rounds/round-<r>/`` (for figures per round).
    """

    rounds: int = 8
    steps_per_round: int = 1000
    lr: float = 2e-4
    lr_decay: float = 1.0
    points: int = 8000
    focus_points: int = 2000
    focus_scale: float = 0.02
    band_points: int = 2000
    supervision_points: int = 4000
    supervision_weight: float = 1.0
    failure_weight: float | None = None
    supervision_pool: int = 400_000
    failure_pool: int = 0
    failure_ceiling: float | None = None
    anchor_weight: float = 0.0
    pde_weight: float = 1.0
    boundary_weight: float = 1.0
    patience: int = 2
    min_gain: float = 0.0
    loss_norm: str = "l1"
    keep_rounds: bool = True
    seed: int = 0
    threads: int = 0
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("rounds", "steps_per_round", "points", "focus_points", "band_points",
                     "supervision_points", "supervision_pool", "failure_pool", "patience"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"RefineConfig.{name} must be an integer >= 0, got {v!r}")
        if self.points < 1:
            raise ValueError("RefineConfig.points must be >= 1")
        if self.patience < 1:
            raise ValueError("RefineConfig.patience must be >= 1")
        for name in ("lr", "lr_decay", "focus_scale"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"RefineConfig.{name} must be a finite number > 0, got {v!r}")
        if self.failure_weight is not None and not (
                isinstance(self.failure_weight, (int, float)) and
                math.isfinite(self.failure_weight) and self.failure_weight >= 0):
            raise ValueError("RefineConfig.failure_weight must be None or a finite number >= 0, "
                             f"got {self.failure_weight!r}")
        c = self.failure_ceiling
        if c is not None and (isinstance(c, bool) or not isinstance(c, (int, float))
                              or not math.isfinite(c) or self.failure_weight is None):
            raise ValueError("RefineConfig.failure_ceiling must be None or a finite number, and "
                             f"needs the class-balanced loss (failure_weight a number); got {c!r}")
        for name in ("supervision_weight", "min_gain", "boundary_weight", "anchor_weight",
                     "pde_weight"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"RefineConfig.{name} must be a finite number >= 0, got {v!r}")
        if self.pde_weight == 0 and self.anchor_weight == 0 and self.supervision_weight == 0 \
                and not self.failure_weight:
            raise ValueError("RefineConfig: with pde_weight 0 the loss needs an anchor, "
                             "supervision or failure weight > 0")
        if self.loss_norm not in ("l1", "l2"):
            raise ValueError(f"RefineConfig.loss_norm must be 'l1' or 'l2', got {self.loss_norm!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    #: fields that do not change the numbers (may differ on resume)
    NON_SEMANTIC = ("threads", "progress", "rounds", "patience", "keep_rounds")


@dataclass
class RoundEvaluation:
    """What an evaluator reports about one model (shapes ``[F, n]``, ``[S, n]``, ``[S]``).

    Attributes:
        delta: the verified level (reach: the recovered set is ``{V(x, T) < delta}``).
        certified: the verification converged (else ``certified_volume`` should be 0).
        learned_volume, certified_volume: fractions of the domain.
        failing_states: states whose rollouts failed inside the learned set.
        band_states: states with ``V(x, T)`` between ``delta`` and the learned level.
        supervision_x, supervision_tau, supervision_cost: rollout rows ``(x_k, tau_k, J_k)``.
        info: JSON-ready figures kept in the round's report (failure counts, seconds, ...).
    """

    delta: float
    certified: bool
    learned_volume: float
    certified_volume: float
    failing_states: torch.Tensor
    band_states: torch.Tensor
    supervision_x: torch.Tensor
    supervision_tau: torch.Tensor
    supervision_cost: torch.Tensor
    info: dict = field(default_factory=dict)

    def summary(self) -> dict:
        return {"delta": self.delta, "certified": self.certified,
                "learned_volume": self.learned_volume,
                "certified_volume": self.certified_volume,
                "failing_states": int(self.failing_states.shape[0]),
                "band_states": int(self.band_states.shape[0]),
                "supervision_rows": int(self.supervision_x.shape[0]), **self.info}


@dataclass
class RefineResult:
    """What :func:`refine` returns: the best model, its round, and every round's report."""

    value_function: NeuralValueFunction
    best_round: int
    best_certified_volume: float
    history: list[dict]
    out_dir: Path
    stopped: str

    @property
    def model_path(self) -> Path:
        return self.out_dir / "best" / "model.json"


def _check_evaluation(ev: RoundEvaluation, n: int) -> None:
    if not isinstance(ev, RoundEvaluation):
        raise TypeError(f"the evaluator must return a RoundEvaluation, got {type(ev).__name__}")
    for name in ("failing_states", "band_states", "supervision_x"):
        t = getattr(ev, name)
        if t.ndim != 2 or t.shape[1] != n:
            raise ValueError(f"RoundEvaluation.{name} must have shape [B, {n}], got "
                             f"{tuple(t.shape)}")
    s = ev.supervision_x.shape[0]
    if ev.supervision_tau.shape != (s,) or ev.supervision_cost.shape != (s,):
        raise ValueError("RoundEvaluation: supervision_tau and supervision_cost must have shape "
                         f"[{s}]")
    for name in ("learned_volume", "certified_volume"):
        v = getattr(ev, name)
        if not (math.isfinite(v) and 0 <= v <= 1):
            raise ValueError(f"RoundEvaluation.{name} must be a fraction in [0, 1], got {v!r}")


def _train_round(vf: NeuralValueFunction, ev: RoundEvaluation, pool: _Pool, config: RefineConfig,
                 r: int, bar, failed: _Pool | None = None) -> dict:
    """One round's Adam steps (module docstring); returns the mean losses of its last tenth.

    ``failed``: the failed-rollout rows kept across rounds (``config.failure_pool > 0``), which
    then replace the latest round's."""
    system = vf.system
    T = float(system.horizon)
    g = torch.Generator().manual_seed((int(config.seed) * 1_000_003 + 7919 * (r + 1)) % 2**63)
    device = vf.device
    params = list(vf.net.parameters())
    lr0 = config.lr * config.lr_decay ** r
    optim = torch.optim.Adam(params, lr=lr0)
    fail_x = ev.failing_states.float()
    fail_rows = ~_succeeded(system.mode, ev.supervision_cost)
    fx, ft, fc = (ev.supervision_x[fail_rows].float(), ev.supervision_tau[fail_rows].float(),
                  ev.supervision_cost[fail_rows].float())
    if failed is not None:
        fx, ft, fc = failed.x, failed.tau, failed.cost
    anchor = None
    if config.anchor_weight > 0:
        anchor = copy.deepcopy(vf)
        for q in anchor.net.parameters():
            q.requires_grad_(False)
    pooled = config.failure_weight is None
    if pooled:  # one pool of sound and failed rows (the balanced loss draws from each apart)
        sup_x = torch.cat([pool.x, fx])
        sup_t = torch.cat([pool.tau, ft])
        sup_c = torch.cat([pool.cost, fc])
    weighted = config.supervision_weight > 0 or (config.failure_weight or 0) > 0
    rows = pool.x.shape[0] + fx.shape[0]
    n_sup = config.supervision_points if rows and weighted else 0
    tail = max(1, config.steps_per_round // 10)
    sums = {"loss": 0.0, "pde": 0.0, "supervision": 0.0}
    for step in range(config.steps_per_round):
        lr = lr0 * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * step / config.steps_per_round)))
        for group in optim.param_groups:
            group["lr"] = lr
        xs = [system.sample_domain(config.points, g)]
        if config.focus_points and fail_x.shape[0]:
            xs.append(_jitter(fail_x, config.focus_points, config.focus_scale, system, g))
        if config.band_points and ev.band_states.shape[0]:
            xs.append(_jitter(ev.band_states.float(), config.band_points, config.focus_scale,
                              system, g))
        x = torch.cat(xs)
        tau = torch.rand(x.shape[0], generator=g) * T
        if config.pde_weight > 0:
            v, gx, gt = vf.value_gradient_dtau(x.to(device), tau.to(device))
            pde = reduce(hjb_residual(system, x.to(device), v, gx, gt), config.loss_norm)
        else:  # no residual: values only, where the anchor needs them
            n_u = xs[0].shape[0]
            v = vf.value(x[:n_u].to(device), tau[:n_u].to(device), grad=True)
            pde = torch.zeros((), device=device)
        loss = config.pde_weight * pde
        if anchor is not None:
            n_u = xs[0].shape[0]
            with torch.no_grad():
                v_ref = anchor.value(x[:n_u].to(device), tau[:n_u].to(device))
            loss = loss + config.anchor_weight * reduce(v[:n_u] - v_ref, config.loss_norm)
        if vf.parameterization not in TERMINAL_BUILT_IN:  # V(x, 0) = l(x) is not built in
            x0 = xs[0][: max(1, config.points // 4)]
            v0 = vf.value(x0.to(device), torch.zeros(x0.shape[0], device=device), grad=True)
            loss = loss + config.boundary_weight * reduce(v0 - system.target(x0.to(device)),
                                                          config.loss_norm)
        sup = None
        if n_sup and pooled:  # one pool, one mean
            idx = torch.randint(sup_x.shape[0], (n_sup,), generator=g)
            vs = vf.value(sup_x[idx].to(device), sup_t[idx].to(device), grad=True)
            sup = rollout_bound_loss(system.mode, vs, sup_c[idx].to(device), config.loss_norm)
            loss = loss + config.supervision_weight * sup
        elif n_sup:  # balanced: half the rows from each class, one mean per class
            sup = torch.zeros((), device=device)
            for failed_rows, (px, pt, pc), w in (
                    (False, (pool.x, pool.tau, pool.cost), config.supervision_weight),
                    (True, (fx, ft, fc), config.failure_weight)):
                if px.shape[0] == 0 or w == 0:
                    continue
                idx = torch.randint(px.shape[0], (max(1, n_sup // 2),), generator=g)
                vs = vf.value(px[idx].to(device), pt[idx].to(device), grad=True)
                if failed_rows and config.failure_ceiling is not None:  # failed rows, capped pull
                    sup = sup + w * failure_ceiling_loss(vs, pc[idx].to(device),
                                                         config.failure_ceiling, config.loss_norm)
                else:
                    sup = sup + w * rollout_bound_loss(system.mode, vs, pc[idx].to(device),
                                                       config.loss_norm)
            loss = loss + sup
        if not torch.isfinite(loss):
            raise FloatingPointError(f"refinement round {r}: non-finite loss at step {step}")
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
        if step >= config.steps_per_round - tail:
            sums["loss"] += loss.item()
            sums["pde"] += pde.item()
            sums["supervision"] += 0.0 if sup is None else sup.item()
        if bar is not None:
            bar.update(1)
    return {k: v / tail for k, v in sums.items()} if config.steps_per_round else {}


def _state(config: RefineConfig, history: list, best: dict, next_round: int, stopped: str | None,
           spec: dict) -> dict:
    return {"schema": STATE_SCHEMA, "schema_version": 1, "config": config.to_dict(),
            "system": spec, "history": history, "best": best, "next_round": next_round,
            "stopped": stopped}


def refine(
    vf: NeuralValueFunction,
    evaluate: Callable[[NeuralValueFunction, int], RoundEvaluation],
    out_dir: str | os.PathLike,
    config: RefineConfig | None = None,
    resume: bool = False,
    max_rounds: int | None = None,
    *,
    threads: int | None = None,
) -> RefineResult:
    """Refine ``vf`` in place, guided by ``evaluate`` (module docstring); return the best model.

    Args:
        vf: the starting model (trained or imported); it is changed in place.
        evaluate: ``(vf, round) -> RoundEvaluation``, deterministic in its arguments.
        out_dir: run directory: ``refine_state.json``, ``current/`` (the model after the last
            finished round), ``best/`` (the best model so far), ``pool.safetensors``.
        config: :class:`RefineConfig`.
        resume: continue the run in ``out_dir`` (its config must match but for
            :attr:`RefineConfig.NON_SEMANTIC`); without it an existing run is an error. A run
            that stopped goes on when resumed with a larger ``patience`` or more ``rounds``.
        max_rounds: stop after this many training rounds in all (a checkpoint stays), e.g. to
            split a long run into pieces; ``None``: ``config.rounds``.
        threads: torch CPU threads of the whole run, ``evaluate`` included (default
            ``config.threads``); ``None``/``0`` choose as ``hjr refine`` does, the cores idle at
            the start (:func:`hj_envs.cpu.use_threads`). The caller's count is restored afterwards.

    Returns:
        :class:`RefineResult` with the best model loaded.
    """
    config = config or RefineConfig()
    if not isinstance(vf, NeuralValueFunction):
        raise TypeError(f"refine needs a NeuralValueFunction, got {type(vf).__name__}")
    with use_threads(threads if threads is not None else (config.threads or None)):
        return _refine(vf, evaluate, out_dir, config, resume, max_rounds)


def _refine(vf: NeuralValueFunction, evaluate: Callable[[NeuralValueFunction, int], RoundEvaluation],
            out_dir: str | os.PathLike, config: RefineConfig, resume: bool,
            max_rounds: int | None) -> RefineResult:
    """:func:`refine` on the threads it chose."""
    system = vf.system
    if config.failure_ceiling is not None and system.mode != "avoid":
        raise ValueError(f"RefineConfig.failure_ceiling is for avoid systems; {system.name} is "
                         f"a {system.mode} system")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    spec = system.spec()
    state_path = out / STATE_FILE
    history: list[dict] = []
    best = {"round": -1, "certified_volume": -1.0}
    start, stopped = 0, None
    pool = _Pool(system.state_dim, config.supervision_pool)
    failed = _Pool(system.state_dim, config.failure_pool) if config.failure_pool else None
    if state_path.exists():
        if not resume:
            raise ValueError(f"{out} already holds a refinement run; pass resume=True (--resume) "
                             "to continue it, or choose another output directory")
        st = json.loads(state_path.read_text())
        want = config.to_dict()
        # fields added later: what runs written before them did
        had = {"boundary_weight": 0.0, "failure_weight": None, "failure_pool": 0,
               "failure_ceiling": None, "anchor_weight": 0.0, "pde_weight": 1.0, **st["config"]}
        ignore = set(RefineConfig.NON_SEMANTIC)
        if vf.parameterization in TERMINAL_BUILT_IN:
            ignore.add("boundary_weight")  # the exact and tube forms have no terminal loss
        diff = {k: (had.get(k), v) for k, v in want.items()
                if had.get(k) != v and k not in ignore}
        if diff:
            raise ValueError(f"{out}: cannot resume with a different refinement config "
                             f"(checkpoint vs now: {diff})")
        if st["system"] != spec:
            raise ValueError(f"{out}: the run refines {st['system']}, not {spec}")
        history, best, start, stopped = st["history"], st["best"], st["next_round"], st["stopped"]
        cur = load_value_function(out / "current", system=system, device=vf.device,
                                  dtype=vf.dtype)
        vf.net.load_state_dict(cur.net.state_dict())
        if (out / "pool.safetensors").exists():
            pool.load(out / "pool.safetensors")
        if failed is not None and (out / "failure_pool.safetensors").exists():
            failed.load(out / "failure_pool.safetensors")
    limit = config.rounds if max_rounds is None else min(config.rounds, int(max_rounds))
    # rounds without growth since the best one (the round about to be evaluated is counted there)
    stall = sum(1 for h in history if best["round"] < h["round"] < start)
    if stopped is not None and stall + 1 < config.patience and start < config.rounds:
        stopped = None  # resumed with a larger patience or more rounds: the run goes on
    bar_ctx = contextlib.nullcontext(None)
    if config.progress:
        from tqdm.auto import tqdm

        bar_ctx = tqdm(total=(limit - start) * config.steps_per_round if limit > start else 0,
                       desc=f"refine {system.name}/{system.mode}", dynamic_ncols=True,
                       mininterval=1.0)
    with bar_ctx as bar:
        r = start
        while stopped is None:
            t0 = time.perf_counter()
            ev = evaluate(vf, r)
            _check_evaluation(ev, system.state_dim)
            report = {"round": r, **ev.summary(), "evaluate_s": time.perf_counter() - t0}
            if config.keep_rounds:
                save_value_function(vf, out / "rounds" / f"round-{r:03d}",
                                    metadata={"refine": {"round": r, **ev.summary()}})
            if history and history[-1]["round"] == r:  # evaluated before a pause: replace
                history[-1] = {**history[-1], **report}
            else:
                history.append(report)
            vol = ev.certified_volume if ev.certified else 0.0
            if best["round"] == r:  # the same model evaluated again after a pause
                pass
            elif vol > best["certified_volume"] + (config.min_gain if best["round"] >= 0 else 0):
                best = {"round": r, "certified_volume": vol, "delta": ev.delta,
                        "learned_volume": ev.learned_volume}
                save_value_function(vf, out / "best", metadata={"refine": {"round": r, **report}})
                stall = 0
            else:
                stall += 1
            if stall >= config.patience:
                stopped = f"no growth of the certified volume for {stall} rounds"
            elif r >= config.rounds:
                stopped = f"{config.rounds} rounds done"
            if stopped is not None or r >= limit:
                atomic_write_json(state_path, _state(config, history, best, r, stopped, spec))
                break
            sound = _succeeded(system.mode, ev.supervision_cost)
            pool.add(ev.supervision_x[sound], ev.supervision_tau[sound],
                     ev.supervision_cost[sound])
            if failed is not None:
                failed.add(ev.supervision_x[~sound], ev.supervision_tau[~sound],
                           ev.supervision_cost[~sound])
            t1 = time.perf_counter()
            losses = _train_round(vf, ev, pool, config, r, bar, failed)
            history[-1] = {**history[-1], "train_losses": losses,
                           "train_s": time.perf_counter() - t1}
            save_value_function(vf, out / "current", metadata={"refine": {"round": r + 1}})
            pool.save(out / "pool.safetensors")
            if failed is not None:
                failed.save(out / "failure_pool.safetensors")
            atomic_write_json(state_path, _state(config, history, best, r + 1, None, spec))
            r += 1
    best_vf = load_value_function(out / "best", system=system, device=vf.device, dtype=vf.dtype)
    return RefineResult(best_vf, int(best["round"]), float(best["certified_volume"]), history,
                        out, stopped or f"paused after round {limit}")

