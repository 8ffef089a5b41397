"""The batched safety-filter core and the vector-env wrapper (issue 9, items 1-3).

Test A: ``VectorSafetyFilterWrapper`` on ``B`` rows of the native vector env against ``B`` single
``SafetyFilterWrapper`` envs run with the same seeds and agent actions, across autoresets.

The batched filter evaluates the network on ``B`` rows, the single wrapper on one: decisions
(applied actions, active flags, backup taus, observations) must agree exactly, the float32
look-ahead values to a few ulps (:mod:`tolerances`: no BLAS promises the same bits across batch
sizes or CPUs). The same batch in the same process gives the same bits, and that is checked
exactly.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from tolerances import value_tolerance

import hj_envs  # noqa: F401  (registers the env ids)
from safety_filter import SafetyFilterWrapper
from safety_filter.evaluation.demo import pursuit_policy
from safety_filter.filtering.core import SafetyFilter
from safety_filter.integrations.vector import (
    VectorSafetyFilterWrapper,
    run_first_episodes,
    vector_pursuit_policy,
)
from safety_filter.trust.shipped import load_verified

torch.set_num_threads(1)

IDS = {"dubins3d-avoid": "hj_envs/Dubins3DAvoid-v0", "dubins3d-reach": "hj_envs/Dubins3DReach-v0",
       "multi-vehicle-collision": "hj_envs/MultiVehicleCollision-v0"}


@pytest.fixture(scope="module")
def verified():
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = load_verified(name)
        return cache[name]

    return get


class _Record(gym.Wrapper):
    """Keeps the last action the env below the single filter received."""

    def step(self, action):
        self.last_action = np.array(action, copy=True)
        return self.env.step(action)


class _VecRecord(gym.vector.VectorWrapper):
    """Keeps the last actions the vector env received."""

    def step(self, actions):
        self.last_actions = np.array(actions, copy=True)
        return self.env.step(actions)


def _agent(name, single_env, rng):
    """Deterministic agent on ``obs [B, n]``: pursuit on even rows (avoid), seeded uniform actions
    in [-1.5, 1.5] (some out of range, to exercise clipping) on the others."""
    pursue = pursuit_policy(single_env) if name != "dubins3d-reach" else None

    def act(obs):
        a = rng.uniform(-1.5, 1.5, size=(obs.shape[0], single_env.action_space.shape[0]))
        a = a.astype(np.float32)
        if pursue is not None:
            for i in range(0, obs.shape[0], 2):
                a[i] = pursue(obs[i])
        return a

    return act


def run_pair(name, vf, cert, b=64, steps=300, seed=11, margin=0.0, vector_margin=None,
             stop_on_mismatch=False):
    """Step ``b`` single filtered envs and one filtered vector env side by side; returns the
    largest differences and the counts of mismatches (see the asserts for what must be equal)."""
    env_id = IDS[name]
    singles = [SafetyFilterWrapper(_Record(gym.make(env_id)), vf, cert, margin=margin)
               for _ in range(b)]
    inner = _VecRecord(gym.make_vec(env_id, num_envs=b, vectorization_mode="vector_entry_point"))
    venv = VectorSafetyFilterWrapper(inner, vf, cert,
                                     margin=margin if vector_margin is None else vector_margin)
    obs_v, _ = venv.reset(seed=seed)
    obs_s = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(singles)])
    assert np.array_equal(obs_v, obs_s)
    act = _agent(name, singles[0], np.random.default_rng(seed))
    done = np.zeros(b, dtype=bool)
    rec = {"state_diff": 0.0, "value_diff": 0.0, "tau_diff": 0.0, "action_diff": 0.0,
           "resets": 0, "active": 0, "tau_mismatch": 0, "active_mismatch": 0, "obs_mismatch": 0,
           "row_steps": 0, "value_scale": 0.0,
           "exact_states": True, "exact_values": True, "exact_actions": True}
    for _ in range(steps):
        actions = act(obs_v)
        obs_v, rew_v, term_v, trunc_v, info_v = venv.step(actions)
        assert np.array_equal(info_v["agent_action"], actions)
        assert np.array_equal(info_v["applied_action"], inner.last_actions)  # what the env got
        for i, e in enumerate(singles):
            if done[i]:  # the vector env's autoreset step: the single env resets instead
                o, _ = e.reset()
                rec["resets"] += 1
                assert not info_v["filter_active"][i] and np.isnan(info_v["lookahead_value"][i])
                assert np.isnan(info_v["backup_tau"][i])
                assert np.isnan(float(venv.plan_elapsed[i]))  # the row's plan was dropped
                assert not term_v[i] and not trunc_v[i] and rew_v[i] == 0.0
                rec["obs_mismatch"] += int(not np.array_equal(o, obs_v[i]))
                done[i] = False
                continue
            o, r, te, tr, inf = e.step(actions[i])
            rec["row_steps"] += 1
            rec["active"] += int(inf["filter_active"])
            rec["active_mismatch"] += int(inf["filter_active"] != info_v["filter_active"][i])
            da = float(np.abs(info_v["applied_action"][i] - e.env.last_action).max())
            rec["action_diff"] = max(rec["action_diff"], da)
            rec["exact_actions"] &= bool(np.array_equal(info_v["applied_action"][i],
                                                        e.env.last_action))
            st_v, st_s = venv.unwrapped.states[i], e.env.unwrapped.state
            rec["state_diff"] = max(rec["state_diff"], float(np.abs(st_v - st_s).max()))
            rec["exact_states"] &= bool(np.array_equal(st_v, st_s))
            dv = abs(float(info_v["lookahead_value"][i]) - inf["lookahead_value"])
            rec["value_diff"] = max(rec["value_diff"], dv)
            rec["value_scale"] = max(rec["value_scale"], abs(inf["lookahead_value"]))
            rec["exact_values"] &= dv == 0.0
            if inf["filter_active"]:
                dt_ = abs(float(info_v["backup_tau"][i]) - inf["backup_tau"])
                rec["tau_diff"] = max(rec["tau_diff"], dt_)
            else:
                rec["tau_mismatch"] += int(not (np.isnan(info_v["backup_tau"][i])
                                                and inf["backup_tau"] is None))
            if stop_on_mismatch and (rec["active_mismatch"] or not rec["exact_actions"]):
                return rec, venv, singles
            rec["obs_mismatch"] += int(not np.array_equal(o, obs_v[i]))
            assert (r, te, tr, inf["cost"]) == pytest.approx(
                (rew_v[i], term_v[i], trunc_v[i], info_v["cost"][i]), abs=1e-9)
            done[i] = te or tr
    return rec, venv, singles


@pytest.mark.parametrize("name", ["dubins3d-avoid", "dubins3d-reach"])
def test_batched_filter_matches_single_wrapper(verified, name):
    """64 rows x 300 steps across autoresets: applied actions, active flags, backup taus,
    observations, rewards and flags are bit-identical; the float32 look-ahead values (batch 64
    against batch 1) agree to ``value_tolerance`` (8 float32 ulps of the value scale, see
    :mod:`tolerances`); the float64 states agree to 1e-12 (torch's float64 sin/cos, used by the
    vector env and the batched look-ahead, can differ from Python's math in the last bit;
    observations are float32 and stay identical)."""
    vf, cert = verified(name)
    rec, _, _ = run_pair(name, vf, cert)
    assert rec["resets"] > 20 and rec["active"] > 100, rec  # resets crossed, the filter acted
    assert rec["active_mismatch"] == 0 and rec["obs_mismatch"] == 0, rec
    assert rec["exact_actions"] and rec["action_diff"] == 0.0, rec
    assert rec["value_diff"] <= value_tolerance(rec["value_scale"]), rec
    assert rec["tau_diff"] == 0.0 and rec["tau_mismatch"] == 0, rec
    assert rec["state_diff"] <= 1e-12, rec


@pytest.mark.parametrize("name", ["dubins3d-avoid", "dubins3d-reach"])
def test_batched_filter_matches_single_wrapper_at_defaults(verified, name):
    """The comparison above at both wrappers' defaults (``margin=None``, the default of both:
    the derived margin; the shipped band level), 16 rows x 120 steps: the same filter, and the
    same decisions, applied actions, backup taus and observations on every row-step."""
    vf, cert = verified(name)
    rec, venv, singles = run_pair(name, vf, cert, b=16, steps=120, margin=None)
    assert venv.margin_source.startswith("step_value_change") and venv.margin > 0
    assert all(e.margin == venv.margin and e.delta == venv.delta for e in singles)
    assert rec["resets"] > 0 and rec["active"] > 20, rec
    assert rec["active_mismatch"] == 0 and rec["obs_mismatch"] == 0, rec
    assert rec["exact_actions"] and rec["action_diff"] == 0.0, rec
    assert rec["tau_diff"] == 0.0 and rec["tau_mismatch"] == 0, rec


def test_comparison_detects_a_different_filter(verified):
    """The comparison above is not vacuous: another margin on the vector side shows up."""
    vf, cert = verified("dubins3d-avoid")
    rec, _, _ = run_pair("dubins3d-avoid", vf, cert, b=16, steps=40, vector_margin=0.05,
                         stop_on_mismatch=True)
    assert rec["active_mismatch"] > 0 and not rec["exact_actions"], rec


def test_core_on_given_states_matches_wrapper(verified):
    """The core on a batch of arbitrary states, with and without a running plan, against the
    single wrapper stepped from each state (its plan set to the same elapsed time): decisions
    exact, look-ahead values (batch 128 against batch 1) to ``value_tolerance``; the same batch
    filtered again in this process gives the same bits."""
    vf, cert = verified("dubins3d-avoid")
    env = SafetyFilterWrapper(_Record(gym.make(IDS["dubins3d-avoid"])), vf, cert, margin=0.01)
    core = SafetyFilter.for_env(env, vf, cert, margin=0.01)
    rng = np.random.default_rng(3)
    b = 128
    lo, hi = np.asarray(vf.system.domain_low), np.asarray(vf.system.domain_high)
    x = rng.uniform(lo * 0.8, hi * 0.8, size=(b, 3))
    a = rng.uniform(-1.2, 1.2, size=(b, 1)).astype(np.float32)
    elapsed = np.where(rng.random(b) < 0.5, np.nan, rng.uniform(0, 1.2, b))
    applied, info = core.filter(torch.as_tensor(x), torch.as_tensor(a), None,
                                torch.as_tensor(elapsed))
    again, info2 = core.filter(torch.as_tensor(x), torch.as_tensor(a), None,
                               torch.as_tensor(elapsed))
    assert torch.equal(again, applied)  # same batch, same process: the same bits
    for f in ("active", "lookahead_value", "backup_tau", "plan_elapsed"):
        torch.testing.assert_close(getattr(info2, f), getattr(info, f), rtol=0, atol=0, equal_nan=True)
    tol = value_tolerance(float(info.lookahead_value.abs().max()))
    for i in range(b):
        env.reset(options={"state": x[i]})
        env._backup_elapsed = None if np.isnan(elapsed[i]) else float(elapsed[i])
        _, _, _, _, inf = env.step(a[i])
        assert bool(info.active[i]) == inf["filter_active"]
        assert abs(float(info.lookahead_value[i]) - inf["lookahead_value"]) <= tol
        assert np.array_equal(applied[i].numpy(), env.env.last_action)
        if inf["filter_active"]:
            assert float(info.backup_tau[i]) == inf["backup_tau"]
            assert float(info.plan_elapsed[i]) == env._backup_elapsed
        else:
            assert np.isnan(float(info.backup_tau[i])) and np.isnan(float(info.plan_elapsed[i]))
    assert 10 < int(info.active.sum()) < b - 10


@pytest.mark.parametrize("name", ["dubins3d-avoid", "multi-vehicle-collision"])
def test_pursuit_agent_256_episodes(verified, name):
    """The demo's greedy agent, 256 parallel episodes (demo margin 0.02): no collision behind the
    filter, the majority collide without it. (At 4,096 episodes the 9-D model shows 6 collisions,
    the same seeds and steps as the single wrapper: benchmarks/vector_filter_demo.py.)"""
    vf, cert = verified(name)

    def make():
        return gym.make_vec(IDS[name], num_envs=256, vectorization_mode="vector_entry_point")

    raw = make()
    unfiltered = run_first_episodes(raw, vector_pursuit_policy(raw), seed=0)
    safe = VectorSafetyFilterWrapper(make(), vf, cert, margin=0.02)
    filtered = run_first_episodes(safe, vector_pursuit_policy(safe), seed=0)
    assert unfiltered["failures"] > 128, unfiltered
    assert filtered["failures"] == 0 and filtered["interventions"] > 0, filtered


def test_vector_pursuit_matches_demo_policy():
    """The batched greedy agent is the demo's agent."""
    venv = gym.make_vec(IDS["multi-vehicle-collision"], num_envs=32,
                        vectorization_mode="vector_entry_point")
    obs, _ = venv.reset(seed=5)
    single = pursuit_policy(gym.make(IDS["multi-vehicle-collision"]))
    got = vector_pursuit_policy(venv)(obs)
    want = np.stack([single(o) for o in obs])
    # the demo's differences ``gy - obs[iy]`` stay float32 (NumPy 2 promotion), the batched
    # agent's are float64: a few float32 ulps of the action apart (gain 3)
    assert np.abs(got - want).max() <= 1e-5


# ---------------------------------------------------------------------- bad input
@pytest.fixture(scope="module")
def avoid_venv(verified):
    vf, cert = verified("dubins3d-avoid")
    venv = VectorSafetyFilterWrapper(
        gym.make_vec(IDS["dubins3d-avoid"], num_envs=4, vectorization_mode="vector_entry_point"),
        vf, cert)
    venv.reset(seed=0)
    return venv


def test_step_before_reset(verified):
    vf, cert = verified("dubins3d-avoid")
    venv = VectorSafetyFilterWrapper(
        gym.make_vec(IDS["dubins3d-avoid"], num_envs=2, vectorization_mode="vector_entry_point"),
        vf, cert)
    with pytest.raises(gym.error.ResetNeeded):
        venv.step(np.zeros((2, 1), np.float32))


@pytest.mark.parametrize("actions, err, match", [
    (np.zeros((4,), np.float32), ValueError, r"shape \(4, 1\).*got shape \(4,\)"),
    (np.zeros((3, 1), np.float32), ValueError, r"shape \(4, 1\).*got shape \(3, 1\)"),
    (np.zeros((4, 2), np.float32), ValueError, r"shape \(4, 1\)"),
    (np.zeros((4, 1), bool), TypeError, "dtype bool"),
    (np.zeros((4, 1), complex), TypeError, "dtype complex"),
    (np.array([["a"]] * 4), TypeError, "dtype <U1"),
    (np.array([[0.0], [np.nan], [0.0], [np.inf]], np.float32), ValueError, r"finite.*\[1, 3\]"),
])
def test_bad_actions(avoid_venv, actions, err, match):
    with pytest.raises(err, match=match):
        avoid_venv.step(actions)


def test_bad_actions_torch_and_core(verified):
    vf, cert = verified("dubins3d-avoid")
    core = SafetyFilter(vf, cert, dt=0.05)
    x = torch.zeros(2, 3, dtype=torch.float64)
    with pytest.raises(TypeError, match="dtype torch.bool"):
        core.filter(x, torch.zeros(2, 1, dtype=torch.bool))
    with pytest.raises(ValueError, match="finite"):
        core.filter(x, torch.tensor([[0.0], [float("nan")]]))
    with pytest.raises(ValueError, match=r"states must be a tensor \[B, 3\]"):
        core.filter(torch.zeros(2, 4, dtype=torch.float64), torch.zeros(2, 1))
    applied, info = core.filter(x, torch.zeros(2, 1, dtype=torch.int64))  # integers are fine
    assert applied.dtype == torch.float32 and info.active.shape == (2,)
    vf_r, cert_r = verified("dubins3d-reach")
    reach = SafetyFilter(vf_r, cert_r, dt=0.02)
    with pytest.raises(ValueError, match="needs time_left"):
        reach.filter(x, torch.zeros(2, 1))
    with pytest.raises(ValueError, match="mode must be one of"):
        SafetyFilter(vf, cert, mode="bogus", dt=0.05)
    with pytest.raises(ValueError, match="margin"):
        SafetyFilter(vf, cert, margin=-1.0, dt=0.05)


def test_certificate_of_another_model_is_refused(verified):
    vf, _ = verified("dubins3d-avoid")
    _, other = verified("multi-vehicle-collision")
    venv = gym.make_vec(IDS["dubins3d-avoid"], num_envs=2, vectorization_mode="vector_entry_point")
    with pytest.raises(ValueError) as vec_err:
        VectorSafetyFilterWrapper(venv, vf, other)
    with pytest.raises(ValueError) as single_err:
        SafetyFilterWrapper(gym.make(IDS["dubins3d-avoid"]), vf, other)
    assert str(vec_err.value) == str(single_err.value)  # the single wrapper's binding check


def test_value_function_of_another_system_is_refused(verified):
    vf, cert = verified("multi-vehicle-collision")
    venv = gym.make_vec(IDS["dubins3d-avoid"], num_envs=2, vectorization_mode="vector_entry_point")
    with pytest.raises(ValueError, match="value function is for"):
        VectorSafetyFilterWrapper(venv, vf, cert)


def test_vector_env_of_other_envs_is_refused(verified):
    vf, cert = verified("dubins3d-avoid")
    cart = gym.make_vec("CartPole-v1", num_envs=2, vectorization_mode="sync")
    with pytest.raises(TypeError, match="sub-envs of this SyncVectorEnv are CartPoleEnv"):
        VectorSafetyFilterWrapper(cart, vf, cert)
    sync = gym.make_vec(IDS["dubins3d-avoid"], num_envs=2, vectorization_mode="sync")
    with pytest.raises(TypeError, match="vector_entry_point"):
        VectorSafetyFilterWrapper(sync, vf, cert)
    with pytest.raises(TypeError, match="gymnasium VectorEnv"):
        VectorSafetyFilterWrapper(gym.make(IDS["dubins3d-avoid"]), vf, cert)
