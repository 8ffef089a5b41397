"""Plan checks that run ahead of the plan (``plan_pace > 0``, the default for deterministic avoid
systems; :mod:`safety_filter.filtering.ahead`): each running plan's shadow simulation, pinned
against the env itself, kept across a vector env's autoresets, and the default filter on the
certified 9-D starts where the filter without plan checks lets a do-nothing agent collide."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import hj_envs  # noqa: F401  (registers the env ids)
from safety_filter.filtering.core import SafetyFilter
from safety_filter.integrations.starts import in_certified_set, sample_certified_starts
from safety_filter.integrations.vector import VectorSafetyFilterWrapper, run_first_episodes
from safety_filter.trust.shipped import load_verified

torch.set_num_threads(1)
AVOID, MULTI = "hj_envs/Dubins3DAvoid-v0", "hj_envs/MultiVehicleCollision-v0"

#: starts 656, 1661, 1720 and 2191 of ``sample_certified_starts(vf, cert, 4096, seed=0)`` for the
#: shipped 9-D model: the zero-action agent collides from each (steps 18, 14, 54 and 34) behind
#: the band-level switch filter without plan checks (``plan_check=0``)
ZERO_AGENT_COLLIDING_9D = [
    [-0.16180038452148438, -0.7548075914382935, 0.20856845378875732, 0.19324266910552979,
     -0.4411501884460449, -0.28834497928619385, 0.9260194301605225, -1.7200108766555786,
     1.291619062423706],
    [0.7184625864028931, 0.1800076961517334, 0.7513525485992432, -0.33519577980041504,
     -0.07820236682891846, -0.3969813585281372, -1.778257131576538, -2.7271785736083984,
     -0.40442824363708496],
    [0.34520232677459717, -0.7249584197998047, -0.5085015296936035, -0.5104179382324219,
     0.8495560884475708, -0.8839919567108154, 0.7936482429504395, 0.40354394912719727,
     2.0371878147125244],
    [-0.7151638269424438, -0.8853278160095215, 0.18932223320007324, 0.6728794574737549,
     0.93587327003479, 0.9558794498443604, 1.0383341312408447, -2.126249313354492,
     -2.2820863723754883],
]


def _near_boundary(vf, n: int, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    x = torch.tensor(rng.uniform([-1, -1, -np.pi], [1, 1, np.pi], (4000, 3)))
    with torch.no_grad():
        v = vf.value(x.float(), vf.system.horizon)
    return x[(v > -0.03) & (v < 0.03) & (vf.system.target(x) > 0)][:n]


def test_a_shadow_is_the_env_rolled_out_under_the_plan():
    """A new shadow advanced ``H K`` steps holds exactly the states the env reaches under the
    plan's actions (``safe_action`` at ``tau = T - (k mod K) dt``), and it fails exactly where
    :meth:`plan_safe` (the synchronous check) fails: brute force against ``env.step``."""
    vf, cert = load_verified("dubins3d-avoid")
    env = gym.make(AVOID)
    core = SafetyFilter.for_env(env, vf, cert, margin=0.02)
    x = _near_boundary(vf, 24)
    k_plan, horizon, h = core.plan_steps(), vf.system.horizon, core.plan_check
    assert h == 2 and core.plan_pace == 2 and k_plan == 20
    sh = core._shadow_buffers(x, x.shape[0])
    rows = torch.arange(x.shape[0])
    sh["traj"][rows, 0] = x
    sh["failed"][rows] = vf.system.target(x) <= 0
    core._advance_shadows(sh, rows, torch.full_like(rows, h * k_plan))
    assert (~sh["failed"]).tolist() == core.plan_safe(x, h).tolist()
    assert sh["failed"].any() and (~sh["failed"]).any()  # both outcomes present
    for i, row in enumerate(x):
        env.reset(options={"state": row.numpy()})
        for k in range(int(sh["head"][i])):
            a = core.safe_action(torch.tensor(env.unwrapped.state)[None],
                                 max(horizon - (k % k_plan) * core.dt, 0.0))
            env.step(a[0].numpy())
            np.testing.assert_allclose(env.unwrapped.state, sh["traj"][i, k + 1].numpy(),
                                       rtol=0, atol=1e-9)
        stopped = int(sh["head"][i]) < h * k_plan
        assert stopped == bool(sh["failed"][i])  # a shadow stops where it enters the target


def test_shadows_follow_their_plans_through_restarts_and_autoresets():
    """Behind the vector wrapper (which filters only the rows not resetting, so the batch
    changes size), every continuing plan finds its shadow: none is lost, over several episodes
    per row with plan restarts, and the shadows advance ``plan_pace`` steps per call."""
    vf, cert = load_verified("multi-vehicle-collision")
    n = 48
    venv = gym.make_vec(MULTI, num_envs=n, vectorization_mode="vector_entry_point")
    env = VectorSafetyFilterWrapper(venv, vf, cert)
    env.reset(seed=3)
    on_plan = 0
    for _ in range(250):  # 100-step episodes: every row resets twice
        _, _, _, _, info = env.step(np.zeros((n, 3), np.float32))
        on_plan += int(np.isfinite(info["backup_tau"]).sum())
    counts = env.filter.shadow_counts
    assert env.restarts > 0 and counts["matched"] > 5 * counts["started"] > 0
    assert counts["lost"] == 0
    # every backup row-step either started a shadow or matched one (rescued rows leave the plan)
    assert counts["started"] + counts["matched"] == on_plan + env.rescues


@pytest.mark.parametrize("plan_check", [0, None])
def test_default_filter_keeps_a_do_nothing_agent_safe_from_certified_9d_starts(plan_check):
    """The four certified starts from which the zero-action agent collides behind the filter
    without plan checks: at the defaults (plan checks two horizons ahead) none collides."""
    vf, cert = load_verified("multi-vehicle-collision")
    starts = np.array(ZERO_AGENT_COLLIDING_9D)
    assert in_certified_set(vf, cert, starts).all()
    venv = gym.make_vec(MULTI, num_envs=len(starts), vectorization_mode="vector_entry_point")
    env = VectorSafetyFilterWrapper(venv, vf, cert, plan_check=plan_check)
    out = run_first_episodes(env, lambda o: np.zeros((o.shape[0], 3), np.float32), 0,
                             {"state": starts})
    if plan_check == 0:
        assert out["failures"] == len(starts)  # the run is not vacuous
    else:
        assert env.filter.plan_check == 2 and out["failures"] == 0
        assert env.filter.shadow_counts["started"] > 0


def test_row_ids_are_checked():
    vf, cert = load_verified("dubins3d-avoid")
    core = SafetyFilter.for_env(gym.make(AVOID), vf, cert, margin=0.02)
    x = torch.zeros(2, 3, dtype=torch.float64)
    a = torch.zeros(2, 1)
    with pytest.raises(ValueError, match="distinct integers"):
        core.filter(x, a, row_ids=torch.tensor([1, 1]))
    with pytest.raises(ValueError, match="distinct integers"):
        core.filter(x, a, row_ids=torch.tensor([0]))


def test_sample_certified_starts_reproduces_the_pinned_starts():
    """The pinned starts are rows of the seeded sample (so the test above speaks about it)."""
    vf, cert = load_verified("multi-vehicle-collision")
    starts = sample_certified_starts(vf, cert, 2192, 0)
    np.testing.assert_array_equal(np.asarray(starts)[[656, 1661, 1720, 2191]],
                                  np.array(ZERO_AGENT_COLLIDING_9D))


def test_plan_checks_default_on_for_deterministic_avoid_filters_only():
    """``plan_check=None``: two horizons for a deterministic avoid filter, off for a reach filter
    and for a system with a disturbance input (its check is synchronous and costs a simulation
    per adversary member)."""
    for name, env_id, want in (("dubins3d-avoid", AVOID, 2), ("dubins3d-reach",
                                                              "hj_envs/Dubins3DReach-v0", 0),
                               ("air3d", "hj_envs/Air3D-v0", 0)):
        vf, cert = load_verified(name)
        core = SafetyFilter.for_env(gym.make(env_id), vf, cert, margin=0.02)
        assert core.plan_check == want, name
