"""A user's own system, defined in a module of their own, goes through the command line:
``hjr train --system mod:Cls``, ``hjr verify``, ``hjr plot`` and ``hjr ground-truth``."""

import json
import textwrap

import pytest

from hjr.main import main

MODULE = textwrap.dedent('''
    from hj_envs import Box, ControlAffineSystem


    class Pusher(ControlAffineSystem):
        """x' = u, y' = w, |u|, |w| <= 1; avoid the disk of radius r around (0.5, 0)."""

        name = "user-pusher"
        state_names = ("x", "y")
        control_names = ("u", "w")

        def __init__(self, radius: float = 0.3, horizon: float = 0.5):
            self.radius = radius
            self._setup(mode="avoid", horizon=horizon, control_set=Box([-1, -1], [1, 1]),
                        domain=((-2.0, -2.0), (2.0, 2.0)))

        def drift(self, s, ops):
            return [0.0, 0.0]

        def control_matrix(self, s, ops):
            return [[1.0, 0.0], [0.0, 1.0]]

        def target_columns(self, s, ops):
            return ops.sqrt((s[0] - 0.5) ** 2 + s[1] ** 2) - self.radius

        def params(self):
            return {"radius": self.radius, "horizon": self.horizon}
''')


def test_user_system_from_the_command_line(tmp_path, monkeypatch, capsys):
    (tmp_path / "my_pusher.py").write_text(MODULE)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    sysargs = ["--system", "my_pusher:Pusher", "--param", "radius=0.35"]
    run = tmp_path / "run"
    assert main(["train", *sysargs, "--out", str(run), "--steps", "60", "--curriculum-steps",
                 "30", "--pretrain-steps", "10", "--points", "512", "--boundary-points", "128",
                 "--width", "24", "--no-progress"]) == 0
    trained = json.loads(capsys.readouterr().out)
    assert trained["steps"] == 60 + 10 or trained["steps"] == 60
    meta = json.loads((run / "model.json").read_text())
    assert meta["system"] == {"name": "user-pusher", "mode": "avoid",
                              "params": {"radius": 0.35, "horizon": 0.5}}
    cert = tmp_path / "cert.json"
    rc = main(["verify", str(run), *sysargs, "--epsilon", "0.1", "--beta", "0.01", "--dt",
               "0.01", "--dt-check-samples", "100", "--quiet", "--out", str(cert)])
    assert rc in (0, 1)  # a 60-step model may or may not converge; the file is written either way
    assert json.loads(cert.read_text())["system"]["name"] == "user-pusher"
    # the stored spec is checked against --system: another radius is refused by name
    assert main(["verify", str(run), "--system", "my_pusher:Pusher", "--param", "radius=0.2",
                 "--quiet"]) == 2
    assert "radius" in capsys.readouterr().err
    # without --system the unregistered system cannot be rebuilt: the message says what to do
    assert main(["verify", str(run), "--quiet"]) == 2
    assert "system" in capsys.readouterr().err
    png = tmp_path / "slices.png"
    args = ["plot", "slices", "--learned", str(run), *sysargs, "--resolution", "41", "--out",
            str(png)]
    if rc == 0:
        args += ["--certificate", str(cert)]
    assert main(args) == 0, capsys.readouterr().err
    assert png.stat().st_size > 1000


def test_user_system_ground_truth(tmp_path, monkeypatch, capsys):
    pytest.importorskip("hj_reachability")
    (tmp_path / "my_pusher2.py").write_text(MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "gt.npz"
    assert main(["ground-truth", "--system", "my_pusher2:Pusher", "--grid", "31", "--times", "3",
                 "--accuracy", "low", "--no-progress", "--out", str(out)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["grid"] == [31, 31] and 0 < info["brt_node_fraction"] < 0.5
