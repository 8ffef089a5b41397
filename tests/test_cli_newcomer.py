"""What a newcomer meets first (issue 19, item 6): ``hjr --help`` starts in well under a second,
options are never abbreviated, errors are plain and named by the subcommand, ``--quiet`` is quiet,
no output is overwritten silently or written into the repository by default, ``hjr list`` and
``hjr verify`` name the same shipped models, and ``hjr rl`` names its TensorBoard runs by arm and
says how SB3 rounds the step count."""

from __future__ import annotations

import argparse
import ast
import importlib.util
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hjr.main import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
FIX = ROOT / "tests" / "fixtures"
HEAVY = ("torch", "gymnasium", "numpy", "matplotlib", "jax", "hj_envs", "training",
         "safety_filter")


def _heavy_modules_after(argv: list[str]) -> list[str]:
    code = ("import contextlib, io, sys\nfrom hjr.main import main\n"
            f"with contextlib.redirect_stdout(io.StringIO()):\n    main({argv!r})\n"
            f"print([m for m in {HEAVY!r} if m in sys.modules])")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.replace("'", '"'))


@pytest.mark.parametrize("argv", [["--help"], [], ["verify", "--help"], ["rl", "--help"],
                                  ["demo", "--help"], ["audit", "--help"], ["nope"]])
def test_help_and_usage_errors_import_no_heavy_module(argv):
    assert _heavy_modules_after(argv) == []


def test_hjr_help_takes_under_a_second():
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "hjr", "--help"], capture_output=True, text=True,
                           cwd=ROOT, timeout=60)
        times.append(time.perf_counter() - t0)
        assert r.returncode == 0 and "verify" in r.stdout
    assert statistics.median(times) < 1.0, times


def test_help_lists_every_command_with_its_help(capsys):
    from hjr.commands import COMMANDS

    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name, (_, help_text) in COMMANDS.items():
        assert name in out and help_text.split()[0] in out
    # the full parser registers exactly the table's commands, with the table's help
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert list(sub.choices) == list(COMMANDS)
    assert {a.dest: a.help for a in sub._choices_actions} == {n: h for n, (_, h) in COMMANDS.items()}


def test_no_parser_accepts_abbreviations():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert parser.allow_abbrev is False
    assert [n for n, p in sub.choices.items() if p.allow_abbrev] == []


@pytest.mark.parametrize("argv, hint", [
    (["train", "single-integrator", "--step", "10"], "--steps"),
    (["verify", "dubins3d-avoid", "--eps", "0.1"], "--epsilon"),
    (["demo", "--episode", "3"], "--episodes"),
])
def test_an_abbreviated_option_is_refused_by_the_subcommand(argv, hint, capsys, tmp_path,
                                                           monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.strip().splitlines()) == 1
    assert err.startswith(f"hjr {argv[0]}: error: unrecognized arguments: {argv[-2]}")
    assert f"did you mean {hint}?" in err


def test_an_unknown_option_is_named_by_the_subcommand_not_hjr(capsys):
    assert main(["list", "--bogus"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hjr list: error: unrecognized arguments: --bogus")


def test_keygen_over_an_existing_key_is_a_plain_refusal(tmp_path, capsys):
    key = tmp_path / "k.pem"
    assert main(["keygen", "--out", str(key)]) == 0
    before = key.read_bytes(), (tmp_path / "k.pub.pem").read_bytes()
    capsys.readouterr()
    assert main(["keygen", "--out", str(key)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hjr keygen: error: ") and "already exist" in err and "--force" in err
    assert "unexpected" not in err and "FileExistsError" not in err and "Errno" not in err
    assert (key.read_bytes(), (tmp_path / "k.pub.pem").read_bytes()) == before
    assert main(["keygen", "--out", str(key), "--force"]) == 0
    assert key.read_bytes() != before[0]
    # only the public half exists: refused too (it would be replaced silently)
    lone = tmp_path / "lone.pub.pem"
    lone.write_text("x")
    assert main(["keygen", "--out", str(tmp_path / "lone.pem")]) == 2
    assert "lone.pub.pem already exists" in capsys.readouterr().err and lone.read_text() == "x"


def test_demo_does_not_overwrite_its_picture(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "demo.png").write_bytes(b"mine")
    assert main(["demo"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.startswith("hjr demo: error: demo.png exists") and "--force" in err
    assert (tmp_path / "demo.png").read_bytes() == b"mine"


def test_quiet_prints_nothing_on_stdout(capsys):
    assert main(["audit", "dubins3d-avoid", "--no-rerun", "--no-progress"]) == 0
    assert "integrity intact" in capsys.readouterr().out
    assert main(["audit", "dubins3d-avoid", "--no-rerun", "--quiet"]) == 0
    assert capsys.readouterr().out == ""


def test_quiet_with_json_prints_only_the_certificate(capsys):
    rc = main(["verify", str(FIX / "dubins3d-reach-gt.npz"), "--epsilon", "0.2", "--beta", "0.1",
               "--dt", "0.05", "--dt-check-samples", "0", "--quiet", "--json"])
    out = capsys.readouterr().out
    assert rc in (0, 1)
    assert json.loads(out)["epsilon"] == 0.2  # the whole of stdout is the certificate


def test_list_and_verify_name_the_same_shipped_models(capsys, tmp_path, monkeypatch):
    from hjr.loading import shipped_models
    from safety_filter.trust.shipped import verified_names
    from training.pretrained import pretrained_names

    shipped = shipped_models()
    assert list(shipped) == pretrained_names()
    assert [n for n, v in shipped.items() if v] == verified_names()
    assert main(["list", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    listed = {r["shipped_model"]: r["shipped_model_verified"] for r in rows if r["shipped_model"]}
    assert listed == shipped
    for r in rows:
        assert r["shipped_verified_model"] == (r["shipped_model"] if r["shipped_model_verified"]
                                               else None)
    assert main(["list"]) == 0
    text = capsys.readouterr().out
    assert "env:    None" not in text
    for name, verified in shipped.items():
        assert f"model:  {name} (shipped, verified" in text if verified else \
            f"model:  {name} (shipped weights, no certificate" in text
    monkeypatch.chdir(tmp_path)
    assert main(["verify", "no-such-model"]) == 2
    err = capsys.readouterr().err
    for name in shipped:
        assert name in err
    unverified = [n for n, v in shipped.items() if not v]
    if unverified:
        assert "weights only, no certificate" in err


def test_a_model_of_an_unregistered_system_asks_for_system_in_cli_words(tmp_path, capsys):
    from hj_envs import Box, ControlAffineSystem
    from training import random_value_function, save_value_function

    class Mover(ControlAffineSystem):
        name = "test-unregistered-mover"
        state_names = ("x", "y")
        control_names = ("u", "w")

        def __init__(self, horizon: float = 0.5):
            self._setup(mode="avoid", horizon=horizon, control_set=Box([-1, -1], [1, 1]),
                        domain=((-1.0, -1.0), (1.0, 1.0)))

        def drift(self, s, ops):
            return [0.0, 0.0]

        def control_matrix(self, s, ops):
            return [[1.0, 0.0], [0.0, 1.0]]

        def target_columns(self, s, ops):
            return ops.sqrt(s[0] ** 2 + s[1] ** 2) - 0.3

        def params(self):
            return {"horizon": self.horizon}

    save_value_function(random_value_function(Mover(), width=8, depth=1, seed=0), tmp_path / "m")
    assert main(["verify", str(tmp_path / "m"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hjr verify: error: ") and "--system module:Class" in err
    assert "system=" not in err and "object" not in err


def test_rl_model_without_certificate_says_it_needs_one(capsys):
    pytest.importorskip("stable_baselines3")
    assert main(["rl", "--model", "runs/mine"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hjr rl: error: --model runs/mine is not a shipped verified model")
    assert "needs --certificate" in err and "no shipped verified model for" not in err


def test_planned_timesteps_is_what_sb3_runs():
    from safety_filter.evaluation.rl import planned_timesteps

    assert planned_timesteps("PPO", 20_000, 1) == (20_480, 2048)
    assert planned_timesteps("PPO", 20_000, 8) == (20_480, 2048)  # n_steps 256 per row
    assert planned_timesteps("PPO", 20_000, 3) == (20_460, 2046)  # n_steps 682 per row
    assert planned_timesteps("PPO", 10, 3, {"n_steps": 4}) == (12, 12)
    assert planned_timesteps("SAC", 20_001, 8) == (20_008, 8)
    assert planned_timesteps("SAC", 5, 1, {"train_freq": (2, "step")}) == (6, 2)
    assert planned_timesteps("SAC", 5, 1, {"train_freq": (1, "episode")}) == (None, None)


def test_rl_says_how_sb3_rounds_and_names_tensorboard_runs_by_arm(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    tb = importlib.util.find_spec("tensorboard") is not None
    out = tmp_path / "rl"
    assert main(["rl", "--algo", "SAC", "--timesteps", "3", "--n-envs", "2", "--no-filter",
                 "--no-progress", "--threads", "1", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "requested 3 steps, SB3 will run 4 (a multiple of train_freq x n_envs = 2" in text
    (row,) = json.loads((out / "summary.json").read_text())
    assert row["timesteps"] == 3 and row["timesteps_run"] == 4
    if tb:
        assert [p.name for p in (out / "tensorboard").iterdir()] == ["unfiltered_1"]


def test_tensorboard_is_in_the_rl_extra():
    tomllib = pytest.importorskip("tomllib")
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert any(r.startswith("tensorboard") for r in extras["rl"])


def test_benchmarks_write_outside_the_repo_and_never_over_a_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import verify_spread

    committed = (ROOT / "benchmarks" / "results" / "verify_spread.json").read_bytes()
    monkeypatch.setattr(sys, "argv", ["verify_spread.py"])
    assert verify_spread.main([]) == 0
    assert (tmp_path / "bench-results" / "verify_spread.json").is_file()
    with pytest.raises(SystemExit) as e:
        verify_spread.main([])
    assert e.value.code == 2
    assert verify_spread.main(["--force"]) == 0
    assert (ROOT / "benchmarks" / "results" / "verify_spread.json").read_bytes() == committed


def _default_values(path: Path) -> list[str]:
    tree = ast.parse(path.read_text())
    src = path.read_text()
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "add_argument":
            for kw in node.keywords:
                if kw.arg == "default":
                    out.append(ast.get_source_segment(src, kw.value) or "")
    return out


@pytest.mark.parametrize("script", sorted(p.name for p in (ROOT / "benchmarks").glob("*.py")))
def test_no_benchmark_output_defaults_into_the_repo(script):
    for value in _default_values(ROOT / "benchmarks" / script):
        if value.startswith('ROOT / "runs"'):  # refine.py's resumable run dirs (git-ignored)
            continue
        assert "results" not in value and "docs" not in value and "ROOT" not in value, \
            f"{script}: default={value}"
