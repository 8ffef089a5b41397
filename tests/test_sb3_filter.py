"""Safety filtering at RL scale (issue 9): ``info["applied_action"]`` on every path, the SB3
``NativeVecEnv`` over the batched env, the safety logging callback and off-policy learning from the
applied action. SB3 runs here are tiny (a few hundred steps)."""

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
from safety_filter.trust.shipped import load_verified

sb3 = pytest.importorskip("stable_baselines3")
from stable_baselines3.common.buffers import ReplayBuffer  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.logger import KVWriter, Logger  # noqa: E402

from safety_filter.integrations.sb3 import (  # noqa: E402
    AppliedActionReplayBuffer,
    NativeVecEnv,
    SafetyStatsCallback,
    filtered_vec_env,
)

torch.set_num_threads(1)
AVOID = "hj_envs/Dubins3DAvoid-v0"
FILTER_KEYS = {"filter_active", "filter_fallback", "agent_action", "applied_action",
               "lookahead_value", "backup_tau", "cost", "success", "failure", "out_of_bounds"}


@pytest.fixture(scope="module")
def avoid_model():
    return load_verified("dubins3d-avoid")


class _Record(gym.Wrapper):
    """Keeps every action the env below the filter received."""

    def __init__(self, env):
        super().__init__(env)
        self.received: list[np.ndarray] = []

    def step(self, action):
        self.received.append(np.array(action, copy=True))
        return self.env.step(action)


class _VecRecord(gym.vector.VectorWrapper):
    """Keeps every batch of actions the vector env received."""

    def __init__(self, env):
        super().__init__(env)
        self.received: list[np.ndarray] = []

    def step(self, actions):
        self.received.append(np.array(actions, copy=True))
        return self.env.step(actions)


def _actions(rng, obs, pursue):
    """Pursuit on even rows (drives into the obstacle: the filter acts), uniform in [-1.5, 1.5] on
    odd rows (out of range: clipping)."""
    a = rng.uniform(-1.5, 1.5, size=(obs.shape[0], 1)).astype(np.float32)
    for i in range(0, obs.shape[0], 2):
        a[i] = pursue(obs[i])
    return a


# ---------------------------------------------------------------------- (a) applied_action
def test_single_wrapper_reports_the_action_the_env_received(avoid_model):
    vf, cert = avoid_model
    rec = _Record(gym.make(AVOID))
    env = SafetyFilterWrapper(rec, vf, cert, margin=0.02)
    pursue = pursuit_policy(env)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    active = differs = 0
    for t in range(300):
        a = _actions(rng, obs[None], pursue)[0] if t % 2 else pursue(obs)
        obs, _, term, trunc, info = env.step(a)
        assert np.array_equal(info["applied_action"], rec.received[-1])
        assert info["applied_action"].dtype == np.float32
        assert np.array_equal(info["agent_action"], np.asarray(a, np.float32))
        active += info["filter_active"]
        differs += not np.array_equal(info["applied_action"], info["agent_action"])
        if not info["filter_active"]:  # a passing action goes through unchanged
            assert np.array_equal(info["applied_action"], info["agent_action"])
        if term or trunc:
            obs, _ = env.reset()
    assert len(rec.received) == 300 and active > 10 and differs == active


def test_native_vec_env_matches_single_filtered_envs(avoid_model):
    """16 rows of NativeVecEnv against 16 single SafetyFilterWrapper envs with the same seeds and
    actions, across SB3 same-step resets: applied actions (what the env below received), filter
    flags, observations (the returned one is the reset observation after a done; the last one is
    ``terminal_observation``), rewards and episode statistics agree exactly; the float32 look-ahead
    values (batch 16 against batch 1: no BLAS promises the same bits) to ``value_tolerance``, 8
    float32 ulps of the value scale (:mod:`tolerances`)."""
    vf, cert = avoid_model
    n, seed = 16, 7
    rec = _VecRecord(gym.make_vec(AVOID, num_envs=n, vectorization_mode="vector_entry_point"))
    venv = NativeVecEnv(rec, n, seed=seed, filter=SafetyFilter.for_env(rec, vf, cert, 0.02))
    singles = [_Record(gym.make(AVOID)) for _ in range(n)]
    safe = [SafetyFilterWrapper(e, vf, cert, margin=0.02) for e in singles]
    obs = venv.reset()
    obs_s = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(safe)])
    assert np.array_equal(obs, obs_s)
    pursue = pursuit_policy(safe[0])
    rng = np.random.default_rng(1)
    returns = np.zeros(n)
    lengths = np.zeros(n, dtype=int)
    dones_seen = active_seen = 0
    for _ in range(150):
        a = _actions(rng, obs, pursue)
        obs, rew, dones, infos = venv.step(a)
        assert isinstance(infos, list) and len(infos) == n
        assert np.array_equal(np.stack([i["applied_action"] for i in infos]), rec.received[-1])
        assert np.array_equal(np.stack([i["agent_action"] for i in infos]), a)
        for i, e in enumerate(safe):
            o, r, te, tr, inf = e.step(a[i])
            returns[i] += r
            lengths[i] += 1
            assert np.array_equal(infos[i]["applied_action"], singles[i].received[-1])
            assert infos[i]["filter_active"] == inf["filter_active"]
            assert abs(infos[i]["lookahead_value"] - inf["lookahead_value"]) <= value_tolerance(
                abs(inf["lookahead_value"]))
            assert FILTER_KEYS <= set(inf) and FILTER_KEYS <= set(infos[i])
            assert rew[i] == pytest.approx(r, abs=1e-6) and bool(dones[i]) == (te or tr)
            active_seen += inf["filter_active"]
            if te or tr:
                dones_seen += 1
                assert np.array_equal(infos[i]["terminal_observation"], o)
                assert infos[i]["TimeLimit.truncated"] == (tr and not te)
                ep = infos[i]["episode"]
                assert ep["l"] == lengths[i] and ep["r"] == pytest.approx(returns[i], abs=1e-6)
                o, _ = e.reset()
                returns[i], lengths[i] = 0.0, 0
            else:
                assert "terminal_observation" not in infos[i] and "episode" not in infos[i]
            assert np.array_equal(obs[i], o)  # after a done: the new episode's first observation
    assert dones_seen > 10 and active_seen > 50
    assert venv.interventions == active_seen and len(venv.episodes) == dones_seen


def test_unfiltered_native_vec_env_and_penalty(avoid_model):
    vf, cert = avoid_model
    bare = NativeVecEnv(AVOID, 4, seed=0)
    bare.reset()
    _, _, _, infos = bare.step(np.zeros((4, 1), np.float32))
    assert not any(i["filter_active"] for i in infos)
    assert all(np.isnan(i["lookahead_value"]) and np.isnan(i["backup_tau"]) for i in infos)
    plain = filtered_vec_env(AVOID, 8, vf, cert, margin=0.02, seed=3)
    penal = filtered_vec_env(AVOID, 8, vf, cert, margin=0.02, seed=3, override_penalty=0.5)
    plain.reset(), penal.reset()
    seen = 0
    for _ in range(40):
        a = np.ones((8, 1), np.float32) * 0.1
        _, r0, _, inf0 = plain.step(a)
        _, r1, _, _ = penal.step(a)
        act = np.array([i["filter_active"] for i in inf0])
        seen += act.sum()
        assert np.allclose(r0 - r1, 0.5 * act)
    assert seen > 0


def test_native_vec_env_bad_input(avoid_model):
    vf, cert = avoid_model
    with pytest.raises(TypeError, match="ReachabilityVectorEnv"):
        NativeVecEnv(gym.make_vec(AVOID, num_envs=2, vectorization_mode="sync"), 2)
    with pytest.raises(ValueError, match="n_envs must be >= 1"):
        NativeVecEnv(AVOID, 0)
    other_vf, other_cert = load_verified("dubins3d-reach")
    with pytest.raises(ValueError, match="the filter is for"):
        NativeVecEnv(AVOID, 2, filter=SafetyFilter(other_vf, other_cert, dt=0.02))
    with pytest.raises(ValueError, match="step"):
        NativeVecEnv(AVOID, 2, filter=SafetyFilter(vf, cert, dt=0.01))
    venv = filtered_vec_env(AVOID, 2, vf, cert)
    with pytest.raises(gym.error.ResetNeeded):
        venv.step(np.zeros((2, 1), np.float32))
    venv.reset()
    with pytest.raises(ValueError, match=r"shape \(2, 1\)"):
        venv.step(np.zeros((3, 1), np.float32))
    with pytest.raises(ValueError, match="override_penalty"):
        NativeVecEnv(AVOID, 2, override_penalty=-1.0)


# ---------------------------------------------------------------------- (b) PPO + callback
class _Capture(KVWriter):
    def __init__(self):
        self.dumps: list[dict] = []

    def write(self, key_values, key_excluded, step=0):
        self.dumps.append(dict(key_values))

    def close(self):
        pass


def test_ppo_on_16_batched_filtered_envs_logs_safety_figures(avoid_model):
    vf, cert = avoid_model
    venv = filtered_vec_env(AVOID, 16, vf, cert, margin=0.02, seed=0)
    model = sb3.PPO("MlpPolicy", venv, n_steps=32, batch_size=128, n_epochs=1, seed=0,
                    device="cpu")
    cap = _Capture()
    model.set_logger(Logger(None, [cap]))
    cb = SafetyStatsCallback()
    model.learn(3 * 16 * 32, callback=cb)
    assert len(cap.dumps) == 3
    last = cap.dumps[-1]
    for key in ("safety/intervention_rate", "safety/cost_rate", "safety/episode_failures",
                "safety/episodes", "safety/failure_rate", "rollout/ep_rew_mean"):
        assert key in last, sorted(last)
    assert cb.steps == 3 * 16 * 32 == venv.steps
    assert cb.interventions == venv.interventions > 0
    assert last["safety/intervention_rate"] == pytest.approx(venv.interventions / venv.steps)
    assert cb.episodes == len(venv.episodes) > 0
    assert cb.failures == sum(e["cost"] > 0 for e in venv.episodes)


# ---------------------------------------------------------------------- (c) SAC, applied action
class _Steps(BaseCallback):
    """Keeps each step's infos and the agent's (buffer) actions, in the order SAC stores them."""

    def __init__(self):
        super().__init__()
        self.applied, self.agent, self.active = [], [], []

    def _on_step(self):
        infos = self.locals["infos"]
        self.applied.append(np.stack([i["applied_action"] for i in infos]))
        self.agent.append(np.array(self.locals["buffer_actions"], copy=True))
        self.active.append(np.array([i["filter_active"] for i in infos]))
        return True


@pytest.mark.parametrize("buffer", [AppliedActionReplayBuffer, ReplayBuffer])
def test_sac_learns_from_the_applied_action(avoid_model, buffer):
    """SAC's buffer holds the applied action where the filter overrode the agent (and SB3's own
    buffer the agent's: the check can tell them apart)."""
    vf, cert = avoid_model
    venv = filtered_vec_env(AVOID, 4, vf, cert, margin=0.02, seed=0)
    model = sb3.SAC("MlpPolicy", venv, buffer_size=1000, learning_starts=50, batch_size=32,
                    gradient_steps=1, train_freq=1, seed=0, device="cpu",
                    replay_buffer_class=buffer)
    rec = _Steps()
    model.learn(4 * 60, callback=rec)
    rb = model.replay_buffer
    stored = rb.actions[:rb.pos]  # [steps, n_envs, 1]
    applied, agent = np.stack(rec.applied), np.stack(rec.agent)
    active = np.stack(rec.active)
    assert stored.shape == applied.shape and active.sum() > 10
    if buffer is AppliedActionReplayBuffer:
        assert np.array_equal(stored, applied)  # every step, filtered or not
        assert not np.isclose(stored[active], agent[active]).any()
        assert np.array_equal(stored[~active], agent[~active])
    else:
        assert np.array_equal(stored, agent)
        assert not np.isclose(stored[active], applied[active]).any()


def test_applied_action_buffer_needs_applied_actions():
    space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    rb = AppliedActionReplayBuffer(10, gym.spaces.Box(-1.0, 1.0, (3,), np.float32), space,
                                   n_envs=2, override_penalty=1.0)
    z = np.zeros((2, 3), np.float32)
    with pytest.raises(KeyError, match="applied_action"):
        rb.add(z, z, np.zeros((2, 1)), np.zeros(2), np.zeros(2), [{}, {}])
    infos = [{"applied_action": np.array([0.5], np.float32), "filter_active": True},
             {"applied_action": np.array([-0.25], np.float32), "filter_active": False}]
    rb.add(z, z, np.zeros((2, 1)), np.ones(2), np.zeros(2), infos)
    assert rb.actions[0].tolist() == [[0.5], [-0.25]] and rb.rewards[0].tolist() == [0.0, 1.0]
    wide = AppliedActionReplayBuffer(10, gym.spaces.Box(-1.0, 1.0, (3,), np.float32),
                                     gym.spaces.Box(0.0, 4.0, (1,), np.float32), n_envs=1)
    wide.add(z[:1], z[:1], np.zeros((1, 1)), np.zeros(1), np.zeros(1),
             [{"applied_action": np.array([3.0], np.float32)}])
    assert wide.actions[0].tolist() == [[0.5]]  # SB3's normalisation of 3 in [0, 4]
    with pytest.raises(ValueError, match="override_penalty"):
        AppliedActionReplayBuffer(10, space, space, override_penalty=-1.0)


def test_single_and_vector_wrappers_share_the_filter_keys(avoid_model):
    from safety_filter.integrations.vector import VectorSafetyFilterWrapper

    vf, cert = avoid_model
    single = SafetyFilterWrapper(gym.make(AVOID), vf, cert)
    single.reset(seed=0)
    info_s = single.step(np.zeros(1, np.float32))[-1]
    vec = VectorSafetyFilterWrapper(
        gym.make_vec(AVOID, num_envs=2, vectorization_mode="vector_entry_point"), vf, cert)
    vec.reset(seed=0)
    info_v = vec.step(np.zeros((2, 1), np.float32))[-1]
    assert FILTER_KEYS <= set(info_s) and FILTER_KEYS <= set(info_v)


def test_hjr_rl_n_envs_trains_on_the_batched_path(tmp_path, capsys):
    import json

    from hjr.main import main

    out = tmp_path / "rl"
    rc = main(["rl", "dubins3d-avoid", "--n-envs", "16", "--compare", "--timesteps", "256",
               "--quiet", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    rows = json.loads((out / "summary.json").read_text())
    assert [r["filtered"] for r in rows] == [False, True]
    for r in rows:
        assert r["n_envs"] == 16 and r["episodes"] >= 1
        assert (out / r["label"] / "model.zip").is_file()
        lines = (out / r["label"] / "episodes.csv").read_text().strip().splitlines()
        assert len(lines) - 1 == r["episodes"]
    assert rows[0]["logged_intervention_rate"] == 0.0 < rows[1]["logged_intervention_rate"]
    assert rows[1]["intervention_rate"] > 0


def test_hjr_rl_sac_applied_action_and_bad_flags(tmp_path, capsys):
    from hjr.main import main

    rc = main(["rl", "dubins3d-avoid", "--algo", "SAC", "--n-envs", "4", "--replay-action",
               "applied", "--override-penalty", "0.1", "--timesteps", "120", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    for argv, msg in [(["--n-envs", "0"], "--n-envs"),
                      (["--replay-action", "applied"], "for SAC"),
                      (["--override-penalty", "-1"], "--override-penalty")]:
        assert main(["rl", "dubins3d-avoid", *argv]) != 0
        assert msg in capsys.readouterr().err


@pytest.mark.parametrize("name, env_id, margin", [
    ("dubins3d-avoid", AVOID, 0.01), ("dubins3d-reach", "hj_envs/Dubins3DReach-v0", 0.01),
    ("dubins3d-avoid", AVOID, 0.3)])  # long plans: some run their horizon and restart
def test_single_wrapper_float_path_equals_its_core_path(name, env_id, margin):
    """The single wrapper's float look-ahead (``float_path=True``) and the core on one row
    (``float_path=False``) make the same decisions, values, backup taus and actions, bit for bit,
    over episodes with resets, plan restarts included (the shell's fast path is not another
    rule)."""
    vf, cert = load_verified(name)
    fast, slow = (SafetyFilterWrapper(_Record(gym.make(env_id)), vf, cert, margin=margin,
                                      float_path=f) for f in (True, False))
    rng = np.random.default_rng(4)
    fast.reset(seed=2), slow.reset(seed=2)
    active = 0
    for _ in range(300):
        a = rng.uniform(-1.2, 1.2, size=1).astype(np.float32)
        of, rf, tf, uf, inf_f = fast.step(a)
        os_, rs, ts, us, inf_s = slow.step(a)
        assert np.array_equal(fast.env.received[-1], slow.env.received[-1])
        assert np.array_equal(of, os_) and (rf, tf, uf) == (rs, ts, us)
        for key in ("filter_active", "filter_fallback", "lookahead_value", "backup_tau"):
            assert inf_f[key] == inf_s[key], key
        assert fast._backup_elapsed == slow._backup_elapsed
        active += inf_f["filter_active"]
        if tf or uf:
            fast.reset(), slow.reset()
    assert active > 10
    assert (fast.restarts, fast.expired_steps) == (slow.restarts, slow.expired_steps)
    if margin == 0.3:
        assert fast.restarts > 0


def test_single_wrapper_passes_core_options_through(avoid_model):
    """Keyword arguments of the core (here smooth mode's) reach the single wrapper's filter, and
    ``applied_action`` is still exactly what the env received."""
    vf, cert = avoid_model
    env = SafetyFilterWrapper(_Record(gym.make(AVOID)), vf, cert, margin=0.02, mode="smooth")
    assert env.filter.mode == "smooth" and env.margin == 0.02
    pursue = pursuit_policy(env)
    obs, _ = env.reset(seed=0)
    active = 0
    for _ in range(100):
        obs, _, term, trunc, info = env.step(pursue(obs))
        assert np.array_equal(info["applied_action"], env.env.received[-1])
        assert FILTER_KEYS <= set(info)
        active += info["filter_active"]
        if term or trunc:
            obs, _ = env.reset()
    assert active > 0
    with pytest.raises(ValueError, match="mode must be one of"):
        SafetyFilterWrapper(gym.make(AVOID), vf, cert, mode="nope")


def test_sac_single_env_path_stores_the_applied_action(avoid_model):
    """The same buffer behind the single wrapper (SB3 wraps it in a DummyVecEnv)."""
    vf, cert = avoid_model
    env = SafetyFilterWrapper(gym.make(AVOID), vf, cert, margin=0.02)
    model = sb3.SAC("MlpPolicy", env, buffer_size=500, learning_starts=50, batch_size=32, seed=0,
                    device="cpu", replay_buffer_class=AppliedActionReplayBuffer)
    rec = _Steps()
    model.learn(150, callback=rec)
    rb = model.replay_buffer
    stored, active = rb.actions[:rb.pos], np.stack(rec.active)
    assert np.array_equal(stored, np.stack(rec.applied)) and active.sum() > 0
    assert not np.isclose(stored[active], np.stack(rec.agent)[active]).any()


def test_train_agent_takes_algo_kwargs_and_extra_callbacks(avoid_model):
    """``algo_kwargs`` reach the SB3 algorithm; ``callback`` runs beside the safety callback."""
    from safety_filter.evaluation.rl import train_agent

    vf, cert = avoid_model

    class _Count(BaseCallback):
        def __init__(self):
            super().__init__()
            self.calls = 0

        def _on_step(self) -> bool:
            self.calls += 1
            return True

    cb = _Count()
    rep = train_agent(AVOID, "SAC", 16 * 20, 0, vf, cert, 0.02, progress_bar=False, n_envs=16,
                      replay_action="applied", callback=[cb],
                      algo_kwargs={"train_freq": 2, "gradient_steps": 3, "buffer_size": 1000,
                                   "learning_starts": 32, "batch_size": 32})
    assert (rep.model.train_freq.frequency, rep.model.gradient_steps) == (2, 3)
    assert cb.calls == 20 and rep.safety["intervention_rate"] >= 0
    assert isinstance(rep.model.replay_buffer, AppliedActionReplayBuffer)
