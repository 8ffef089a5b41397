"""The sampled-data robust backup of disturbance systems (Lookahead.robust_step): its choice is the
best candidate by a brute-force worst case over the disturbance box's corners, it is the default
only where there is a disturbance input, and on Air3D it keeps certified starts that the
value-induced backup loses to the env's pursuer."""

import itertools

import gymnasium as gym
import numpy as np
import pytest
import torch

import hj_envs  # noqa: F401  (registers the env ids)
from safety_filter import SafetyFilter, VectorSafetyFilterWrapper
from safety_filter.trust.shipped import load_verified


def _filter(name, env_id, **kw):
    vf, cert = load_verified(name)
    return vf, cert, SafetyFilter.for_env(gym.make(env_id), vf, cert, **kw)


def test_defaults_follow_the_disturbance_input():
    assert _filter("air3d", "hj_envs/Air3D-v0")[2].backup == "robust"
    assert _filter("dubins3d-avoid-wind", "hj_envs/Dubins3DAvoidWind-v0")[2].backup == "robust"
    assert _filter("dubins3d-avoid", "hj_envs/Dubins3DAvoid-v0")[2].backup == "value"
    with pytest.raises(ValueError, match="needs a system with a disturbance input"):
        _filter("dubins3d-avoid", "hj_envs/Dubins3DAvoid-v0", backup="robust")
    with pytest.raises(ValueError, match="backup must be one of"):
        _filter("air3d", "hj_envs/Air3D-v0", backup="greedy")


def test_robust_step_is_the_best_candidate_by_brute_force():
    vf, _, f = _filter("air3d", "hj_envs/Air3D-v0")
    gen = torch.Generator().manual_seed(5)
    lo = torch.tensor(vf.system.domain_low, dtype=torch.float64)
    hi = torch.tensor(vf.system.domain_high, dtype=torch.float64)
    x = lo + (hi - lo) * torch.rand(256, 3, generator=gen, dtype=torch.float64)
    tau = 0.6
    value_action, _ = _filter("air3d", "hj_envs/Air3D-v0", backup="value")[2] \
        .safe_action_and_gradient(x, tau)
    chosen = f.safe_action(x, tau)
    d_lo, d_hi = vf.system.disturbance_set.bounds
    corners = list(itertools.product(*zip(d_lo, d_hi)))

    def worst(a):  # min over the corners of V one env step ahead, at tau - dt
        vals = []
        for c in corners:
            d = torch.tensor(c, dtype=torch.float64).expand(x.shape[0], -1)
            nxt = f.lookahead(x, f.control_of(a), d)
            vals.append(vf.value(nxt.to(torch.float32), tau - f.dt))
        return torch.stack(vals).min(0).values

    cands = [value_action] + [torch.full_like(value_action, c) for c in (-1.0, 1.0, 0.0)]
    table = torch.stack([worst(a) for a in cands])  # [4, B]
    got = worst(chosen)
    assert torch.allclose(got, table.max(0).values, atol=1e-6)
    assert (got >= table[0] - 1e-6).all()  # never worse than the value-induced action
    is_cand = torch.stack([(chosen - a).abs().max(-1).values < 1e-6 for a in cands]).any(0)
    assert is_cand.all()
    assert (table.max(0).values > table[0] + 1e-4).any()  # it does change some choices


def test_air3d_certified_starts_the_value_backup_loses_are_kept():
    """From 4,096 starts uniform on the shipped Air3D certified set (seed 0), the env's
    pure-pursuit pursuer captures a few rows behind the filter with the value-induced backup and
    none with the robust one (benchmarks/episode_promise.py measures all 4,096)."""
    from safety_filter.integrations.starts import sample_certified_starts
    from safety_filter.integrations.vector import run_first_episodes, vector_pursuit_policy

    vf, cert = load_verified("air3d")
    starts = sample_certified_starts(vf, cert, 4096, 0)
    lost = {}
    for backup in ("value", "robust"):
        env = VectorSafetyFilterWrapper(
            gym.make_vec("hj_envs/Air3D-v0", num_envs=len(starts),
                         vectorization_mode="vector_entry_point"), vf, cert, backup=backup)
        lost[backup] = run_first_episodes(env, vector_pursuit_policy(env), 0,
                                          {"state": starts})["failures"]
    assert lost["value"] >= 1 and lost["robust"] == 0, lost
    assert np.isfinite(starts).all()
