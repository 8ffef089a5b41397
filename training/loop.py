"""The DeepReach training loop: ``train(system, config, out_dir)``.

Each step samples ``points`` states uniformly over the domain and time-to-go
``tau ~ U(0, tau_max(step))`` (:mod:`training.sampling`), evaluates ``V``, ``dV/dx`` and
``dV/dtau`` in one pass, and minimises the HJB-VI residual (:mod:`training.losses`); the
``vanilla`` and ``residual`` forms add the boundary loss on ``boundary_points`` states at
``tau = 0``, weighted by an adaptively balanced ``lambda`` (gradient-size balancing: every
``balance_every`` steps ``lambda <- (1 - alpha) lambda + alpha max|grad L_pde| / mean|grad L_bc|``),
after ``pretrain_steps`` of boundary-only pretraining. Adam with an exponentially decaying rate.

Outputs in ``out_dir``: ``config.json``, ``log.csv`` (one row per ``log_every`` steps),
``model.json`` / ``model.safetensors`` (the latest model, loadable with
:func:`training.load_value_function`), ``state.json`` + ``state-<step>.safetensors`` (the resume
checkpoint, :mod:`training.checkpoint`), and ``snapshots/`` when ``snapshot_every > 0``.

Determinism: all randomness comes from one seeded ``torch.Generator`` (sampling) and the seeded
initialisation, and the checkpoint stores the generator state, so a resumed run takes exactly the
steps of an uninterrupted one (bit-identical weights on the same device).

Interrupts: while :func:`train` runs in the main thread, SIGINT (Ctrl-C) and SIGTERM ask it to stop
at the end of the current step; it writes a checkpoint at that step and raises
:class:`TrainingInterrupted` (a ``KeyboardInterrupt``), from which ``resume=True`` continues
exactly. A second signal stops at once (the last periodic checkpoint stays valid). The checkpoint
(``state.json``) is written before the model files, so it is never behind the saved model.

Settings that do not change the numbers (:data:`~training.config.NON_SEMANTIC_FIELDS`: threads,
progress bar, logging, checkpoint cadence) may differ on resume; the others must match.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from hj_envs.cpu import use_threads
from hj_envs.fileio import atomic_write_json
from hj_envs.system import ControlAffineSystem
from training.checkpoint import TrainState, load_train_state, save_train_state
from training.config import NON_SEMANTIC_FIELDS, TrainConfig
from training.io import save_value_function, spec_equal
from training.losses import boundary_loss, pde_loss
from training.networks import Siren
from training.ordered import ordered_mean
from training.sampling import Sampler, top_residual
from training.value_function import InputEncoding, NeuralValueFunction

__all__ = ["NonFiniteLossError", "TrainResult", "TrainingInterrupted", "build_value_function",
           "train"]

LOG_FIELDS = ["step", "phase", "tau_max", "loss", "pde", "boundary", "boundary_weight", "lr",
              "wall_s"]


class NonFiniteLossError(RuntimeError):
    """A loss became NaN or infinite; the run stopped and kept its last good checkpoint."""


class TrainingInterrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped :func:`train` after a checkpoint at ``step`` in ``out_dir``."""

    def __init__(self, step: int, out_dir: Path, signal_name: str):
        super().__init__(f"{signal_name}: training stopped at step {step} with a checkpoint in "
                         f"{out_dir}")
        self.step, self.out_dir, self.signal_name = step, Path(out_dir), signal_name


class _StopOnSignal:
    """While active (main thread only), SIGINT/SIGTERM set ``self.signal_name`` instead of
    killing the process; a second signal raises ``KeyboardInterrupt`` at once."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, enabled: bool):
        self.enabled = enabled and threading.current_thread() is threading.main_thread()
        self.signal_name: str | None = None
        self._old: dict = {}

    def _handle(self, signum, frame) -> None:  # noqa: ARG002
        if self.signal_name is not None:
            raise KeyboardInterrupt
        self.signal_name = signal.Signals(signum).name

    def __enter__(self) -> _StopOnSignal:
        if self.enabled:
            for s in self.SIGNALS:
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


@dataclass
class TrainResult:
    """What :func:`train` returns."""

    value_function: NeuralValueFunction
    out_dir: Path
    steps: int
    wall_seconds: float
    losses: dict = field(default_factory=dict)
    resumed_from: int | None = None

    @property
    def model_path(self) -> Path:
        return self.out_dir / "model.json"


def build_value_function(system: ControlAffineSystem, config: TrainConfig) -> NeuralValueFunction:
    """The untrained, seeded model that :func:`train` starts from."""
    enc = InputEncoding.for_system(system, periodic_embedding=config.periodic_embedding,
                                   target_feature=config.target_feature)
    gen = torch.Generator().manual_seed(int(config.seed))
    net = Siren(enc.in_features, config.width, config.depth, 1, config.omega_0, config.omega_0,
                generator=gen)
    net.to(config.device)
    return NeuralValueFunction(system, net, config.parameterization, enc,
                               output_scale=config.output_scale,
                               output_offset=config.output_offset)


def _lr_at(config: TrainConfig, step: int) -> float:
    return config.lr * config.lr_final_factor ** (step / max(1, config.total_steps))


def _check_finite(step: int, terms: dict[str, torch.Tensor], out_dir: Path) -> None:
    for name, v in terms.items():
        if v is not None and not torch.isfinite(v).all():
            raise NonFiniteLossError(
                f"non-finite {name} loss ({v.item()}) at step {step}; the run stopped and kept "
                f"its last good checkpoint in {out_dir} (state.json, model.json). Lower --lr, "
                f"enable --grad-clip, or check the system's dynamics/target for NaNs.")


def _complete(row: dict) -> bool:
    """A CSV row written in full (a SIGKILL can cut the last line short)."""
    if any(row.get(k) is None for k in LOG_FIELDS) or None in row:
        return False
    try:
        int(row["step"])
        float(row["wall_s"])
    except ValueError:
        return False
    return True


def _open_log(path: Path, keep_until: int | None) -> tuple:
    """Open the CSV log for appending; on resume drop rows past the checkpoint step."""
    if keep_until is not None and path.exists():
        with open(path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if _complete(r) and int(r["step"]) <= keep_until]
        tmp = path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=LOG_FIELDS)
            w.writeheader()
            w.writerows(rows)
        os.replace(tmp, path)
    new = not path.exists() or keep_until is None
    fh = open(path, "w" if new else "a", newline="")
    writer = csv.DictWriter(fh, fieldnames=LOG_FIELDS)
    if new:
        writer.writeheader()
    return fh, writer


def _tensorboard(out_dir: Path, enabled: bool):
    if not enabled:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        import warnings

        warnings.warn("tensorboard requested but not installed; logging to CSV only",
                      stacklevel=3)
        return None
    return SummaryWriter(str(out_dir / "tensorboard"))


def train(
    system: ControlAffineSystem,
    config: TrainConfig,
    out_dir: str | os.PathLike | None = None,
    resume: bool = False,
    max_steps: int | None = None,
    handle_signals: bool = True,
    *,
    threads: int | None = None,
    init: str | os.PathLike | None = None,
) -> TrainResult:
    """Train a DeepReach value function for ``system``.

    Args:
        system: any :class:`~hj_envs.system.ControlAffineSystem` (a registered or a user's own).
        config: the run's :class:`TrainConfig` (e.g. ``training.preset("dubins3d-avoid", "cpu")``).
        out_dir: run directory (default ``runs/<system name>-<mode>``).
        resume: continue from ``out_dir``'s checkpoint (its config and system must match); without
            it an existing checkpoint in ``out_dir`` is an error (nothing is overwritten silently).
        max_steps: stop (with a checkpoint) after this many total steps, e.g. to split a run.
        handle_signals: stop on SIGINT/SIGTERM with a checkpoint at the current step (see the
            module docstring); only in the main thread.
        threads: torch CPU threads (default ``config.threads``); ``None``/``0`` choose as
            ``hjr train`` does, the cores idle at the start (:func:`hj_envs.cpu.use_threads`). The
            caller's count is restored afterwards.
        init: warm start: a saved model (run directory or ``model.json``) of the same system and
            network shape whose weights start this run instead of the seeded initialisation
            (fine-tuning, e.g. more steps at the full horizon with ``curriculum_steps=0`` and a
            lower ``lr``). Recorded in ``config.json`` (path and weights digest); a resumed run
            keeps its checkpoint's weights and needs the same ``init`` digest.

    Returns:
        :class:`TrainResult` (the trained value function and where it was written).

    Raises:
        NonFiniteLossError: a loss became NaN/inf (the last good checkpoint is kept).
        ValueError: bad config, or a resume against a different config or system.
        TrainingInterrupted: SIGINT/SIGTERM; the checkpoint is at the interrupted step.
    """
    if not isinstance(system, ControlAffineSystem):
        raise TypeError(f"system must be a ControlAffineSystem, got {type(system).__name__}")
    if not isinstance(config, TrainConfig):
        raise TypeError(f"config must be a TrainConfig, got {type(config).__name__}")
    with use_threads(threads if threads is not None else (config.threads or None)):
        return _train(system, config, out_dir, resume, max_steps, handle_signals, init)


def _load_init(path, system: ControlAffineSystem, vf: NeuralValueFunction) -> dict:
    """Copy the weights of the model at ``path`` into ``vf``; returns its record for config.json.

    Raises ValueError when the model is of another system or another network shape."""
    from training.io import load_value_function

    src = load_value_function(path)
    if not isinstance(src, NeuralValueFunction):
        raise ValueError(f"init={path}: not a neural value function")
    if not spec_equal(src.system.spec(), system.spec()):
        raise ValueError(f"init={path}: the model is for system {src.system.spec()}, "
                         f"not {system.spec()}")
    if src.model_spec() != vf.model_spec():
        raise ValueError(f"init={path}: its network ({src.model_spec()}) differs from this "
                         f"config's ({vf.model_spec()}); width, depth, omega_0, encoding and "
                         "parameterization must match")
    vf.net.load_state_dict(src.net.state_dict())
    return {"path": str(path), "sha256": src.fingerprint()["sha256"]}


def _train(system: ControlAffineSystem, config: TrainConfig, out_dir, resume: bool,
           max_steps: int | None, handle_signals: bool, init=None) -> TrainResult:
    """:func:`train` on the threads it chose."""
    out = Path(out_dir) if out_dir is not None else Path("runs") / f"{system.name}-{system.mode}"
    out.mkdir(parents=True, exist_ok=True)
    device = torch.device(config.device)
    cfg_dict, spec = config.to_dict(), system.spec()

    vf = build_value_function(system, config)
    params = list(vf.net.parameters())
    optim = torch.optim.Adam(params, lr=config.lr)
    sampler = Sampler(system, config)
    balance = float(config.boundary_weight)
    wall0 = 0.0
    start = 0
    resumed_from = None
    has_ckpt = (out / "state.json").exists()
    if has_ckpt and not resume:
        raise ValueError(f"{out} already holds a training checkpoint; pass resume=True "
                         "(--resume) to continue it, or choose another output directory")
    if resume and has_ckpt:
        state, meta = load_train_state(out)
        diff = {k: (meta["config"].get(k), v) for k, v in cfg_dict.items()
                if meta["config"].get(k) != v and k not in NON_SEMANTIC_FIELDS}
        if diff:
            raise ValueError(f"{out}: cannot resume with a different config (checkpoint vs now: "
                             f"{diff}); only {sorted(NON_SEMANTIC_FIELDS)} may change")

        if not spec_equal(meta["system"], spec):
            raise ValueError(f"{out}: checkpoint is for system {meta['system']}, not {spec}")
        vf.net.load_state_dict(state.model)
        optim.load_state_dict(state.optim)
        sampler.generator.set_state(state.rng)
        balance, wall0, start = state.balance_weight, state.wall_seconds, state.step
        resumed_from = start
    init_record = None
    if init is not None:
        if resumed_from is not None:
            # the checkpoint holds the weights; only check it started from the same model
            from training.io import load_value_function

            before = _config_init(out)
            digest = load_value_function(init).fingerprint()["sha256"]
            if before is None or before.get("sha256") != digest:
                raise ValueError(f"{out}: the checkpoint did not start from init={init}")
            init_record = before
        else:
            init_record = _load_init(init, system, vf)
    elif resumed_from is not None:
        init_record = _config_init(out)
    record = {"schema": "hj-envs/train-config", "schema_version": 1, "config": cfg_dict,
              "system": spec}
    if init_record is not None:
        record["init"] = init_record
    atomic_write_json(out / "config.json", record)
    total = config.total_steps if max_steps is None else min(config.total_steps, int(max_steps))
    log_fh, log = _open_log(out / "log.csv", start if resumed_from is not None else None)
    tb = _tensorboard(out, config.tensorboard)
    last: dict = {}
    t0 = time.perf_counter()

    def wall() -> float:
        return wall0 + time.perf_counter() - t0

    def checkpoint(step: int) -> None:
        seconds = wall()  # one time for the state and the model metadata
        st = TrainState(step=step, model=vf.net.state_dict(), optim=optim.state_dict(),
                        rng=sampler.generator.get_state(), balance_weight=balance,
                        wall_seconds=seconds, losses=last)
        meta = {"train": {"step": step, "total_steps": config.total_steps, "losses": last,
                          "wall_seconds": seconds, "config": cfg_dict}}
        if init_record is not None:
            meta["train"]["init"] = init_record
        # the resume state first: state.json is never behind model.json
        save_train_state(out, st, cfg_dict, spec)
        save_value_function(vf, out, metadata=meta)
        if config.snapshot_every and step % config.snapshot_every == 0:
            save_value_function(vf, out / "snapshots" / f"model-{step:08d}.json", metadata=meta)

    bar_ctx = contextlib.nullcontext(None)
    if config.progress:
        from tqdm.auto import tqdm

        bar_ctx = tqdm(total=total, initial=start, desc=f"train {system.name}/{system.mode}",
                       dynamic_ncols=True, mininterval=1.0)
    stopper = _StopOnSignal(handle_signals)
    try:
        with stopper, bar_ctx as bar:
            if start == 0 and (config.snapshot_every or total == 0):
                checkpoint(0)
            for step in range(start, total):
                lr = _lr_at(config, step)
                for g in optim.param_groups:
                    g["lr"] = lr
                batch = sampler.sample(step)
                terms: dict[str, torch.Tensor | None] = {"pde": None, "boundary": None}
                if not batch.pretrain:
                    x, tau = batch.x.to(device), batch.tau.to(device)
                    v, gx, gt = vf.value_gradient_dtau(x, tau)
                    terms["pde"] = pde_loss(system, x, v, gx, gt, config.loss_norm)
                    if batch.xk is not None:
                        xk, tk = batch.xk.to(device), batch.tauk.to(device)
                        vk, _, gtk = vf.value_gradient_dtau(xk, tk)
                        gxk = vf.central_difference_gradient(xk, tk, config.kink_smoothing)
                        terms["pde"] = terms["pde"] + config.kink_weight * pde_loss(
                            system, xk, vk, gxk, gtk, config.loss_norm)
                    if batch.xa is not None:
                        xa, ta = top_residual(system, vf, batch.xa.to(device),
                                              batch.taua.to(device), config.adaptive_points)
                        va, gxa, gta = vf.value_gradient_dtau(xa, ta)
                        terms["pde"] = terms["pde"] + config.adaptive_weight * pde_loss(
                            system, xa, va, gxa, gta, config.loss_norm)
                if batch.x0 is not None:
                    x0 = batch.x0.to(device)
                    v0 = vf.value(x0, torch.zeros(x0.shape[0], device=device, dtype=x0.dtype),
                                  grad=True)
                    terms["boundary"] = boundary_loss(v0, system.target(x0), config.loss_norm)
                _check_finite(step, terms, out)
                optim.zero_grad(set_to_none=True)
                pde, bc = terms["pde"], terms["boundary"]
                if pde is not None and bc is not None and config.adaptive_balance and \
                        step % config.balance_every == 0:
                    g_pde = torch.autograd.grad(pde, params, retain_graph=True)
                    g_bc = torch.autograd.grad(bc, params, allow_unused=True)
                    g_bc = [torch.zeros_like(p) if g is None else g for p, g in zip(params, g_bc)]
                    top = max(g.abs().max() for g in g_pde)
                    mean = ordered_mean(torch.cat([g.abs().flatten() for g in g_bc]))
                    if torch.isfinite(top) and torch.isfinite(mean) and mean > 0:
                        a = config.balance_alpha
                        balance = (1 - a) * balance + a * float(top / mean)
                    for p, gp, gb in zip(params, g_pde, g_bc):
                        p.grad = gp + balance * gb
                    loss = pde + balance * bc
                else:
                    if pde is None:
                        loss = bc
                    elif bc is None:
                        loss = pde
                    else:
                        loss = pde + balance * bc
                    loss.backward()
                if config.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
                grads_ok = all(p.grad is None or torch.isfinite(p.grad).all() for p in params)
                if not grads_ok:
                    raise NonFiniteLossError(
                        f"non-finite gradient at step {step}; the run stopped and kept its last "
                        f"good checkpoint in {out}")
                optim.step()
                done = step + 1
                last = {"loss": loss.item(), "pde": None if pde is None else pde.item(),
                        "boundary": None if bc is None else bc.item(),
                        "boundary_weight": balance}
                if done % config.log_every == 0 or done == total:
                    row = {"step": done, "phase": "pretrain" if batch.pretrain else "train",
                           "tau_max": batch.tau_max, "lr": lr, "wall_s": round(wall(), 3), **last}
                    log.writerow(row)
                    log_fh.flush()
                    if tb is not None:
                        for k, v in last.items():
                            if v is not None:
                                tb.add_scalar(k, v, done)
                if bar is not None:
                    bar.update(1)
                    if done % 10 == 0:
                        bar.set_postfix({k: f"{v:.3g}" for k, v in last.items()
                                         if v is not None}, refresh=False)
                # read the flag once: a signal between a check for the checkpoint and one for
                # the stop would stop without a checkpoint at this step
                stop = stopper.signal_name
                if done % config.checkpoint_every == 0 or done == total or \
                        (config.snapshot_every and done % config.snapshot_every == 0) or \
                        stop is not None:
                    checkpoint(done)
                if stop is not None and done < total:
                    raise TrainingInterrupted(done, out, stop)
    finally:
        log_fh.close()
        if tb is not None:
            tb.close()
    steps_done = max(start, total)
    final = last or _state_losses(out)
    return TrainResult(vf, out, steps_done, wall(), final, resumed_from)


def _config_init(out: Path) -> dict | None:
    """The ``init`` record of ``out/config.json`` (None without one)."""
    try:
        return json.loads((out / "config.json").read_text()).get("init")
    except (OSError, json.JSONDecodeError):
        return None


def _state_losses(out: Path) -> dict:
    try:
        return json.loads((out / "state.json").read_text()).get("losses", {})
    except (OSError, json.JSONDecodeError):
        return {}

