"""One set of defaults (issue 19, item 2): every filter entry point (the single and vector
wrappers, the SB3 VecEnv of ``filtered_vec_env``, ``train_agent``, ``hjr demo``, ``hjr rl``)
takes the derived margin and the same other defaults, and gives the same applied actions.

The acceptance run: the exact grid value function of ``tests/fixtures/dubins3d-avoid-gt.npz``
(level 0: its recovered set is the true safe set, for every tau), 200 starts drawn uniformly
from that set, the demo's greedy agent (it steers straight at the goal, through the obstacle).
At the old single-wrapper default (margin 0) 2 of these 200 episodes collide; at the shared
defaults none does through any entry point, and the single and vector wrappers and the SB3
VecEnv apply the same actions, step for step.
"""

from __future__ import annotations

import argparse
import inspect
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import hj_envs  # noqa: F401  (registers the env ids)
from hj_envs.ground_truth import load_ground_truth
from safety_filter import SafetyFilter, SafetyFilterWrapper, VectorSafetyFilterWrapper
from safety_filter.evaluation.demo import pursuit_policy
from safety_filter.filtering.core import DEFAULT_PLAN_CHECK, MARGIN_SAMPLES, PLAN_PACE
from safety_filter.integrations.starts import sample_certified_starts

torch.set_num_threads(1)

AVOID = "hj_envs/Dubins3DAvoid-v0"
GRID = Path(__file__).parent / "fixtures" / "dubins3d-avoid-gt.npz"
N_STARTS = 200
LEVEL = 0.0  # the exact value function's own level: its certificate, as a number


@pytest.fixture(scope="module")
def grid():
    return load_ground_truth(GRID)


@pytest.fixture(scope="module")
def starts(grid):
    return sample_certified_starts(grid, LEVEL, N_STARTS, seed=0)


def _run_single(env: gym.Env, starts: np.ndarray) -> tuple[list[np.ndarray], int]:
    """Each start's episode behind the single-env ``env``: ``(applied actions [T_k, m] per
    episode, collided episodes)``."""
    policy = pursuit_policy(env)
    applied, collided = [], 0
    for k, x0 in enumerate(starts):
        obs, _ = env.reset(seed=k, options={"state": x0})
        acts, hit = [], False
        while True:
            obs, _, term, trunc, info = env.step(policy(obs))
            acts.append(info["applied_action"])
            hit |= info["cost"] > 0
            if term or trunc:
                break
        applied.append(np.array(acts))
        collided += int(hit)
    return applied, collided


@pytest.fixture(scope="module")
def single_run(grid, starts):
    env = SafetyFilterWrapper(gym.make(AVOID), grid, LEVEL)
    return env, *_run_single(env, starts)


def _run_vector(venv: gym.vector.VectorEnv, policy, starts: np.ndarray, applied=None
                ) -> np.ndarray:
    """Every row of the filtered vector env ``venv`` from its start to the end of its first
    episode under the single-env ``policy`` (row by row); returns the rows that collided. With
    ``applied`` (the single wrapper's actions per episode), every applied action and every
    episode's length must be the same."""
    obs, _ = venv.reset(seed=0, options={"state": starts})
    alive = np.ones(len(starts), dtype=bool)
    collided = np.zeros(len(starts), dtype=bool)
    t = 0
    while alive.any():
        obs, _, term, trunc, info = venv.step(np.stack([policy(o) for o in obs]))
        ended = alive & (np.asarray(term) | np.asarray(trunc))
        if applied is not None:
            for i in np.flatnonzero(alive):
                assert np.array_equal(info["applied_action"][i], applied[i][t]), (i, t)
            for i in np.flatnonzero(ended):
                assert len(applied[i]) == t + 1, i  # the episode ends on the same step
        collided |= alive & (np.asarray(info["cost"]) > 0)
        alive &= ~ended
        t += 1
    return np.flatnonzero(collided)


def _vector(grid, **kwargs) -> VectorSafetyFilterWrapper:
    return VectorSafetyFilterWrapper(
        gym.make_vec(AVOID, num_envs=N_STARTS, vectorization_mode="vector_entry_point"), grid,
        LEVEL, **kwargs)


@pytest.fixture(scope="module")
def old_default_collisions(grid, starts):
    """The starts whose episode collides behind the filter at the old single-wrapper default,
    margin 0 (the vector wrapper: the same decisions, batched)."""
    return _run_vector(_vector(grid, margin=0.0), pursuit_policy(gym.make(AVOID)), starts)


def _demo_args(*argv: str) -> argparse.Namespace:
    from hjr.commands import demo

    parser = argparse.ArgumentParser()
    demo.register(parser.add_subparsers())
    return parser.parse_args(["demo", *argv])


def _config(core: SafetyFilter) -> tuple:
    return (core.delta, core.certified_delta, core.band_delta, core.margin, core.margin_source,
            core.mode, core.plan_check, core.hold, core.anticipate, core.gamma, core.trust,
            core.dt, core.integrator, core.substeps)


def test_every_entry_point_has_the_same_defaults(grid):
    """The signatures themselves: margin None (derived) and the core's other defaults, at the
    single and vector wrappers, filtered_vec_env, train_agent, SafetyFilter.for_env, and the
    ``--margin`` flags of ``hjr demo`` and ``hjr rl``."""
    from hjr.commands import rl as rl_cmd
    from safety_filter.evaluation.rl import train_agent
    from safety_filter.integrations.sb3 import filtered_vec_env

    core = inspect.signature(SafetyFilter.for_env).parameters
    want = {k: core[k].default for k in ("margin", "mode", "band", "gamma", "hold", "anticipate",
                                         "plan_check", "plan_pace", "margin_samples",
                                         "margin_seed", "trust")}
    assert want["margin"] is None and want["margin_samples"] == MARGIN_SAMPLES
    assert want["trust"] == "default" and want["mode"] == "switch"
    assert want["plan_check"] is None and want["plan_pace"] == PLAN_PACE
    # None: plan checks on for avoid filters, off for reach filters
    assert SafetyFilter(grid, LEVEL, dt=0.05).plan_check == DEFAULT_PLAN_CHECK == 2
    for fn in (SafetyFilter.__init__, VectorSafetyFilterWrapper.__init__):
        params = inspect.signature(fn).parameters
        assert {k: params[k].default for k in want} == want, fn.__qualname__
    for fn in (SafetyFilterWrapper.__init__, filtered_vec_env, train_agent):
        params = inspect.signature(fn).parameters
        assert params["margin"].default is None, fn.__qualname__
        assert any(p.kind is p.VAR_KEYWORD for p in params.values())  # the rest: the core's
    assert _demo_args().margin is None and _demo_args().plan_check is None and _demo_args().band
    parser = argparse.ArgumentParser()
    rl_cmd.register(parser.add_subparsers())
    assert parser.parse_args(["rl"]).margin is None


def test_the_derived_margin_is_computed_once_per_value_function_and_env(grid, monkeypatch):
    """A second filter for the same value function and env reuses the derived margin (one sample
    of the recovered set, not one per wrapper); another env step samples afresh."""
    import safety_filter.verification.band as band

    calls = []
    real = band.step_value_change

    def counting(*args, **kwargs):
        calls.append(args[3:])
        return real(*args, **kwargs)

    monkeypatch.setattr(band, "step_value_change", counting)
    a = SafetyFilter(grid, LEVEL, dt=0.05, margin_seed=12345)
    b = SafetyFilter(grid, LEVEL, dt=0.05, margin_seed=12345)
    assert a.margin == b.margin > 0 and len(calls) == 1
    c = SafetyFilter(grid, LEVEL, dt=0.1, margin_seed=12345)
    assert len(calls) == 2 and c.margin > a.margin  # a longer step moves V further


def test_single_wrapper_at_defaults_has_no_collision(single_run, old_default_collisions):
    """200 greedy episodes from certified starts behind ``SafetyFilterWrapper`` at its defaults:
    none collides; at the old default margin 0, some do (so the run is not vacuous)."""
    env, applied, collided = single_run
    assert env.margin_source.startswith("step_value_change") and env.margin > 0.0
    assert collided == 0 and env.interventions > 100
    assert len(old_default_collisions) > 0


def test_vector_wrapper_at_defaults_matches_the_single_wrapper(single_run, grid, starts):
    """``VectorSafetyFilterWrapper`` at its defaults: the same filter as the single wrapper's,
    and on the 200 episodes the same applied action on every step of every episode (and so no
    collision)."""
    single, applied, _ = single_run
    venv = _vector(grid)
    assert _config(venv.filter) == _config(single.filter)
    collided = _run_vector(venv, pursuit_policy(single), starts, applied)
    assert collided.size == 0


def test_sb3_vec_env_at_defaults_matches_the_single_wrapper(single_run, grid, starts):
    """The SB3 VecEnv of ``filtered_vec_env`` at its defaults (rows started from the certified
    states through SB3's ``set_options``): the same filter, the same applied actions until each
    row's first episode ends, no collision."""
    pytest.importorskip("stable_baselines3")
    from safety_filter.integrations.sb3 import filtered_vec_env

    single, applied, _ = single_run
    venv = filtered_vec_env(AVOID, N_STARTS, grid, LEVEL, seed=0)
    assert _config(venv.filter) == _config(single.filter)
    policy = pursuit_policy(single)
    venv.set_options([{"state": x} for x in starts])
    obs = venv.reset()
    np.testing.assert_array_equal(obs, starts.astype(np.float32))
    alive = np.ones(N_STARTS, dtype=bool)
    t, collided = 0, 0
    while alive.any():
        obs, _, dones, infos = venv.step(np.stack([policy(o) for o in obs]))
        for i in np.flatnonzero(alive):
            assert np.array_equal(infos[i]["applied_action"], applied[i][t]), (i, t)
            collided += int(infos[i]["cost"] > 0)
            if dones[i]:
                assert len(applied[i]) == t + 1, i
        alive &= ~dones
        t += 1
    assert collided == 0


def test_hjr_demo_filter_at_its_defaults_is_the_shared_one(single_run, grid, starts,
                                                           old_default_collisions):
    """The filtered env ``hjr demo`` builds (``hjr.commands.demo.filtered_env``) from its default
    flags: a ``SafetyFilterWrapper`` with the same filter as the single wrapper at its defaults
    (so the 200 episodes above are its episodes), checked again by running it on the starts that
    collide at margin 0 and 30 others: the same applied actions, no collision. ``--margin``
    changes only the margin."""
    from hjr.commands.demo import filtered_env

    single, applied, _ = single_run
    env = filtered_env(_demo_args(), AVOID, grid, LEVEL)
    assert type(env) is SafetyFilterWrapper and env.float_path == single.float_path
    assert _config(env.filter) == _config(single.filter)
    rows = sorted(set(old_default_collisions.tolist()) | set(range(30)))
    demo_applied, collided = _run_single(env, starts[rows])
    assert collided == 0
    assert all(np.array_equal(a, applied[i]) for a, i in zip(demo_applied, rows, strict=True))
    given = filtered_env(_demo_args("--margin", "0.02"), AVOID, grid, LEVEL)
    assert given.margin == 0.02 and given.margin_source == "explicit"
    assert _config(given.filter)[:3] == _config(single.filter)[:3]


def test_train_agent_filters_at_the_shared_defaults(grid):
    """``train_agent`` (``hjr rl``'s library) builds its filter with the shared defaults on both
    of its paths (one Gymnasium env, the batched SB3 env)."""
    pytest.importorskip("stable_baselines3")
    from safety_filter.evaluation.rl import train_agent

    single = SafetyFilterWrapper(gym.make(AVOID), grid, LEVEL)
    for n_envs in (1, 4):
        rep = train_agent(AVOID, "PPO", 16, 0, grid, LEVEL, n_envs=n_envs, progress_bar=False,
                          algo_kwargs={"n_steps": 16 // n_envs, "batch_size": 16, "n_epochs": 1})
        env = rep.model.get_env()
        core = env.filter if n_envs > 1 else _find_filter(env.envs[0])
        assert _config(core) == _config(single.filter), n_envs


def _find_filter(env: gym.Env) -> SafetyFilter:
    """The core of the SafetyFilterWrapper somewhere in ``env``'s wrapper stack."""
    while not isinstance(env, SafetyFilterWrapper):
        env = env.env
    return env.filter
