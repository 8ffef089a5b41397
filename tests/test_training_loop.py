"""Training loop: determinism, exact resume (also after SIGKILL), non-finite loss, clear errors."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import hj_envs
from training import TrainConfig, load_value_function, preset, train
from training.loop import NonFiniteLossError

TINY = dict(width=16, depth=1, omega_0=10.0, points=128, boundary_points=32, pretrain_steps=5,
            steps=30, curriculum_steps=20, lr=1e-3, checkpoint_every=5, log_every=1,
            progress=False, threads=1, balance_every=3)


def _losses(run: Path) -> list[tuple]:
    with open(run / "log.csv") as f:
        return [(r["step"], r["loss"], r["pde"], r["boundary"]) for r in csv.DictReader(f)]


def _weights(vf) -> dict:
    return {k: v.clone() for k, v in vf.net.state_dict().items()}


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("param", ["vanilla", "exact", "tube"])
def test_same_seed_same_losses(tmp_path, param):
    system = hj_envs.make_system("dubins3d-reach")
    cfg = TrainConfig(**TINY, parameterization=param)
    r1 = train(system, cfg, tmp_path / "a")
    r2 = train(system, cfg, tmp_path / "b")
    assert _losses(tmp_path / "a") == _losses(tmp_path / "b")
    assert _same(_weights(r1.value_function), _weights(r2.value_function))
    r3 = train(system, cfg.replace(seed=1), tmp_path / "c")
    assert _losses(tmp_path / "c") != _losses(tmp_path / "a")
    assert not _same(_weights(r3.value_function), _weights(r1.value_function))
    # the pretraining phase only has a boundary loss (vanilla), exact skips it
    rows = list(csv.DictReader(open(tmp_path / "a" / "log.csv")))
    phases = [r["phase"] for r in rows]
    assert phases.count("pretrain") == (5 if param == "vanilla" else 0)
    assert len(rows) == cfg.total_steps


def test_resume_is_bit_identical(tmp_path):
    system = hj_envs.make_system("dubins3d-avoid")
    cfg = TrainConfig(**TINY, parameterization="vanilla")
    full = train(system, cfg, tmp_path / "full")
    part = train(system, cfg, tmp_path / "part", max_steps=17)  # checkpoint at 17 (stop point)
    assert part.steps == 17
    with pytest.raises(ValueError, match="resume"):
        train(system, cfg, tmp_path / "part")
    with pytest.raises(ValueError, match="different config"):
        train(system, cfg.replace(lr=2e-3), tmp_path / "part", resume=True)
    with pytest.raises(ValueError, match="system"):
        train(hj_envs.make_system("dubins3d-reach"), cfg, tmp_path / "part", resume=True)
    # settings that change how the run executes, never its numbers, may differ on resume
    rest = train(system, cfg.replace(threads=2, progress=not cfg.progress,
                                     checkpoint_every=7), tmp_path / "part", resume=True)
    assert rest.resumed_from == 17
    assert _same(_weights(full.value_function), _weights(rest.value_function))
    assert _losses(tmp_path / "full") == _losses(tmp_path / "part")
    assert load_value_function(tmp_path / "part").fingerprint() == \
        full.value_function.fingerprint()


def test_a_signal_between_the_checks_still_checkpoints(tmp_path, monkeypatch):
    """The loop reads the stop flag once per step. A signal landing between a check for the
    checkpoint and one for the stop (simulated: the flag reads unset at a step's first read and
    set afterwards) stops at a step with its checkpoint, never without one."""
    from training import loop

    class _Racy(loop._StopOnSignal):
        reads = 0

        @property
        def signal_name(self):
            type(self).reads += 1
            return "SIGINT" if type(self).reads >= 4 else None

        @signal_name.setter
        def signal_name(self, value):
            pass

    monkeypatch.setattr(loop, "_StopOnSignal", _Racy)
    system = hj_envs.make_system("dubins3d-avoid")
    cfg = TrainConfig(**dict(TINY, checkpoint_every=1000), parameterization="exact")
    with pytest.raises(loop.TrainingInterrupted) as stop:
        train(system, cfg, tmp_path / "run")
    state = json.loads((tmp_path / "run" / "state.json").read_text())
    assert state["step"] == stop.value.step  # the checkpoint of the step it stopped at


_CHILD = """
import sys, hj_envs
from training import TrainConfig, train
cfg = TrainConfig(**{cfg!r})
train(hj_envs.make_system("dubins3d-avoid"), cfg, sys.argv[1])
"""


def test_sigkill_then_resume_is_bit_identical(tmp_path):
    cfg_d = dict(TINY, steps=3000, curriculum_steps=1000, checkpoint_every=7,
                 parameterization="residual")
    cfg = TrainConfig(**cfg_d)
    run = tmp_path / "killed"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-c", _CHILD.format(cfg=cfg_d), str(run)], env=env)
    deadline = time.time() + 120
    killed_at = None
    try:
        while time.time() < deadline and proc.poll() is None:
            try:
                step = json.loads((run / "state.json").read_text())["step"]
            except (OSError, ValueError, KeyError):
                step = 0
            if step >= 40:
                os.kill(proc.pid, signal.SIGKILL)
                killed_at = step
                break
            time.sleep(0.02)
    finally:
        if proc.poll() is None and killed_at is None:
            proc.kill()
        proc.wait()
    assert killed_at is not None, "the child finished before it could be killed: enlarge steps"
    assert proc.returncode == -signal.SIGKILL
    state_step = json.loads((run / "state.json").read_text())["step"]
    assert state_step < cfg.total_steps
    stop = state_step + 30
    resumed = train(hj_envs.make_system("dubins3d-avoid"), cfg, run, resume=True, max_steps=stop)
    assert resumed.resumed_from == state_step
    straight = train(hj_envs.make_system("dubins3d-avoid"), cfg, tmp_path / "straight",
                     max_steps=stop)
    assert _same(_weights(resumed.value_function), _weights(straight.value_function))


def test_non_finite_loss_stops_and_keeps_checkpoint(tmp_path):
    system = hj_envs.make_system("dubins3d-avoid")
    calls = {"n": 0}
    real = system.hamiltonian

    def poisoned(x, p):
        calls["n"] += 1
        h = real(x, p)
        return h * float("nan") if calls["n"] > 12 else h

    system.hamiltonian = poisoned
    cfg = TrainConfig(**TINY, parameterization="exact")
    with pytest.raises(NonFiniteLossError, match="non-finite pde loss .* at step 12"):
        train(system, cfg, tmp_path / "nan")
    meta = json.loads((tmp_path / "nan" / "state.json").read_text())
    assert meta["step"] == 10
    vf = load_value_function(tmp_path / "nan")
    assert vf.metadata["train"]["step"] == 10


def test_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown preset 'fast'"):
        preset("dubins3d-avoid", "fast")
    with pytest.raises(ValueError, match="unknown system 'dubins4d'"):
        hj_envs.make_system("dubins4d")
    with pytest.raises(ValueError, match="parameterization"):
        TrainConfig(parameterization="exactly")
    with pytest.raises(ValueError, match="curriculum_steps"):
        TrainConfig(steps=10, curriculum_steps=20)
    with pytest.raises(TypeError, match="TrainConfig"):
        train(hj_envs.make_system("dubins3d-avoid"), {"width": 3}, tmp_path / "x")
    # a corrupted checkpoint is refused on resume
    system = hj_envs.make_system("dubins3d-avoid")
    cfg = TrainConfig(**TINY)
    train(system, cfg, tmp_path / "r", max_steps=10)
    f = next((tmp_path / "r").glob("state-*.safetensors"))
    f.write_bytes(f.read_bytes()[:100])
    with pytest.raises(ValueError, match="sha256"):
        train(system, cfg, tmp_path / "r", resume=True)


def test_presets_and_user_system():
    for name in ["dubins3d-avoid", "dubins3d-reach", "single-integrator",
                 "multi-vehicle-collision", "rocket-landing"]:
        assert preset(name, "paper").width == 512 and preset(name, "paper").points == 65000
        assert preset(name, "cpu").total_steps > 0
    # a user-defined system object gets the generic cpu preset and trains
    sysm = hj_envs.make_system("single-integrator", dim=3, radius=0.3)
    cfg = preset(sysm, "cpu", steps=3, curriculum_steps=1, points=64, width=8, depth=1,
                 progress=False)
    assert cfg.steps == 3


def test_cli_train_smoke(tmp_path, capsys):
    from hjr.main import main

    assert main(["train", "single-integrator", "--preset", "cpu", "--out",
                 str(tmp_path / "cli"), "--steps", "4", "--curriculum-steps", "2",
                 "--points", "64", "--width", "8", "--no-progress", "--pretrain-steps", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["steps"] == 4 and out["kind"] == "siren"
    assert main(["train", "single-integrator", "--preset", "nope", "--out",
                 str(tmp_path / "cli2")]) == 2
    assert "unknown preset 'nope'" in capsys.readouterr().err


class _Drifter(hj_envs.ControlAffineSystem):
    """A user's own (unregistered) 1-D system: x' = 0.5 + u, |u| <= 0.2, target |x| <= 0.1."""

    name = "user-drifter"
    state_names = ("x",)
    control_names = ("u",)

    def __init__(self):
        self._setup(mode="avoid", horizon=0.5, control_set=hj_envs.Box([-0.2], [0.2]),
                    domain=((-1.0,), (1.0,)))

    def drift(self, s, ops):
        return [0.5]

    def control_matrix(self, s, ops):
        return [[1.0]]

    def target_columns(self, s, ops):
        return ops.abs(s[0]) - 0.1

    def params(self):
        return {}


def test_user_defined_system_trains_and_loads(tmp_path):
    system = _Drifter()
    cfg = preset(system, "cpu", steps=6, curriculum_steps=3, points=64, width=8, depth=1,
                 checkpoint_every=3, progress=False, kink_points=8)
    res = train(system, cfg, tmp_path / "user")
    assert res.steps == 6
    with pytest.raises(ValueError, match="cannot rebuild its system"):
        load_value_function(tmp_path / "user")
    vf = load_value_function(tmp_path / "user", system=_Drifter())
    assert vf.fingerprint() == res.value_function.fingerprint()


def test_init_warm_starts_from_a_saved_model(tmp_path):
    """``init=``: step 0 holds the source weights exactly (not the seeded initialisation), the
    run is recorded, and a wrong system / shape / source is refused with a clear error."""
    system = hj_envs.make_system("dubins3d-avoid")
    cfg = TrainConfig(**TINY, parameterization="exact")
    src = train(system, cfg, tmp_path / "src")
    zero = cfg.replace(steps=0, curriculum_steps=0, pretrain_steps=0)
    start = train(system, zero, tmp_path / "start", init=tmp_path / "src")
    assert _same(_weights(start.value_function), _weights(src.value_function))
    fresh = train(system, zero, tmp_path / "fresh")
    assert not _same(_weights(fresh.value_function), _weights(src.value_function))
    record = json.loads((tmp_path / "start" / "config.json").read_text())["init"]
    assert record["sha256"] == src.value_function.fingerprint()["sha256"]
    assert load_value_function(tmp_path / "start").metadata["train"]["init"] == record
    # fine-tuning continues from there: the same steps from the source differ from a fresh run
    tune = cfg.replace(curriculum_steps=0, lr=2e-4)
    a = train(system, tune, tmp_path / "ft", init=tmp_path / "src", max_steps=12)
    b = train(system, tune, tmp_path / "scratch", max_steps=12)
    assert _losses(tmp_path / "ft") != _losses(tmp_path / "scratch")
    # resuming a warm-started run needs the same source and ends where an unbroken run ends
    whole = train(system, tune, tmp_path / "ft-whole", init=tmp_path / "src")
    rest = train(system, tune, tmp_path / "ft", init=tmp_path / "src", resume=True)
    assert rest.resumed_from == 12 and a.steps == 12 and b.steps == 12
    assert _same(_weights(rest.value_function), _weights(whole.value_function))
    with pytest.raises(ValueError, match="did not start from"):
        train(system, tune, tmp_path / "ft", init=tmp_path / "fresh", resume=True)
    with pytest.raises(ValueError, match="system"):
        train(hj_envs.make_system("dubins3d-reach"), zero, tmp_path / "x1", init=tmp_path / "src")
    with pytest.raises(ValueError, match="network"):
        train(system, zero.replace(width=24), tmp_path / "x2", init=tmp_path / "src")


def test_adaptive_points_are_the_top_residuals_and_resume_exactly(tmp_path):
    """``adaptive_points``: the kept candidates are the brute-force top-k of ``|HJB residual|``
    under the step's network; a run with them differs from one without, and a split run resumes
    bit for bit (the selection depends only on the network and the seeded candidates)."""
    from training.loop import build_value_function
    from training.losses import hjb_residual
    from training.sampling import top_residual

    system = hj_envs.make_system("dubins3d-avoid")
    cfg = TrainConfig(**TINY, parameterization="exact", adaptive_points=16,
                      adaptive_oversample=5)
    vf = build_value_function(system, cfg)
    g = torch.Generator().manual_seed(3)
    x, tau = system.sample_domain(80, g), torch.rand(80, generator=g)
    xa, ta = top_residual(system, vf, x, tau, 16)
    v, gx, gt = vf.value_gradient_dtau(x, tau)
    r = hjb_residual(system, x, v, gx, gt).abs().detach()
    order = torch.argsort(r, descending=True)[:16]
    assert torch.equal(xa, x[order]) and torch.equal(ta, tau[order])
    dropped = torch.ones(80, dtype=torch.bool)
    dropped[order] = False
    assert float(r[order].min()) >= float(r[dropped].max())
    with pytest.raises(ValueError, match="adaptive_oversample"):
        TrainConfig(**TINY, adaptive_points=4, adaptive_oversample=0)
    full = train(system, cfg, tmp_path / "full")
    train(system, cfg.replace(adaptive_points=0), tmp_path / "plain")
    assert _losses(tmp_path / "full") != _losses(tmp_path / "plain")
    train(system, cfg, tmp_path / "part", max_steps=11)
    rest = train(system, cfg, tmp_path / "part", resume=True)
    assert _same(_weights(full.value_function), _weights(rest.value_function))
    assert _losses(tmp_path / "full") == _losses(tmp_path / "part")
