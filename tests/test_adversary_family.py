"""Verification rollouts against an adversary family: best response, random signals, falsifier."""

import math

import pytest
import torch

from hj_envs.integrators import step_tensor
from hj_envs.systems import Dubins3D
from hj_envs.value import AnalyticValueFunction
from safety_filter.verification.rollout import (
    RolloutConfig,
    _rollout_chunk,
    random_signals,
    rollout,
)

WIND = 0.15


def _wrong_value():
    """V = -l: its gradient points the wrong way, so the wind's best response to it blows the car
    *away* from the obstacle; the true worst wind blows towards it."""
    s = Dubins3D(wind=WIND)
    return AnalyticValueFunction(s, lambda x, tau: -s.target(x), name="minus-l")


def _ring(n: int, gap: float = 0.03, seed: int = 0) -> torch.Tensor:
    """States just outside the obstacle, heading along the tangent (the car alone never hits)."""
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(n, generator=g) * 2 * math.pi
    r = 0.25 + gap * torch.rand(n, generator=g)
    return torch.stack([r * torch.cos(a), r * torch.sin(a),
                        torch.remainder(a + math.pi / 2 + math.pi, 2 * math.pi) - math.pi], -1)


BASE = RolloutConfig(dt=0.01)


def test_the_best_response_to_a_wrong_value_misses_what_the_family_finds():
    vf, x = _wrong_value(), _ring(256)
    alone = rollout(vf, x, BASE)
    assert int(alone.failed.sum()) == 0  # the learned adversary helps the car
    randoms = rollout(vf, x, RolloutConfig(dt=0.01, random_signals=8, signal_period=0.25))
    assert int(randoms.failed.sum()) > 64 and randoms.member_steps["random"] > 0


def test_the_falsifier_finds_what_an_exhaustive_search_finds():
    """With 2 pieces and a 2-D box there are 16 bang-bang sequences: try them all. The falsifier
    draws from the same sequences, so it flags no state the exhaustive search passes, and it
    finds (nearly) every state the search fails."""
    vf, x = _wrong_value(), _ring(256, gap=0.05, seed=4)
    cfg = RolloutConfig(dt=0.01, falsifier_iterations=3, falsifier_samples=8, falsifier_pieces=2)
    exhaustive = torch.zeros(x.shape[0], dtype=torch.bool)
    corners = torch.tensor([[-WIND, -WIND], [-WIND, WIND], [WIND, -WIND], [WIND, WIND]],
                           dtype=torch.float64)
    for a in corners:
        for b in corners:
            seq = torch.stack([a, b])

            def dist(k, idx, x, seq=seq):
                return seq[min(int(math.floor(k * 0.01 / 0.5 + 1e-9)), 1)].expand(idx.shape[0], -1)

            with torch.no_grad():
                f, _, _, _ = _rollout_chunk(vf, x, BASE, False, dist)
            exhaustive |= f
    found = rollout(vf, x, cfg)
    assert 32 < int(exhaustive.sum()) < 256  # some states can be pushed in, not all
    assert not bool((found.failed & ~exhaustive).any())
    assert int(found.failed.sum()) >= 0.9 * int(exhaustive.sum())
    assert found.member_steps["falsifier"] > 0


def test_random_signal_failures_are_real_trajectories():
    """Replay every random signal by hand (the same control policy, the signal as the wind): the
    family's flags are exactly the OR over the signals, OR the best response."""
    vf, x = _wrong_value(), _ring(128, seed=1)
    cfg = RolloutConfig(dt=0.01, random_signals=5, signal_period=0.2, shortcuts=False)
    sigs = random_signals(vf.system, cfg)
    assert sigs.shape == (5, 5, 2) and bool((sigs.abs() == WIND).all())
    want = rollout(vf, x, BASE).failed.clone()
    s, K = vf.system, cfg.steps(1.0)
    for sig in sigs:
        xk, hit = x.double(), torch.zeros(x.shape[0], dtype=torch.bool)
        hit |= s.target(xk) <= 0
        for k in range(K):
            _, grad = vf.value_and_gradient(xk.float(), 1.0 - k * cfg.dt)
            u = s.optimal_control(xk.float(), grad).double()
            d = sig[min(int(math.floor(k * cfg.dt / 0.2 + 1e-9)), 4)].expand(x.shape[0], -1)
            xk = step_tensor(s, xk, u, cfg.dt, cfg.integrator, d)
            hit |= s.target(xk) <= 0
        want |= hit
    got = rollout(vf, x.double(), cfg).failed
    assert torch.equal(got, want)


def test_family_flags_include_the_best_response_and_replay_exactly():
    vf = _wrong_value()
    x = vf.system.sample_domain(240, generator=torch.Generator().manual_seed(3))
    cfg = RolloutConfig(dt=0.01, random_signals=3, falsifier_iterations=2, falsifier_samples=4,
                        falsifier_pieces=3, batch_size=100)
    a, b = rollout(vf, x, cfg), rollout(vf, x, cfg)
    assert torch.equal(a.failed, b.failed) and a.state_steps == b.state_steps  # audits replay
    assert bool((a.failed | ~rollout(vf, x, BASE).failed).all())  # superset of the best response
    assert sum(a.member_steps.values()) == a.state_steps


def test_full_rollouts_report_the_worst_margin_over_the_family():
    vf, x = _wrong_value(), _ring(64, seed=2)
    alone = rollout(vf, x, BASE, full=True)
    fam = rollout(vf, x, RolloutConfig(dt=0.01, random_signals=4, signal_period=0.25), full=True)
    assert bool((fam.cost <= alone.cost + 1e-7).all()) and bool((fam.cost < alone.cost).any())
    assert torch.equal(fam.failed, fam.cost <= 0)


def test_family_settings_are_checked_and_default_to_the_best_response():
    assert not RolloutConfig().has_family
    assert RolloutConfig.from_record({"dt": 0.01, "integrator": "euler", "batch_size": 10,
                                      "shortcuts": True}).adversary() == {
        "members": ["best-response"], "seed": 0}
    fam = RolloutConfig(random_signals=2, falsifier_iterations=1).adversary()
    assert fam["members"] == ["best-response", "random", "falsifier"]
    for bad in ({"random_signals": -1}, {"falsifier_samples": 1}, {"signal_period": 0.0},
                {"falsifier_elite": 8}):
        with pytest.raises(ValueError):
            RolloutConfig(**bad)
    with pytest.raises(ValueError, match="disturbance input"):
        calm = Dubins3D()
        rollout(AnalyticValueFunction(calm, lambda x, tau: calm.target(x), name="l"),
                calm.sample_domain(4), RolloutConfig(random_signals=1))


def test_a_family_certificate_names_its_adversary_and_audits_exactly():
    from safety_filter import verify
    from safety_filter.verification.audit import audit
    from safety_filter.verification.result import record_to_result

    s = Dubins3D(wind=WIND)
    vf = AnalyticValueFunction(s, lambda x, tau: s.target(x), name="l")
    cfg = RolloutConfig(dt=0.01, random_signals=2, signal_period=0.25, falsifier_iterations=1,
                        falsifier_samples=4, falsifier_pieces=2)
    res = verify(vf, 0.1, 1e-2, seed=0, method="paper", rollout_config=cfg, progress=False,
                 dt_check_samples=0)
    d = res.to_dict()
    assert d["adversary"]["members"] == ["best-response", "random", "falsifier"]
    assert "not a worst case over all disturbance signals" in d["guarantee"]
    assert "2 random bang-bang signals" in d["guarantee"]
    again = record_to_result(d)
    assert again.adversary == d["adversary"]
    assert res.certified and res.delta > 0
    report = audit(d, vf, exact=True)
    assert report.matches, report.summary()
