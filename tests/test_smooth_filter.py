"""Issue 9 (RL scale): the core's smooth and barrier modes, the exact half-space-and-box
projection, the derived default margin and the safe-RL step adapters."""

from __future__ import annotations

import itertools

import gymnasium as gym
import numpy as np
import pytest
import torch

import hj_envs  # noqa: F401  (registers the env ids)
from safety_filter import SafetyFilterWrapper
from safety_filter.filtering.core import SafetyFilter
from safety_filter.filtering.projection import project_halfspace_box
from safety_filter.integrations.safe_rl import CostEnv, CostInfoEnv, VectorCostEnv, VectorCostInfoEnv
from safety_filter.integrations.vector import (
    VectorSafetyFilterWrapper,
    run_first_episodes,
    vector_pursuit_policy,
)
from safety_filter.trust.shipped import load_verified
from safety_filter.verification.band import step_value_change

torch.set_num_threads(1)
AVOID = "hj_envs/Dubins3DAvoid-v0"


@pytest.fixture(scope="module")
def avoid_model():
    return load_verified("dubins3d-avoid")


def _venv(n, env_id=AVOID):
    return gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point")


# ---------------------------------------------------------------------- projection
@pytest.mark.parametrize("m", [1, 2, 3])
def test_projection_is_the_nearest_feasible_point(m):
    """Against brute force on a fine grid of the box (m <= 3): the projection is feasible, no grid
    point of the half-space is nearer than it (up to the grid's resolution), and its KKT form
    holds: ``a* = clip(a0 + lam w)`` with ``lam >= 0``, the constraint active where ``lam > 0``."""
    rng = np.random.default_rng(m)
    b_rows = 200
    a0 = torch.tensor(rng.uniform(-1.4, 1.4, (b_rows, m)))
    w = torch.tensor(rng.normal(size=(b_rows, m)))
    w[torch.tensor(rng.random((b_rows, m)) < 0.15)] = 0.0
    b = torch.tensor(rng.normal(size=b_rows))
    a, lam, feasible = project_halfspace_box(a0, w, b)
    axis = np.linspace(-1.0, 1.0, {1: 4001, 2: 401, 3: 61}[m])
    grid = torch.tensor(np.array(list(itertools.product(axis, repeat=m))))
    step = axis[1] - axis[0]
    a0c = a0.clamp(-1, 1)
    for i in range(b_rows):
        if not feasible[i]:
            assert float(w[i].abs().sum()) < float(b[i])  # really no feasible action
            continue
        assert float(w[i] @ a[i]) >= float(b[i]) - 1e-9
        assert torch.equal(a[i], (a0c[i] + lam[i] * w[i]).clamp(-1, 1))
        if lam[i] > 0:
            assert abs(float(w[i] @ a[i]) - float(b[i])) < 1e-9
        ok = grid @ w[i] >= b[i]
        if ok.any():
            best = float(((grid[ok] - a0c[i]) ** 2).sum(-1).min().sqrt())
            mine = float(((a[i] - a0c[i]) ** 2).sum().sqrt())
            assert mine <= best + 1e-12 + step * np.sqrt(m) * 1.01
    assert 20 < int(feasible.sum()) < b_rows and int((lam > 0).sum()) > 20


def test_projection_bad_input():
    with pytest.raises(ValueError, match="need a0"):
        project_halfspace_box(torch.zeros(3, 2), torch.zeros(3, 1), torch.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        project_halfspace_box(torch.zeros(1, 1), torch.tensor([[float("nan")]]), torch.zeros(1))


# ---------------------------------------------------------------------- smooth mode
def _band_states(vf, n=512, seed=0, lo=0.03, hi=0.4, pool=4096):
    """Dubins3D states near the boundary (``lo < V(x, T) < hi``, from ``pool`` uniform draws)
    and seeded actions."""
    rng = np.random.default_rng(seed)
    x = torch.tensor(rng.uniform([-1, -1, -np.pi], [1, 1, np.pi], (pool, 3)))
    with torch.no_grad():
        v = vf.value(x.float(), vf.system.horizon)
    x = x[(v > lo) & (v < hi)][:n]
    a = torch.tensor(rng.uniform(-1, 1, (x.shape[0], 1)), dtype=torch.float32)
    return x, a


@pytest.mark.parametrize("plans, hold", [(False, 0), (True, 0), (False, 3), (True, 3)])
def test_smooth_changes_only_where_switch_does_and_never_more(avoid_model, plans, hold):
    """Smooth mode's guarantees without anticipation, on the same states, actions and plans as
    switch mode: it changes exactly the rows switch mode changes (the same pass test on the
    agent's action), by no more than switch mode (``||applied - agent||``, row by row); a row it
    corrects passes the look-ahead check (and drops its plan, as a passing action does); a row it
    does not correct gets switch mode's backup action bit for bit, with switch mode's plan."""
    vf, cert = avoid_model
    venv = _venv(1)
    # the modes' own rules, without plan checks (a rescue would change rows in either mode)
    smooth = SafetyFilter.for_env(venv, vf, cert, margin=0.02, mode="smooth", hold=hold,
                                  anticipate=0, plan_check=0)
    switch = SafetyFilter.for_env(venv, vf, cert, margin=0.02, plan_check=0)
    assert smooth.hold == hold and switch.hold is None and switch.anticipate is None
    default = SafetyFilter.for_env(venv, vf, cert, margin=0.02, mode="smooth")
    assert (default.hold, default.anticipate) == (6, 2)
    x, a = _band_states(vf, lo=0.0, hi=0.05, pool=16384)
    rng = np.random.default_rng(1)
    elapsed = None
    if plans:  # running plans, some past their horizon
        elapsed = torch.tensor(np.where(rng.random(x.shape[0]) < 0.5, np.nan,
                                        rng.uniform(0, 1.3, x.shape[0])))
    sm, info = smooth.filter(x, a, None, elapsed)
    sw, sw_info = switch.filter(x, a, None, elapsed)
    assert torch.equal(info.active, sw_info.active) and int(info.active.sum()) > 20
    keep = ~info.active
    assert torch.equal(sm[keep], a[keep]) and torch.equal(sw[keep], a[keep])
    a0 = a.double().clamp(-1, 1)
    d_sm, d_sw = (sm.double() - a0).norm(dim=-1), (sw.double() - a0).norm(dim=-1)
    assert bool((d_sm <= d_sw).all())
    corrected = info.active & ~info.fallback
    assert int(corrected.sum()) > (5 if hold == 0 else 0)
    assert bool((d_sm[corrected] < d_sw[corrected]).any())
    with torch.no_grad():
        v = vf.value(smooth.lookahead(x, smooth.control_of(sm)).float(), vf.system.horizon)
    assert bool(smooth.passes(v[corrected]).all())
    assert torch.equal(info.lookahead_value[corrected], v[corrected])
    assert bool(torch.isnan(info.plan_elapsed[corrected]).all())
    fb = info.fallback
    assert torch.equal(sm[fb], sw[fb])
    assert torch.equal(info.plan_elapsed[fb], sw_info.plan_elapsed[fb])
    assert torch.equal(info.backup_tau[fb], sw_info.backup_tau[fb])


@pytest.mark.parametrize("plans", [False, True])
def test_anticipation_acts_where_the_held_action_fails_and_keeps_the_guarantee(avoid_model, plans):
    """With ``anticipate = 2`` smooth mode acts on switch mode's rows and, besides, exactly on the
    rows whose agent action, held for 2 more steps after the look-ahead, fails the pass test
    (checked by stepping the held action explicitly); every action it applies either passes the
    look-ahead check or is the backup plan's action bit for bit (switch mode's guarantee)."""
    vf, cert = avoid_model
    venv = _venv(1)
    smooth = SafetyFilter.for_env(venv, vf, cert, margin=0.02, mode="smooth", anticipate=2,
                                  plan_check=0)
    switch = SafetyFilter.for_env(venv, vf, cert, margin=0.02, plan_check=0)
    x, a = _band_states(vf, lo=0.0, hi=0.2, pool=16384)
    rng = np.random.default_rng(2)
    elapsed = None
    if plans:
        elapsed = torch.tensor(np.where(rng.random(x.shape[0]) < 0.5, np.nan,
                                        rng.uniform(0, 1.3, x.shape[0])))
    sm, info = smooth.filter(x, a, None, elapsed)
    sw, sw_info = switch.filter(x, a, None, elapsed)
    u = switch.control_of(a)
    held, x_j = [], x
    for _ in range(3):
        x_j = switch.lookahead(x_j, u)
        with torch.no_grad():
            held.append(switch.passes(vf.value(x_j.float(), vf.system.horizon)))
    held_fails = ~torch.stack(held, -1).all(-1)
    assert torch.equal(info.active, sw_info.active | held_fails)
    early = info.active & ~sw_info.active
    assert int(early.sum()) > 10 and int(sw_info.active.sum()) > 10
    keep = ~info.active
    assert torch.equal(sm[keep], a[keep])
    with torch.no_grad():
        v = vf.value(smooth.lookahead(x, smooth.control_of(sm)).float(), vf.system.horizon)
    corrected = info.active & ~info.fallback
    assert int(corrected.sum()) > 0 and bool(smooth.passes(v[corrected]).all())
    fb = torch.nonzero(info.fallback).flatten()
    started = torch.zeros(x.shape[0], dtype=torch.float64) if elapsed is None else \
        torch.where(torch.isnan(elapsed), torch.zeros_like(elapsed), elapsed)
    assert bool(torch.isfinite(info.backup_tau[fb]).all())
    same_plan = sw_info.active[fb]  # rows switch mode also backs up: its plan, bit for bit
    assert torch.equal(sm[fb][same_plan], sw[fb][same_plan])
    new = fb[~same_plan]  # rows only anticipation backs up: a plan from s = 0 (or its own s)
    tau = (vf.system.horizon - started[new]).clamp(min=0.0)
    fresh = ~switch.plan_expired(started[new])
    assert torch.equal(sm[new][fresh], switch.safe_action(x[new][fresh], tau[fresh]))


def test_smooth_mode_on_the_demo_agent(avoid_model):
    """256 greedy Dubins3D episodes at margin 0.02: no collision in either mode; smooth mode
    (default ``anticipate = 2, hold = 6``) corrects some steps instead of running the backup,
    changes fewer steps than switch mode and changes them by less, in total and per changed step
    (issue 9, acceptance 3; 4,096 episodes: ``benchmarks/vector_filter_demo.py``)."""
    vf, cert = avoid_model
    out = {}
    for mode in ("switch", "smooth"):
        env = VectorSafetyFilterWrapper(_venv(256), vf, cert, margin=0.02, mode=mode)
        out[mode] = run_first_episodes(env, vector_pursuit_policy(env), seed=0)
    sw, sm = out["switch"], out["smooth"]
    assert sw["failures"] == 0 and sm["failures"] == 0, (sw["failures"], sm["failures"])
    assert sw["fallbacks"] == sw["interventions"] > 0
    assert 0 < sm["fallbacks"] < sm["interventions"]  # corrections as well as fallbacks
    assert sm["interventions"] < sw["interventions"], (sm, sw)
    assert sm["change_sum"] < sw["change_sum"], (sm, sw)
    assert sm["mean_change_when_changed"] < sw["mean_change_when_changed"], (sm, sw)


def test_barrier_mode_on_the_demo_agent(avoid_model):
    """256 greedy Dubins3D episodes at the derived margin: no collision behind the barrier mode;
    it changes actions by less per changed step than switching does."""
    vf, cert = avoid_model
    out = {}
    for mode in ("switch", "barrier"):
        env = VectorSafetyFilterWrapper(_venv(256), vf, cert, mode=mode)
        out[mode] = run_first_episodes(env, vector_pursuit_policy(env), seed=0)
    sw, sm = out["switch"], out["barrier"]
    assert sw["failures"] == 0 and sm["failures"] == 0, (sw["failures"], sm["failures"])
    assert sw["fallbacks"] == sw["interventions"] > 0
    assert 0 < sm["fallbacks"] < sm["interventions"]  # projections as well as fallbacks
    assert sm["mean_change_when_changed"] < 0.9 * sw["mean_change_when_changed"], (sm, sw)


def test_barrier_applied_action_meets_the_barrier(avoid_model):
    """On states of a band near the boundary: rows that were projected meet ``w . a >= b`` (the
    barrier condition), unchanged rows keep the agent's exact action, infeasible rows and rows
    whose projection failed the look-ahead got the switching backup's action."""
    vf, cert = avoid_model
    venv = _venv(1)
    smooth = SafetyFilter.for_env(venv, vf, cert, margin=0.02, mode="barrier", gamma=10.0)
    switch = SafetyFilter.for_env(venv, vf, cert, margin=0.02)
    x, a = _band_states(vf)
    applied, info = smooth.filter(x, a)
    w, b, _, _ = smooth.barrier_halfspace(x, vf.system.horizon)
    moved = info.active & ~info.fallback
    assert int(moved.sum()) > 10 and int(info.infeasible.sum()) > 0
    assert bool((w[moved] * applied[moved].double()).sum(-1).ge(b[moved] - 1e-5).all())
    keep = ~info.active
    assert torch.equal(applied[keep], a[keep])
    assert bool((~smooth.passes(info.lookahead_value[info.fallback & ~info.infeasible])).all())
    fb = torch.nonzero(info.fallback).flatten()
    assert torch.equal(applied[fb], switch.safe_action(x[fb], vf.system.horizon))
    assert bool(torch.isfinite(info.plan_elapsed[fb]).all())
    assert bool(torch.isnan(info.plan_elapsed[~info.fallback]).all())


@pytest.mark.parametrize("mode", ["smooth", "barrier"])
def test_smooth_reach_runs_and_keeps_passing_actions(mode):
    vf, cert = load_verified("dubins3d-reach")
    env = VectorSafetyFilterWrapper(_venv(64, "hj_envs/Dubins3DReach-v0"), vf, cert, margin=0.0,
                                    mode=mode)
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    changed = 0
    for _ in range(20):
        a = rng.uniform(-1, 1, (64, 1)).astype(np.float32)
        _, _, _, _, info = env.step(a)
        same = ~info["filter_active"]
        assert np.array_equal(info["applied_action"][same], a[same])
        assert not (info["filter_fallback"] & ~info["filter_active"]).any()
        changed += int(info["filter_active"].sum())
    assert changed > 0


def test_smooth_and_gamma_errors(avoid_model):
    vf, cert = avoid_model
    with pytest.raises(ValueError, match="gamma applies to mode='barrier' only"):
        SafetyFilter(vf, cert, 0.0, dt=0.05, gamma=1.0)
    with pytest.raises(ValueError, match="gamma applies to mode='barrier' only"):
        SafetyFilter(vf, cert, 0.0, "smooth", dt=0.05, gamma=1.0)
    for bad in (0.0, -1.0, float("inf")):
        with pytest.raises(ValueError, match="gamma must be finite and > 0"):
            SafetyFilter(vf, cert, 0.0, "barrier", dt=0.05, gamma=bad)
    f = SafetyFilter(vf, cert, 0.0, "barrier", dt=0.05)
    assert f.gamma == pytest.approx(0.25 / 0.05)
    with pytest.raises(ValueError, match="hold applies to mode='smooth' only"):
        SafetyFilter(vf, cert, 0.0, "barrier", dt=0.05, hold=2)
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match="hold must be an integer >= 0"):
            SafetyFilter(vf, cert, 0.0, "smooth", dt=0.05, hold=bad)
    assert SafetyFilter(vf, cert, 0.0, "smooth", dt=0.05, hold=0).hold == 0
    with pytest.raises(ValueError, match="anticipate applies to mode='smooth' only"):
        SafetyFilter(vf, cert, 0.0, "switch", dt=0.05, anticipate=1)
    for bad in (-1, 0.5):
        with pytest.raises(ValueError, match="anticipate must be an integer >= 0"):
            SafetyFilter(vf, cert, 0.0, "smooth", dt=0.05, anticipate=bad)


# ---------------------------------------------------------------------- default margin
def test_default_margin_is_the_one_step_value_change(avoid_model):
    vf, cert = avoid_model
    env = gym.make(AVOID)
    core = SafetyFilter.for_env(env, vf, cert)
    want = step_value_change(vf, env, core.delta, 4096, 0)
    assert core.margin == want > 0.02
    assert core.margin_source == "step_value_change(samples=4096, seed=0)"
    explicit = SafetyFilter.for_env(env, vf, cert, margin=0.0)
    assert explicit.margin == 0.0 and explicit.margin_source == "explicit"
    venv = VectorSafetyFilterWrapper(_venv(2), vf, cert)
    assert venv.margin == core.margin and venv.margin_source == core.margin_source
    other = SafetyFilter.for_env(env, vf, cert, margin_samples=512, margin_seed=3)
    assert other.margin != core.margin and "samples=512, seed=3" in other.margin_source
    with pytest.raises(ValueError, match="margin_samples"):
        SafetyFilter.for_env(env, vf, cert, margin_samples=0)


# ---------------------------------------------------------------------- safe-RL adapters
def test_cost_env_six_tuple_and_back(avoid_model):
    vf, cert = avoid_model
    for make in (lambda: gym.make(AVOID),
                 lambda: SafetyFilterWrapper(gym.make(AVOID), vf, cert, margin=0.02)):
        plain, six, five = make(), CostEnv(make()), CostInfoEnv(CostEnv(make()))
        for e in (plain, six, five):
            e.reset(seed=3)
        costs = []
        for _ in range(40):
            a = np.array([1.0], np.float32)  # circle into the obstacle (unfiltered)
            o, r, te, tr, info = plain.step(a)
            o6, r6, c6, te6, tr6, info6 = six.step(a)
            o5, r5, te5, tr5, info5 = five.step(a)
            assert isinstance(c6, float) and c6 == info["cost"] == info5["cost"]
            assert np.array_equal(o, o6) and np.array_equal(o, o5)
            assert (r, te, tr) == (r6, te6, tr6) == (r5, te5, tr5)
            costs.append(c6)
            if te or tr:
                break
        assert len(costs) > 1
    # the unfiltered circling car reaches the obstacle: the adapter reports cost 1 there
    e = CostEnv(gym.make(AVOID))
    e.reset(options={"state": np.array([0.0, 0.0, 0.0])})  # inside the obstacle disk
    assert e.step(np.zeros(1, np.float32))[2] == 1.0


def test_vector_cost_env_and_errors(avoid_model):
    vf, cert = avoid_model
    six = VectorCostEnv(VectorSafetyFilterWrapper(_venv(8), vf, cert, margin=0.02))
    five = VectorCostInfoEnv(VectorCostEnv(_venv(8)))
    six.reset(seed=0)
    five.reset(seed=0)
    a = np.zeros((8, 1), np.float32)
    _, _, cost, _, _, info = six.step(a)
    assert cost.shape == (8,) and cost.dtype == np.float64 and np.array_equal(cost, info["cost"])
    _, _, _, _, info5 = five.step(a)
    assert info5["cost"].shape == (8,) and info5["_cost"].all()
    with pytest.raises(KeyError, match="no 'risk' entry"):
        e = CostEnv(gym.make(AVOID), cost_key="risk")
        e.reset(seed=0)
        e.step(np.zeros(1, np.float32))
    with pytest.raises(ValueError, match="got 5 items"):
        e = CostInfoEnv(gym.make(AVOID))
        e.reset(seed=0)
        e.step(np.zeros(1, np.float32))


def test_reach_dtau_exact_and_finite_difference_agree():
    """The reach barrier's ``dV/dtau``: the network's exact ``value_gradient_dtau`` and the finite
    difference used for bare value functions give the same half-space up to the difference's
    error (``b`` within 0.05 where its median size is several units), and the term matters."""
    vf, cert = load_verified("dubins3d-reach")
    f = SafetyFilter(vf, cert, 0.0, "barrier", dt=0.02)
    gen = torch.Generator().manual_seed(0)
    x = vf.system.sample_domain(2000, generator=gen).double()
    tau = torch.rand(2000, generator=gen).double() * vf.system.horizon
    w1, b1, _, _ = f.barrier_halfspace(x, tau)

    class Bare:  # the value-function contract only: no value_gradient_dtau
        system = vf.system

        def value(self, x, t):
            return vf.value(x, t)

        def value_and_gradient(self, x, t):
            return vf.value_and_gradient(x, t)

    f.value_function = Bare()
    w2, b2, _, _ = f.barrier_halfspace(x, tau)
    assert torch.equal(w1, w2) and float((b1 - b2).abs().max()) < 0.05
    with torch.no_grad():
        _, _, dv = vf.value_gradient_dtau(x.float(), tau.float())
    assert float(dv.abs().max()) > 0.5  # a real tau term, not a vacuous comparison
