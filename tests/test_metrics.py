"""Monte-Carlo metrics against hand-computed areas (disks in the square [-1, 1]^2, area 4)."""

import math
from pathlib import Path

import pytest
import torch

from hj_envs.ground_truth import load_ground_truth
from hj_envs.metrics import (
    brt_iou,
    brt_volume_fraction,
    compare_sets,
    policy_rollout,
    sample_in_set,
    set_volumes,
    value_error,
)
from hj_envs.systems import SingleIntegrator, analytic_value_function
from hj_envs.value import AnalyticValueFunction

N = 200_000
TOL = 4e-3  # > 4 standard errors of a fraction estimated from N samples


def disk(system, r, center=(0.0, 0.0)):
    c = torch.tensor(center)

    def fn(x, tau):
        return (x - c.to(x)).norm(dim=-1) - r

    return AnalyticValueFunction(system, fn, name=f"disk{r}@{center}")


def test_concentric_disks_avoid():
    system = SingleIntegrator(dim=2, mode="avoid")
    small, big = disk(system, 0.3), disk(system, 0.5)
    res = compare_sets(small, big, delta=0.2, n_samples=N, seed=0)
    annulus = math.pi * (0.5**2 - 0.3**2) / 4
    assert res.iou == pytest.approx(0.09 / 0.25, abs=TOL)
    # learned BRT too small: annulus states are called safe but are unsafe
    assert res.false_safe == pytest.approx(annulus, abs=TOL)
    assert res.false_unsafe == 0.0
    assert res.learned_fraction == pytest.approx(1 - math.pi * 0.09 / 4, abs=TOL)
    assert res.true_fraction == pytest.approx(1 - math.pi * 0.25 / 4, abs=TOL)
    assert res.learned_brt_fraction + res.learned_fraction == pytest.approx(1.0)
    assert res.true_volume == pytest.approx(4 * res.true_fraction)
    # delta = 0.2 recovers exactly the true set
    assert res.recovered_iou == pytest.approx(1.0, abs=1e-4)
    assert res.recovered_false_safe < 1e-4 and res.recovered_false_unsafe < 1e-4
    assert res.recovered_fraction == pytest.approx(res.true_fraction, abs=1e-4)
    # the other way round: conservative, never false-safe
    res2 = compare_sets(big, small, n_samples=N, seed=0)
    assert res2.false_safe == 0.0 and res2.false_unsafe == pytest.approx(annulus, abs=TOL)


def test_concentric_disks_reach_and_predicate_truth():
    system = SingleIntegrator(dim=2, mode="reach")
    small = disk(system, 0.3)
    truth = lambda x: x.norm(dim=-1) <= 0.5  # noqa: E731 - a set predicate
    res = compare_sets(small, truth, delta=-0.1, n_samples=N, seed=3)
    annulus = math.pi * (0.5**2 - 0.3**2) / 4
    # reach: the learned reach set (small disk) is inside the true one: conservative
    assert res.false_safe == 0.0
    assert res.false_unsafe == pytest.approx(annulus, abs=TOL)
    assert res.learned_fraction == pytest.approx(math.pi * 0.09 / 4, abs=TOL)
    assert res.recovered_fraction == pytest.approx(math.pi * 0.04 / 4, abs=TOL)
    v = set_volumes(small, truth, delta=-0.1, n_samples=N, seed=3)
    assert v["learned_fraction"] == res.learned_fraction
    assert v["true_volume"] == pytest.approx(math.pi * 0.25, abs=4 * TOL)
    assert v["recovered_volume"] == pytest.approx(math.pi * 0.04, abs=4 * TOL)


def test_offset_disks_lens_iou_and_seeding():
    system = SingleIntegrator(dim=2, mode="avoid")
    r, d = 0.4, 0.4
    a, b = disk(system, r, (-d / 2, 0.0)), disk(system, r, (d / 2, 0.0))
    lens = 2 * r * r * math.acos(d / (2 * r)) - (d / 2) * math.sqrt(4 * r * r - d * d)
    union = 2 * math.pi * r * r - lens
    iou = brt_iou(a, b, n_samples=N, seed=5)
    assert iou == pytest.approx(lens / union, abs=2 * TOL)
    assert brt_iou(a, b, n_samples=N, seed=5) == iou            # same seed, same number
    assert brt_iou(a, b, n_samples=N, seed=6) != iou
    assert brt_volume_fraction(a, n_samples=N, seed=1) == pytest.approx(math.pi * r * r / 4,
                                                                        abs=TOL)


def test_value_error_statistics():
    system = SingleIntegrator(dim=2, mode="reach")
    exact = analytic_value_function(system)
    shifted = AnalyticValueFunction(system, lambda x, t: exact.fn(x, t) + 0.2, name="shift")
    e = value_error(shifted, exact, n_samples=5000, seed=0)
    assert e["mean_abs"] == pytest.approx(0.2) and e["max_abs"] == pytest.approx(0.2)
    assert e["rmse"] == pytest.approx(0.2) and e["mean"] == pytest.approx(0.2)
    # with random tau the reach value differs from l = ||x|| - R by min(||x||, tau):
    # E[min(||x||, tau)] for x uniform in the square and tau uniform in [0, 1] (brute force)
    target = AnalyticValueFunction(system, lambda x, t: x.norm(dim=-1) - 0.25, name="l")
    e2 = value_error(target, exact, n_samples=N, seed=1)
    g = torch.Generator().manual_seed(9)
    x = 2 * torch.rand(N, 2, generator=g, dtype=torch.float64) - 1
    t = torch.rand(N, generator=g, dtype=torch.float64)
    assert e2["mean_abs"] == pytest.approx(float(torch.minimum(x.norm(dim=-1), t).mean()), abs=TOL)
    assert e2["mean"] > 0 and e2["max_abs"] <= 1.0 + 1e-9


def test_rollout_of_the_exact_reach_policy_attains_the_value():
    system = SingleIntegrator(dim=2, mode="reach")
    exact = analytic_value_function(system)
    g = torch.Generator().manual_seed(0)
    ang = 2 * math.pi * torch.rand(64, generator=g, dtype=torch.float64)
    rad = 1.05 + 0.3 * torch.rand(64, generator=g, dtype=torch.float64)  # never reaches 0
    x0 = torch.stack([rad * torch.cos(ang), rad * torch.sin(ang)], -1)
    traj, J = policy_rollout(exact, x0, dt=0.05)
    assert traj.shape == (21, 64, 2)
    assert torch.allclose(J, exact.value(x0, 1.0), atol=1e-9)


def test_rollouts_on_the_dubins_fixture_agree_with_its_value():
    """The grid value function's induced policy attains its value (the fixtures' quality)."""
    vf = load_ground_truth(Path(__file__).parent / "fixtures" / "dubins3d-avoid-gt.npz")
    x0 = sample_in_set(vf, 400, seed=0, level=0.0)
    assert torch.all(vf.value(x0, 1.0) > 0)
    _, J = policy_rollout(vf, x0, dt=0.01, method="rk4", record=False)
    v0 = vf.value(x0, 1.0)
    assert (J - v0).abs().mean() < 0.01
    assert not torch.any((J <= 0) & (v0 > 0.03))  # no violation beyond grid error
    x_in = sample_in_set(vf, 200, seed=1, level=0.0, assured=False)
    assert torch.all(vf.value(x_in, 1.0) <= 0)
