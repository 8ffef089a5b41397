"""Every bad command line ends in one line on stderr and a non-zero exit, before any work starts;
the commands a README names work as written (shipped model names included)."""

import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from hjr.main import main

ROOT = Path(__file__).resolve().parents[1]

BAD = [
    (["rl", "no-such-env"], "unknown env 'no-such-env'"),
    (["demo", "--certify-episodes", "2"], "--certify-episodes"),
    (["demo", "--episodes", "0"], "--episodes"),
    (["demo", "--plan-check", "-1"], "--plan-check must be >= 0"),
    (["demo", "--model", "rocket-landing", "--plan-check", "2"], "applies to the avoid models"),
    (["train", "single-integrator", "--system-params", "{bad"], "not valid JSON"),
    (["train", "single-integrator", "--param", "novalue"], "KEY=VALUE"),
    (["train", "no-such-system"], "unknown system 'no-such-system'"),
    (["train", "--system", "no_such_module:Cls"], "cannot import module"),
    (["train", "--system", "hj_envs:Box"], "not a ControlAffineSystem"),
    (["train"], "which system?"),
    (["verify", "no-such-model"], "no such model"),
    (["verify", "dubins3d-avoid", "--epsilon", "0"], "--epsilon"),
    (["verify", "dubins3d-avoid", "--sign", "/nonexistent/key.pem"], "no such private key"),
    (["audit", "/nonexistent/cert.json", "--model", "dubins3d-avoid"], "no such certificate"),
    (["audit", "dubins3d-avoid", "--public-key", "/nonexistent.pem", "--no-rerun"],
     "no such public key"),
    (["ground-truth", "--out", "g.npz"], "which system?"),
    (["ground-truth", "dubins3d-avoid"], "the following arguments are required: --out"),
    (["verify"], "the following arguments are required: MODEL"),
    (["verify", "dubins3d-avoid", "--epsilon", "abc"], "invalid float value: 'abc'"),
    (["plot", "histogram", "--out", "x.png"], "needs --learned"),
    (["rl", "dubins3d-avoid", "--timesteps", "0"], "--timesteps"),
    (["rl", "dubins3d-avoid", "--model", "runs/none", "--certificate", "c.json"], "no such"),
]


@pytest.mark.parametrize("argv, needle", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_is_one_line_and_fast(argv, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    t0 = time.perf_counter()
    rc = main(argv)
    elapsed = time.perf_counter() - t0
    out, err = capsys.readouterr()
    assert rc != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"hjr {argv[0]}: "), err
    assert needle in lines[0]
    assert "Traceback" not in err and out == ""  # refused before any work printed anything
    assert elapsed < 30


def test_rl_without_the_extra_says_how_to_install():
    code = ("import sys; sys.modules['stable_baselines3'] = None\n"
            "from hjr.main import main\n"
            "sys.exit(main(['rl', 'dubins3d-avoid']))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip() == ("hjr rl: error: hjr rl needs stable-baselines3: pip install "
                                "'hj-envs[rl]'")


def test_unexpected_errors_are_one_line_too(capsys, monkeypatch):
    import hjr.commands.listing as listing

    def boom(args):
        raise RuntimeError("disk on fire\nsecond line")

    monkeypatch.setattr(listing, "_cmd_list", boom)
    from hjr.main import build_parser

    parser = build_parser()
    args = parser.parse_args(["list"])
    assert args.func is boom
    rc = main(["list"])
    err = capsys.readouterr().err
    assert rc == 1 and len(err.strip().splitlines()) == 1
    assert "RuntimeError: disk on fire; second line" in err and "HJR_DEBUG" in err


def test_filter_step_before_reset_says_reset_needed():
    from safety_filter import SafetyFilterWrapper
    from safety_filter.trust.shipped import load_verified

    vf, cert = load_verified("dubins3d-avoid")
    env = SafetyFilterWrapper(gym.make("hj_envs/Dubins3DAvoid-v0"), vf, cert)
    with pytest.raises(gym.error.ResetNeeded, match="reset"):
        env.step(np.zeros(1, dtype=np.float32))


def test_verify_takes_a_shipped_model_name(tmp_path, capsys):
    out = tmp_path / "c.json"
    rc = main(["verify", "dubins3d-avoid", "--epsilon", "0.05", "--beta", "1e-3", "--quiet",
               "--dt-check-samples", "0", "--dt", "0.01", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    from safety_filter.trust.certificate import read_certificate
    from training import load_pretrained

    cert = read_certificate(out, load_pretrained("dubins3d-avoid"))
    assert cert["certified"] and cert["extra"]["training_state"]["complete"] is True


@pytest.mark.parametrize("env, model", [("dubins3d-reach", "dubins3d-reach"),
                                        ("rocket-landing", "rocket-landing")])
def test_rl_picks_the_model_of_its_env(env, model, tmp_path, capsys, monkeypatch):
    pytest.importorskip("stable_baselines3")
    import safety_filter.evaluation.rl as rl_lib

    # PPO's rollout of 128 steps per arm instead of SB3's 2,048 (what ``--timesteps 64`` rounds
    # up to): still whole episodes on both arms (at most 50 and 100 steps), the same command path
    real = rl_lib.train_agent
    monkeypatch.setattr(rl_lib, "train_agent", lambda *a, **kw: real(
        *a, **kw, algo_kwargs={"n_steps": 128, "batch_size": 64}))
    out = tmp_path / "rl"
    rc = main(["rl", env, "--compare", "--timesteps", "64", "--quiet", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    import json

    rows = json.loads((out / "summary.json").read_text())
    assert [r["filtered"] for r in rows] == [False, True]
    assert [r["timesteps_run"] for r in rows] == [128, 128]
    for r in rows:
        d = out / r["label"]
        assert (d / "model.zip").is_file()
        lines = (d / "episodes.csv").read_text().strip().splitlines()
        assert lines[0] == "episode,return,cost,length,interventions,success,start_certified"
        assert len(lines) - 1 == r["episodes"] >= 1


def test_every_option_of_every_command_has_help_text():
    import argparse

    from hjr.main import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    missing = []
    for name, p in sub.choices.items():
        for action in p._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            if not action.help:
                missing.append(f"hjr {name} {'/'.join(action.option_strings) or action.dest}")
    assert not missing, missing
    assert set(sub.choices) >= {"list", "train", "import-reference", "verify", "audit", "keygen",
                                "sign", "ground-truth", "plot", "demo", "rl"}
