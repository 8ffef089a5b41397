"""The shipped verified model: its certificate is bound to the shipped weights, and ``hjr demo``
shows the filter removing every collision of the greedy agent."""

import json

import pytest

from hjr.main import main
from safety_filter.trust.shipped import load_verified, verified_names
from safety_filter.verification.scenario import confirm_plan


def test_shipped_certificates_bind_to_shipped_weights():
    names = verified_names()
    assert "dubins3d-avoid" in names
    for name in names:
        vf, cert = load_verified(name)  # raises if the weights changed after verification
        assert cert["certified"] and cert["epsilon"] <= 1e-3 and cert["beta"] <= 1e-16
        assert cert["confidence_bound"] <= cert["beta"]
        if cert.get("method", "paper") == "paper":
            assert cert["n_samples"] >= 75683
        else:  # the pilot method's confirming test: the exact binomial N of its plan
            plan = confirm_plan(cert["epsilon"], cert["beta"], cert["robust_k"],
                                cert["max_iterations"], cert["confirm"]["slack"])
            assert cert["n_samples"] >= plan.n and plan.bound <= cert["beta"]


def test_unknown_verified_model():
    with pytest.raises(ValueError, match="no shipped verified model"):
        load_verified("dubins9d")


def test_hjr_demo(tmp_path, capsys):
    out = tmp_path / "demo.png"
    assert main(["demo", "--episodes", "3", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    rows = {line.split()[0] + (" +" if "+ filter" in line else ""): line.split()
            for line in text.splitlines() if line.startswith("greedy")}
    assert float(rows["greedy"][1]) == 1.0          # greedy: every episode collides
    assert float(rows["greedy +"][3]) == 0.0        # filtered: none does
    assert out.stat().st_size > 10_000


def test_hjr_list_json(capsys):
    assert main(["list", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert {r["system"] for r in rows} >= {"dubins3d-avoid", "dubins3d-reach",
                                            "multi-vehicle-collision", "rocket-landing"}
    assert next(r for r in rows if r["system"] == "dubins3d-avoid")["env_id"] == \
        "hj_envs/Dubins3DAvoid-v0"


def test_hjr_demo_certifies_the_filtered_agent_per_episode(capsys):
    assert main(["demo", "--episodes", "1", "--out", "", "--certify-episodes", "0.2",
                 "--beta", "0.01"]) == 0
    text = capsys.readouterr().out
    line = next(s for s in text.splitlines() if s.startswith("episode certificate"))
    # N = ceil(ln 0.01 / ln 0.8) = 21 episodes, none fails: bound 1 - 0.01^(1/21) = 0.197
    assert "0 failures in 21 episodes" in line and "at most 0.197" in line
    assert "Certified at epsilon = 0.2" in line


@pytest.mark.parametrize("model", ["air3d", "dubins3d-avoid-wind"])
def test_hjr_demo_games_split_failures_by_certified_start(model, capsys):
    """The games' demo: the greedy agent (the evader at its waypoint, the windy car at its goal)
    fails bare; behind the filter no episode that starts in the certified set fails, and the
    counts on the split line add up to the table's."""
    import re

    n = 12
    assert main(["demo", "--model", model, "--episodes", str(n), "--out", ""]) == 0
    text = capsys.readouterr().out
    rows = {line.split()[0] + (" +" if "+ filter" in line else ""): line.split()
            for line in text.splitlines() if line.startswith("greedy")}
    assert float(rows["greedy"][1]) >= 0.5
    m = re.search(r"certified set \{V\(x, T\) > [-+.\d]+\}: (\d+)/(\d+); failures from them: "
                  r"(\d+) unfiltered, (\d+) filtered", text)
    assert m, text
    n_in, total, f_raw, f_filt = map(int, m.groups())
    assert total == n and f_filt == 0 and n_in >= 1
    assert f_raw <= n_in and f_raw <= round(float(rows["greedy"][1]) * n)


@pytest.mark.parametrize("model, agent", [("cartpole", "LQR set-point tracker"),
                                          ("quadrotor2d", "PD goal tracker"),
                                          ("quadrotor2d-wind", "PD goal tracker")])
def test_hjr_demo_on_the_classics(model, agent, capsys):
    """The shipped classics in ``hjr demo``: the task's greedy agent (the cart-pole's LQR tracker
    tips the pole, the quadrotor's PD tracker flies through the obstacle, calm or in a random
    gust) fails its first
    episode, and the same agent behind the filter finishes it."""
    assert main(["demo", "--model", model, "--episodes", "1", "--out", ""]) == 0
    text = capsys.readouterr().out
    assert agent in text
    rows = {line.split()[0] + (" +" if "+ filter" in line else ""): line.split()
            for line in text.splitlines() if line.startswith("greedy")}
    assert float(rows["greedy"][1]) == 1.0          # failure rate, bare
    assert float(rows["greedy +"][3]) == 0.0        # failure rate, behind the filter
