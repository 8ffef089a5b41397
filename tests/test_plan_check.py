"""Plan checks (``SafetyFilter(plan_check=H)``): each backup plan is simulated as it starts, and a
row whose plan fails is rescued. Pinned against the real env, and on the three greedy 9-D episodes
of ``benchmarks/vector_filter_demo.py`` that collided behind the plain filter."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import hj_envs  # noqa: F401  (registers the env ids)
from safety_filter import SafetyFilterWrapper
from safety_filter.filtering.core import SafetyFilter
from safety_filter.integrations.vector import (
    VectorSafetyFilterWrapper,
    run_first_episodes,
    vector_pursuit_policy,
)
from safety_filter.trust.shipped import load_verified

torch.set_num_threads(1)
AVOID, MULTI = "hj_envs/Dubins3DAvoid-v0", "hj_envs/MultiVehicleCollision-v0"

#: starts of rows 554, 1377 and 1892 of the 4,096-episode 9-D demo (seed 0), which collided behind
#: the band-aware switch filter at margin 0.02 (benchmarks/results/vector_filter_demo.json)
COLLIDING_9D_STARTS = [
    [0.7463922829590459, 0.07347489325738027, -0.36571259350517327, 0.6547933253719985,
     -0.42892169375572387, -0.6152448135707614, -2.970485563667724, -1.0238549284622458,
     0.8926625743747358],
    [0.7499773085661672, -0.00583409254709187, -0.3795282144674936, 0.6468835555361693,
     -0.4332179586782228, -0.6122272456193645, 3.075238259491881, -1.0489953617360612,
     0.9127900744370336],
    [0.749626151046205, -0.02367770401986532, -0.4379648191045498, 0.6088405515623273,
     -0.4086922698447293, -0.6288645550268858, 3.093626635742992, -0.9704071849698367,
     0.9607093594585728],
]


def test_plan_safe_is_the_env_rolled_out_under_the_plan():
    """``plan_safe(x, H)`` against the env itself: reset to ``x``, send the plan's actions
    (``safe_action`` at ``tau = T - (k mod K) dt``) for ``H K`` steps, failed if some step's
    ``cost > 0``. Near-boundary states, both outcomes present."""
    vf, cert = load_verified("dubins3d-avoid")
    env = gym.make(AVOID)
    core = SafetyFilter.for_env(env, vf, cert, margin=0.02)
    rng = np.random.default_rng(0)
    x = torch.tensor(rng.uniform([-1, -1, -np.pi], [1, 1, np.pi], (4000, 3)))
    with torch.no_grad():
        v = vf.value(x.float(), vf.system.horizon)
    x = x[(v > -0.03) & (v < 0.03) & (vf.system.target(x) > 0)][:48]  # not in collision now
    k_plan, horizon = core.plan_steps(), vf.system.horizon
    assert k_plan == 20
    for h in (1, 2):
        got = core.plan_safe(x, h).tolist()
        want, ended = [], []
        for row in x:
            env.reset(options={"state": row.numpy()})
            ok, end = True, False
            for k in range(k_plan * h):
                state = torch.as_tensor(env.unwrapped.state, dtype=torch.float64)[None]
                a = core.safe_action(state, max(horizon - (k % k_plan) * core.dt, 0.0))[0]
                _, _, term, trunc, info = env.step(a.numpy())
                if info["cost"] > 0:
                    ok = False
                    break
                if term or trunc:  # the episode ended (goal or time) before the plan did
                    end = True
                    break
            want.append(ok)
            ended.append(end)
        # exact where the env ran the whole plan; where the episode ended first (the goal), the
        # simulation, which runs on, may only be the more cautious of the two
        assert [g for g, e in zip(got, ended) if not e] == [w for w, e in zip(want, ended) if not e]
        assert all(w for g, w in zip(got, want) if g)
        assert sum(not e for e in ended) > 30
        assert 0 < sum(got) < len(got)


@pytest.mark.parametrize("mode", ["switch", "smooth"])
def test_plan_checks_remove_the_9d_demo_collisions(mode):
    """The three 9-D starts that collided behind the filter: without plan checks all three
    collide; with ``plan_check=2`` none does, through rescues (no plan left unsafe)."""
    vf, cert = load_verified("multi-vehicle-collision")
    starts = np.array(COLLIDING_9D_STARTS)
    out = {}
    for pc in (0, 2):
        env = VectorSafetyFilterWrapper(
            gym.make_vec(MULTI, num_envs=3, vectorization_mode="vector_entry_point"), vf, cert,
            margin=0.02, mode=mode, plan_check=pc)
        out[pc] = run_first_episodes(env, vector_pursuit_policy(env), 0, {"state": starts})
    assert out[0]["failures"] == 3 and out[0]["rescues"] == 0
    assert out[2]["failures"] == 0 and out[2]["rescues"] >= 1 and out[2]["unsafe_plans"] == 0
    assert out[2]["expired_steps"] == 0  # plans that ran out restart where their check passes


def test_every_rescue_leads_to_a_checked_plan():
    """On a batch of 9-D states near the boundary with the agent's actions failing: rows with a
    new plan either passed the simulation, or were rescued by an action whose next state's plan
    passes it, or are marked ``plan_unsafe``; rows left alone keep the agent's action."""
    vf, cert = load_verified("multi-vehicle-collision")
    venv = gym.make_vec(MULTI, num_envs=1, vectorization_mode="vector_entry_point")
    core = SafetyFilter.for_env(venv, vf, cert, margin=0.02, plan_check=2)
    rng = np.random.default_rng(3)
    lo, hi = np.array(vf.system.domain_low), np.array(vf.system.domain_high)
    x = torch.tensor(rng.uniform(lo, hi, (20000, 9)))
    with torch.no_grad():
        v = vf.value(x.float(), vf.system.horizon)
    x = x[(v > core.delta) & (v < core.delta + 0.1)][:256]
    a = torch.tensor(rng.uniform(-1, 1, (x.shape[0], 3)), dtype=torch.float32)
    applied, info = core.filter(x, a)
    fresh = info.active & torch.isfinite(info.backup_tau)
    assert torch.equal(applied[~info.active], a[~info.active])
    assert int(info.active.sum()) > 20
    checked = fresh & ~info.plan_unsafe
    assert bool(core.plan_safe(x[checked]).all())
    res = torch.nonzero(info.rescued).flatten()
    if res.numel():
        nxt = core.lookahead(x[res], core.control_of(applied[res]))
        assert bool(core.plan_safe(nxt).all())
        assert bool(torch.isnan(info.plan_elapsed[res]).all())
    assert not bool((info.rescued & info.plan_unsafe).any())


def test_plan_check_single_env_uses_the_core_and_reports_it():
    vf, cert = load_verified("dubins3d-avoid")
    env = SafetyFilterWrapper(gym.make(AVOID), vf, cert, margin=0.02, plan_check=2)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(1, dtype=np.float32))
    assert {"filter_rescued", "filter_plan_unsafe"} <= set(info)
    assert env.filter.plan_check == 2


def test_plan_check_errors():
    vf, cert = load_verified("dubins3d-avoid")
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="plan_check must be an integer >= 0"):
            SafetyFilter(vf, cert, 0.0, dt=0.05, plan_check=bad)
    reach, reach_cert = load_verified("dubins3d-reach")
    with pytest.raises(ValueError, match="plan_check applies to avoid filters"):
        SafetyFilter(reach, reach_cert, 0.0, dt=0.05, plan_check=1)


def test_plan_safe_under_a_disturbance_is_every_member_rolled_out_in_the_env():
    """Windy car: a plan adversary's simulation is the env rolled out under the plan with that
    member as its disturbance (a callable of the state and time: the best response to the
    learned value at ``tau = T - t``, a constant corner, a random signal), and ``plan_safe``
    passes exactly where every member's simulation does."""
    vf, cert = load_verified("dubins3d-avoid-wind")
    env = gym.make("hj_envs/Dubins3DAvoidWind-v0", disturbance="none")
    core = SafetyFilter.for_env(env, vf, cert, margin=0.02)
    members = core.plan_adversaries()
    assert len(members) == 1 + 4 + 4  # best response, 2^2 corners, 4 random signals
    rng = np.random.default_rng(1)
    x = torch.tensor(rng.uniform([-1, -1, -np.pi], [1, 1, np.pi], (6000, 3)))
    with torch.no_grad():
        v = vf.value(x.float(), vf.system.horizon)
    x = x[(v > -0.02) & (v < 0.06) & (vf.system.target(x) > 0)][:12]
    k_plan, horizon, dt = core.plan_steps(), vf.system.horizon, core.dt

    def env_rollout(e, row) -> tuple[bool, bool]:
        e.reset(options={"state": row.numpy()})
        for k in range(k_plan):
            state = torch.as_tensor(e.unwrapped.state, dtype=torch.float64)[None]
            a = core.safe_action(state, max(horizon - k * dt, 0.0))[0]
            _, _, term, trunc, info = e.step(a.numpy())
            if info["cost"] > 0:
                return False, False
            if term or trunc:
                return True, True
        return True, False

    compared = 0
    # one member of each kind in the env: the best response, a corner, a random signal
    for member in (members[0], members[1], members[5]):
        def dist(state, t, member=member):
            k = int(round(t / dt))
            s = torch.as_tensor(state, dtype=torch.float64)[None]
            _, g = vf.value_and_gradient(s.float(), torch.tensor(max(horizon - k * dt, 0.0)))
            return member(k, s, g)[0].numpy()

        e = gym.make("hj_envs/Dubins3DAvoidWind-v0", disturbance=dist)
        sim = core._plan_rollout(x, 1, member)
        for i, row in enumerate(x):
            ok, ended = env_rollout(e, row)
            if not ended:
                assert bool(sim[i]) == ok
                compared += 1
            else:
                assert ok or not sim[i]
    assert compared > 20
    every = torch.ones(len(x), dtype=torch.bool)
    for member in members:
        every &= core._plan_rollout(x, 1, member)
    got = core.plan_safe(x, 1)
    assert torch.equal(got, every)
    assert 0 < int(got.sum()) < len(got)
    # against the nominal plan alone (no disturbance) some rows pass that the family fails
    nominal = core._plan_rollout(x, 1, None)
    assert bool((nominal & ~got).any())
