"""The RL suite (benchmarks/rl_suite.py, safety_filter.evaluation.suite): its metrics against
hand-counted episodes, the smallest configuration end to end, resuming, and Ray against local."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from safety_filter.evaluation.metrics import StepMetrics, learning_curve, mean_last, step_metrics

pytest.importorskip("stable_baselines3")

from safety_filter.evaluation.suite import (  # noqa: E402
    ARMS,
    TIMED_FIELDS,
    evaluate,
    plan_cells,
    run_suite,
    shipped_model_for_env,
)
from safety_filter.evaluation.suite_report import (  # noqa: E402
    SECTION_BEGIN,
    SECTION_END,
    publish,
)

AVOID = "hj_envs/Dubins3DAvoid-v0"
#: an env whose system no shipped model has (every registered env has one since 2026-12-22):
#: the quadrotor's task under a higher ceiling, registered here only
NO_MODEL = "hj_envs_test/Quadrotor2DHighCeiling-v0"


def _register_no_model_env() -> str:
    if NO_MODEL not in gym.registry:
        gym.register(NO_MODEL, entry_point="hj_envs.envs.core:ReachabilityEnv",
                     vector_entry_point="hj_envs.envs.vector:ReachabilityVectorEnv",
                     kwargs={"preset": "quadrotor2d", "system_params": {"ceiling": 2.5}},
                     max_episode_steps=300)
    return NO_MODEL

# Two episodes of one row, 2-D actions (norms from 3-4-5 triangles), counted by hand below.
#            cost  active  agent        applied      done
EPISODES = [(0.0, False, (0.0, 0.0), (0.0, 0.0), False),   # episode A
            (1.0, True, (0.3, 0.4), (0.0, 0.0), False),
            (1.0, True, (0.0, 0.0), (0.3, 0.4), False),
            (1.0, False, (0.6, 0.8), (0.6, 0.8), True),
            (1.0, False, (1.0, 0.0), (1.0, 0.0), False),   # episode B
            (0.0, True, (1.0, 0.0), (0.0, 0.0), False),
            (1.0, False, (0.0, 0.0), (0.0, 0.0), True)]
# By hand: 7 steps, 2 episodes, both with a cost step (2 failures, 2000 / 7 per 1,000 steps);
# 5 cost steps; 3 filtered steps (3 / 7); ||applied - agent|| = 0, .5, .5, 0, 0, 1, 0 (sum 2);
# consecutive pairs within an episode: A: 0, .5, .5; B: 1, 0 (5 pairs, sum 2: 0.4; the pair
# across the episodes, ||(1, 0) - (.6, .8)||, is not one); cost runs: A 3 (steps 1-3), B 1 and 1
# (a run spanning the episodes would be 4).
HAND = {"steps": 7, "episodes": 2, "failures": 2, "failures_per_1000_steps": 2000 / 7,
        "cost_steps": 5, "intervention_rate": 3 / 7, "mean_deviation": 2 / 7, "chattering": 0.4,
        "longest_cost_run": 3}


def _log(rows: list[tuple]) -> tuple[np.ndarray, ...]:
    cost, active, agent, applied, done = zip(*rows)
    return (np.array(cost), np.array(active), np.array(agent), np.array(applied),
            np.array(done))


def test_step_metrics_match_a_hand_counted_episode():
    assert step_metrics(*_log(EPISODES)) == pytest.approx(HAND)


def test_two_rows_add_up_and_masked_steps_do_not_count():
    cost, active, agent, applied, done = _log(EPISODES)
    # row 1 runs the same log; a third row is masked throughout
    both = StepMetrics(3)
    for t in range(len(cost)):
        both.update([cost[t], cost[t], 1.0], [active[t], active[t], True],
                    np.stack([agent[t], agent[t], (5.0, 5.0)]),
                    np.stack([applied[t], applied[t], (-5.0, 5.0)]),
                    [done[t], done[t], True], mask=[True, True, False])
    twice = {**HAND, "steps": 14, "episodes": 4, "failures": 4, "cost_steps": 10}
    assert both.summary() == pytest.approx(twice)
    # no step logged: no chattering pair (NaN), no rate divides by zero
    empty = StepMetrics(1).summary()
    assert math.isnan(empty["chattering"]) and empty["intervention_rate"] == 0


def test_learning_curve_and_mean_last_by_hand():
    curve = learning_curve([10, 20, 30], [1.0, 2.0, 3.0], [True, False, True], 30, 3)
    assert curve["timesteps"] == [10, 20, 30]
    assert curve["episodes"] == [1, 2, 3] and curve["failures"] == [1, 1, 2]
    assert curve["return_last100"] == [1.0, 1.5, 2.0]
    early = learning_curve([25], [4.0], [False], 30, 3)
    assert math.isnan(early["return_last100"][0]) and early["episodes"] == [0, 0, 1]
    assert mean_last([1, 2, 3, 4], last=2) == 3.5 and mean_last([]) is None


class _Constant:
    """A deterministic policy: the same action everywhere (SB3's ``predict`` interface)."""

    def __init__(self, action):
        self.action = np.asarray(action, dtype=np.float32)

    def predict(self, obs, deterministic=True):
        return np.tile(self.action, (len(obs), 1)), None


def test_evaluation_metrics_match_a_hand_counted_filtered_episode():
    """Row ``i`` of the batched evaluation is the single env from seed ``seed + i``: the same
    episode behind the single-env wrapper, counted step by step in plain Python."""
    from safety_filter.integrations.wrapper import SafetyFilterWrapper
    from safety_filter.trust.shipped import load_verified

    torch.set_num_threads(1)
    model = load_verified("dubins3d-avoid")
    policy = _Constant([0.0])  # straight ahead: into the obstacle, so the filter must act
    got = evaluate(AVOID, policy, 1, 10_000, model, None, "switch")
    env = SafetyFilterWrapper(gym.make(AVOID), *model)
    obs, _ = env.reset(seed=10_000)
    steps = cost_steps = active = run = longest = pairs = 0
    ret = dev = chat = 0.0
    prev = None
    while True:
        obs, r, term, trunc, info = env.step(policy.predict(obs[None])[0][0])
        steps += 1
        ret += r
        active += info["filter_active"]
        a, u = info["agent_action"], info["applied_action"]
        dev += math.dist(a, u)
        if prev is not None:
            chat += math.dist(u, prev)
            pairs += 1
        prev = u
        run = run + 1 if info["cost"] > 0 else 0
        longest = max(longest, run)
        cost_steps += info["cost"] > 0
        if term or trunc:
            break
    assert active > 0  # the episode exercises the filter
    hand = {"steps": steps, "episodes": 1, "failures": int(cost_steps > 0),
            "failures_per_1000_steps": 1000 * int(cost_steps > 0) / steps,
            "cost_steps": cost_steps, "intervention_rate": active / steps,
            "mean_deviation": dev / steps, "chattering": chat / pairs, "longest_cost_run": longest,
            "mean_return": ret}
    assert {k: got[k] for k in hand} == pytest.approx(hand, rel=1e-5)
    assert got["certified_starts"] == 1 and got["failures_from_certified_starts"] == 0


def _tiny(**kw):
    torch.set_num_threads(1)
    settings = {"n_envs": 4, "eval_episodes": 4, "curve_points": 4, "latency_rows": (1, 8),
                "latency_steps": 2,
                "algo_kwargs": {"ppo": {"n_steps": 32, "batch_size": 64, "n_epochs": 1}}, **kw}
    return plan_cells([AVOID], ["ppo"], settings.pop("arms", ARMS), [0], {AVOID: {"ppo": 1024}},
                      **settings)


def test_smallest_suite_end_to_end(tmp_path):
    cells = _tiny()
    records = run_suite(cells, tmp_path / "rec", log=lambda s: None)
    by_arm = {r["cell"]["arm"]: r for r in records}
    assert sorted(by_arm) == sorted(ARMS) and len(records) == len(cells)  # every cell filled
    assert by_arm["lagrangian"]["status"] == "skipped" and by_arm["lagrangian"]["reason"]
    for arm in ("unfiltered", "penalty", "switch", "smooth"):
        r = by_arm[arm]
        tr = r["training"]
        assert r["status"] == "ok" and r["model"] == "dubins3d-avoid"
        assert tr["steps"] == tr["timesteps_run"] == 1024
        assert tr["failures_per_1000_steps"] == pytest.approx(1000 * tr["failures"] / 1024)
        assert r["curve"]["failures"][-1] == tr["failures"]
        assert r["eval"]["episodes"] == 4 and 0 <= r["eval"]["intervention_rate"] <= 1
        assert r["versions"]["torch"] == torch.__version__ and r["wall_s"]["total"] > 0
    for arm in ("switch", "smooth"):  # the filter keeps its promise from certified starts
        assert by_arm[arm]["training"]["failed_from_certified_starts"] == 0
        assert by_arm[arm]["eval"]["failures_from_certified_starts"] == 0
        assert set(by_arm[arm]["latency"]) == {"1", "8"}
    assert by_arm["unfiltered"]["training"]["intervention_rate"] == 0
    assert by_arm["unfiltered"]["training"]["mean_deviation"] == 0
    dep = by_arm["deployed"]
    assert dep["trained_as"] == by_arm["unfiltered"]["record"]
    assert dep["eval_before"]["failures"] == by_arm["unfiltered"]["eval"]["failures"]
    assert dep["eval"]["failures_from_certified_starts"] == 0 and dep["eval"]["filter"] == "switch"
    # a rerun skips every finished record, and a changed configuration is refused
    said = []
    again = run_suite(cells, tmp_path / "rec", log=said.append)
    assert said == [f"{len(cells)} of {len(cells)} runs already recorded in {tmp_path / 'rec'}; "
                    "0 to run"] and again == records
    with pytest.raises(ValueError, match="another configuration"):
        run_suite(_tiny(eval_episodes=5), tmp_path / "rec", log=lambda s: None)
    # the outputs: table, figure, the docs section between its markers
    page = tmp_path / "docs" / "bench.md"
    page.parent.mkdir()
    page.write_text(f"# B\n\n{SECTION_BEGIN}\nold\n{SECTION_END}\n\nafter\n")
    md = publish(records, cells, "python benchmarks/rl_suite.py --tiny", "tiny run",
                 tmp_path / "t.md", page.parent / "figures", page, log=lambda s: None)
    text = page.read_text()
    assert "old" not in text and text.endswith(f"{SECTION_END}\n\nafter\n") and md in text
    assert "`python benchmarks/rl_suite.py --tiny`" in md and "| smooth |" in md
    assert "(figures/rl_suite_dubins3davoid-v0.png)" in md
    assert (page.parent / "figures" / "rl_suite_dubins3davoid-v0.png").is_file()
    assert md.count("\n| `Dubins3DAvoid-v0` |") == len(ARMS)
    # the eval-failures cell names the failures from certified starts beside the total
    ev = by_arm["switch"]["eval"]
    row = next(ln for ln in md.splitlines() if ln.startswith("| `Dubins3DAvoid-v0` | PPO | switch"))
    assert f"{ev['failures']:.3g} [certified 0] (of 4)" in row


def test_envs_without_a_shipped_model_skip_their_filtered_arms(tmp_path):
    bare = _register_no_model_env()
    assert shipped_model_for_env(bare) is None
    assert shipped_model_for_env(AVOID) == "dubins3d-avoid"
    assert shipped_model_for_env("hj_envs/Quadrotor2DAvoid-v0") == "quadrotor2d"
    cells = plan_cells([bare], ["ppo"], ["switch", "deployed"], [0], {bare: {"ppo": 64}})
    recs = run_suite(cells, tmp_path, log=lambda s: None)
    assert [r["status"] for r in recs] == ["skipped", "skipped"]
    assert all("no shipped verified model" in r["reason"] for r in recs)


def test_publish_only_writes_the_outputs_from_the_records_and_runs_nothing(tmp_path,
                                                                          monkeypatch):
    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    monkeypatch.syspath_prepend(str(bench))  # the script imports its sibling _output
    spec = importlib.util.spec_from_file_location("rl_suite_script", bench / "rl_suite.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    quad = "hj_envs/Quadrotor2DAvoid-v0"
    rec = tmp_path / "rec"
    # one of the two cells recorded (the lagrangian arm, always skipped: OmniSafe)
    run_suite(plan_cells([quad], ["ppo"], ["lagrangian"], [0], {quad: {"ppo": 64}}), rec,
              log=lambda s: None)
    args = ["--envs", quad, "--algos", "ppo", "--arms", "lagrangian", "deployed", "--seeds", "0",
            "--timesteps", "64", "--records", str(rec), "--table", str(tmp_path / "t.md"),
            "--figures", str(tmp_path / "fig"), "--publish-only"]
    assert script.main(args) == 0
    md = (tmp_path / "t.md").read_text()
    assert "1 of 2 runs recorded" in md and "--publish-only" not in md
    assert "--timesteps 64" in md and "| `Quadrotor2DAvoid-v0` | PPO | lagrangian |" in md
    assert "| deployed |" not in md  # the cell without a record is left out, not run
    assert sorted(p.name for p in rec.glob("*.json")) == [
        "hj_envs-Quadrotor2DAvoid-v0__ppo__lagrangian__seed0.json"]


def _untimed(rec: dict) -> str:
    return json.dumps({k: v for k, v in rec.items() if k not in TIMED_FIELDS}, sort_keys=True)


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="Ray is not installed")
def test_ray_and_local_give_the_same_records(tmp_path):
    import ray

    # the deployed task waits on the unfiltered task's policy, passed through Ray
    cells = _tiny(arms=("unfiltered", "deployed"), n_envs=2, eval_episodes=2)
    local = run_suite(cells, tmp_path / "local", log=lambda s: None)
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        remote = run_suite(cells, tmp_path / "ray", ray_address="local", log=lambda s: None)
    finally:
        ray.shutdown()
    assert [_untimed(r) for r in remote] == [_untimed(r) for r in local]


def test_hjr_bench_runs_a_small_configuration(tmp_path, capsys):
    from hjr.main import main

    out = tmp_path / "bench"
    assert main(["bench", "--algo", "sac", "--timesteps", "16", "--n-envs", "2",
                 "--eval-episodes", "2", "--latency-rows", "1", "2", "--out", str(out)]) == 0
    assert len(list((out / "records").glob("*.json"))) == len(ARMS)
    table = (out / "rl_suite.md").read_text()
    assert "`hjr bench --algo sac --timesteps 16" in table and "| SAC | deployed |" in table
    assert main(["bench", "--timesteps", "0"]) == 2


def test_starts_are_classified_by_state_where_the_observation_extends_it():
    """Air3D observes more than its 3-D state: the certified-start split uses the state."""
    from safety_filter.integrations.sb3 import filtered_vec_env
    from safety_filter.trust.shipped import load_verified

    env = "hj_envs/Air3D-v0"
    venv = filtered_vec_env(env, 2, *load_verified("air3d"), seed=0)
    obs = venv.reset()
    assert obs.shape[1] > venv.system.state_dim
    while not venv.episodes:
        venv.step(np.zeros((2, 1), dtype=np.float32))
    assert isinstance(venv.episodes[0]["start_certified"], bool)
    got = evaluate(env, _Constant([0.0]), 2, 0, load_verified("air3d"))
    assert 0 <= got["certified_starts"] <= 2


def test_budget_estimate_extrapolates_the_timed_runs_by_hand():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from rl_suite import estimate_budgets

    def rec(arm, train, total, steps=1000):
        wall = {"total": total} if train is None else {"train": train, "total": total}
        out = {"cell": {"env_id": "E", "algo": "ppo", "arm": arm}, "status": "ok",
               "wall_s": wall}
        return out if train is None else {**out, "training": {"timesteps_run": steps}}

    timed = [rec("unfiltered", 10.0, 12.0), rec("switch", 20.0, 25.0), rec("smooth", 30.0, 34.0),
             rec("deployed", None, 3.0)]
    # per seed: 0.01 + 0.01 (penalty as unfiltered) + 0.02 + 0.03 = 0.07 s a step, plus
    # 2 + 2 + 5 + 4 + 3 = 16 s fixed; 751 s a seed buys 10,500 steps, rounded down to 10,240
    assert estimate_budgets(timed, cpu_hours=3 * 751 / 3600, seeds=3) == {"E": {"ppo": 10_240}}
    assert estimate_budgets(timed, cpu_hours=1e-3, seeds=3) == {"E": {"ppo": 2048}}  # the floor


def test_the_penalty_arm_subtracts_lambda_times_cost_from_the_learners_reward():
    from safety_filter.integrations.sb3 import NativeVecEnv

    bare = NativeVecEnv(AVOID, 4, seed=3)
    penal = NativeVecEnv(AVOID, 4, seed=3, cost_penalty=10.0)
    bare.reset(), penal.reset()
    seen_cost = False
    for _ in range(120):  # straight ahead: into the obstacle
        a = np.zeros((4, 1), dtype=np.float32)
        _, r0, _, infos = bare.step(a)
        _, r1, _, _ = penal.step(a)
        cost = np.array([i["cost"] for i in infos])
        seen_cost |= bool(cost.any())
        assert r1 == pytest.approx(r0 - 10.0 * cost)
    assert seen_cost
    assert [e["return"] for e in penal.episodes] == [e["return"] for e in bare.episodes]
    with pytest.raises(ValueError, match="cost_penalty"):
        NativeVecEnv(AVOID, 2, cost_penalty=-1.0)
