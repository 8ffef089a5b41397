"""``hjr demo`` on the reach models: the table of landings and misses, unfiltered and filtered,
with the misses split by whether the episode started inside the certified reach set."""

import gymnasium as gym
import numpy as np
import pytest

from hjr.main import main
from safety_filter.evaluation.demo import RandomAgent, ZeroAgent


def _rows(text: str) -> dict[str, dict[str, float]]:
    """The two table rows: landed, missed, deadline, off domain, missed from certified / other
    starts, intervention rate."""
    keys = ("landed", "missed", "deadline", "off_domain", "missed_certified", "missed_other",
            "interventions")
    rows = {}
    for line in text.splitlines():
        for name in ("random + filter", "random"):
            if line.startswith(name + " "):
                rows[name] = dict(zip(keys, map(float, line[len(name):].split())))
                break
    assert set(rows) == {"random", "random + filter"}, text
    return rows


def _n_certified(text: str) -> tuple[float, int, int]:
    line = next(s for s in text.splitlines() if s.startswith("starts in the certified reach set"))
    level = float(line.split("<")[1].split("}")[0])
    k, n = line.rsplit(" ", 1)[1].split("/")
    return level, int(k), int(n)


def test_hjr_demo_rocket_table_adds_up(tmp_path, capsys):
    import torch

    from safety_filter.integrations.starts import in_certified_set
    from safety_filter.trust.shipped import load_verified

    out = tmp_path / "rocket.png"
    n = 10
    assert main(["demo", "--model", "rocket-landing", "--episodes", str(n), "--out",
                 str(out)]) == 0
    text = capsys.readouterr().out
    assert "RocketLanding-v0: random agent" in text
    rows = _rows(text)
    for r in rows.values():
        assert r["landed"] + r["missed"] == n
        assert r["deadline"] + r["off_domain"] == r["missed"]
        assert r["missed_certified"] + r["missed_other"] == r["missed"]
    assert rows["random"]["interventions"] == 0.0  # no filter, no intervention
    # the start classification agrees with an independent one of the task's starts (seeds 0..n-1)
    level, k, total = _n_certified(text)
    assert total == n
    torch.set_num_threads(1)
    vf, _ = load_verified("rocket-landing")
    env = gym.make("hj_envs/RocketLanding-v0")
    starts = []
    for i in range(n):
        env.reset(seed=i)
        starts.append(env.unwrapped.state)
    assert int(in_certified_set(vf, level, np.array(starts)).sum()) == k
    assert out.stat().st_size > 10_000


def test_hjr_demo_reach_filter_never_misses_from_certified_starts(capsys):
    # the filter's promise: from a start in the certified reach set, the goal in time
    assert main(["demo", "--model", "dubins3d-reach", "--episodes", "10", "--starts", "certified",
                 "--out", ""]) == 0
    text = capsys.readouterr().out
    _, k, n = _n_certified(text)
    assert k == n == 10  # every start drawn from the certified set is classified inside it
    rows = _rows(text)
    assert rows["random + filter"]["missed_certified"] == 0
    assert rows["random + filter"]["landed"] == 10
    assert "filtered misses from certified starts: 0/10" in text
    assert "upper bound on that miss rate" in text


@pytest.mark.parametrize("opt", [["--agent", "zero"], ["--starts", "certified"]])
def test_reach_options_are_refused_on_avoid_models(opt, capsys):
    assert main(["demo", "--model", "dubins3d-avoid", *opt]) == 2
    assert "applies to the reach models" in capsys.readouterr().err


def test_reach_agents():
    space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
    a = RandomAgent(space, 0)
    first = [a(None) for _ in range(5)]
    a.reset(0)
    assert np.array_equal(np.array(first), np.array([a(None) for _ in range(5)]))
    a.reset(1)
    assert not np.array_equal(np.array(first), np.array([a(None) for _ in range(5)]))
    assert np.all(np.abs(first) <= 1.0)
    assert np.array_equal(ZeroAgent(space)(None), np.zeros(2, dtype=np.float32))
