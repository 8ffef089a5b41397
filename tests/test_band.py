"""Band certificates (safety_filter.verification.band): the band where the filter switches, certified with
samples of the band alone; a band that fails raises the filter's level inside it."""

import math
from types import SimpleNamespace

import pytest
import torch

from hj_envs.systems import SingleIntegrator, analytic_value_function
from hj_envs.value import AnalyticValueFunction, ShiftedValueFunction, ValueFunction
from safety_filter import RolloutConfig, rollout, verify
from safety_filter.verification.band import (
    certify_band,
    filter_level,
    load_band,
    step_value_change,
    write_band,
)
from safety_filter.verification.sampling import sample_level_set
from safety_filter.verification.scenario import clopper_pearson_upper

T, R = 0.5, 0.25
FAST = {"rollout_config": RolloutConfig(dt=0.05), "progress": False, "shard_size": 512,
        "dt_check_samples": 0}


class _Bump(ValueFunction):
    """``||x|| - R + h exp(-||x - p||^2 / (2 s^2))``: wrongly safe inside the disk near ``p``."""

    def __init__(self, system, center, height, width):
        self.base, self.system = analytic_value_function(system), system
        self.center, self.height, self.width = torch.tensor(center), height, width

    def value(self, x, tau):
        d2 = ((x - self.center.to(x)) ** 2).sum(-1)
        return self.base.value(x, tau) + self.height * torch.exp(-d2 / (2 * self.width**2))

    def fingerprint(self):
        return {"kind": "test-band-bump", "sha256": "1" * 64}


def _si():
    return SingleIntegrator(mode="avoid", horizon=T, radius=R)


def test_exact_value_band_is_clean_and_sampled_from_the_band():
    """``V = max(||x|| - R, 0) + c``: every failing state (the disk) has ``V = c`` exactly, so
    delta-hat is ``c`` and the band above it holds no failing state."""
    c, w = 0.15, 0.05
    vf = AnalyticValueFunction(_si(), lambda x, tau: torch.clamp(x.norm(dim=-1) - R, min=0) + c,
                               name="flat-disk")
    res = verify(vf, 0.02, 1e-3, seed=0, **FAST)
    assert res.delta == pytest.approx(c)
    band = certify_band(vf, res, w, robust_k=0)
    assert band["failures_at_delta"] == 0 and not band["raised"]
    assert band["filter_delta"] == res.delta and band["status"] == "converged"
    n = band["samples"]
    assert band["bound_at_delta"] == pytest.approx(clopper_pearson_upper(0, n, 1e-3))
    assert band["bound_at_delta"] == pytest.approx(1 - 1e-3 ** (1 / n), rel=1e-6)
    area = math.pi * ((R + w) ** 2 - R**2) / 4.0  # the band: the annulus R < r <= R + w
    assert band["band_fraction_at_delta"] == pytest.approx(area, rel=0.15)
    assert "Band certificate" in band["statement"] and "At delta-hat" in band["statement"]
    res.band = band
    assert band["statement"] in res.guarantee and "band (width" in res.summary()
    assert filter_level(res) == res.delta


def test_sampled_band_states_lie_in_the_band():
    vf = analytic_value_function(_si())
    x, v, _, _ = sample_level_set(vf, 500, 0.1, torch.Generator().manual_seed(0), torch.float32,
                                  "cpu", width=0.05)
    assert bool(((v > 0.1) & (v <= 0.15)).all())
    r = x.norm(dim=-1)
    assert bool(((r > R + 0.1 - 1e-6) & (r <= R + 0.15 + 1e-6)).all())


def test_a_failing_band_raises_the_filter_level_inside_it():
    vf = _Bump(_si(), (R, 0.0), 0.1, 0.03)
    for seed in range(20):  # a coarse verification that missed the small wrongly safe bump
        res = verify(vf, 0.1, 1e-3, seed=seed, method="paper", **FAST)
        if res.certified and res.delta < 0.02:
            break
    assert res.certified and res.delta < 0.02
    band = certify_band(vf, res, 0.1, epsilon=0.05)
    assert band["failures_at_delta"] > 0 and band["bound_at_delta"] > 0.05
    assert band["raised"] and band["status"] == "converged" and band["filter_delta"] > res.delta
    assert "raised" in band["statement"]
    # brute force: the raised band fails (far) less than its epsilon
    g = torch.Generator().manual_seed(11)
    x, _, _, _ = sample_level_set(vf, 20_000, band["filter_delta"], g, torch.float32, "cpu",
                                  width=0.1)
    failed = rollout(vf, x, FAST["rollout_config"]).failed
    assert float(failed.float().mean()) <= 0.05
    # and the band at delta-hat does fail more than the whole recovered set does
    xb, _, _, _ = sample_level_set(vf, 20_000, res.delta, g, torch.float32, "cpu", width=0.1)
    xs, _, _, _ = sample_level_set(vf, 20_000, res.delta, g, torch.float32, "cpu")
    cfg = FAST["rollout_config"]
    assert float(rollout(vf, xb, cfg).failed.float().mean()) > \
        2 * float(rollout(vf, xs, cfg).failed.float().mean())


def test_step_value_change_of_the_exact_value_is_the_step_length():
    system = _si()
    vf = analytic_value_function(system)
    for dt, substeps in ((0.05, 1), (0.1, 2)):
        env = SimpleNamespace(unwrapped=SimpleNamespace(
            system=system, task=SimpleNamespace(dt=dt), substeps=substeps, integrator="euler"))
        # V = ||x|| - R falls by at most speed * dt per step (straight at the origin)
        change = step_value_change(vf, env, 0.1, samples=2000)
        assert change == pytest.approx(dt, rel=1e-3)


class _Cliff(ValueFunction):
    """``||x|| - R``, minus 10 within 0.08 of the disk: a value that falls far past any level in
    one step (as the cart-pole's does at the edge of the viable pole rates)."""

    def __init__(self, system):
        self.system = system

    def value(self, x, tau):
        r = x.norm(dim=-1)
        return r - R - 10.0 * (r < R + 0.08).to(x.dtype)

    def fingerprint(self):
        return {"kind": "test-band-cliff", "sha256": "2" * 64}


def test_step_value_change_counts_drops_down_to_the_level_only():
    system, dt = _si(), 0.05
    env = SimpleNamespace(unwrapped=SimpleNamespace(
        system=system, task=SimpleNamespace(dt=dt), substeps=1, integrator="euler"))
    vf = _Cliff(system)
    plain = step_value_change(vf, env, 0.1, samples=2000, floor=False)
    floored = step_value_change(vf, env, 0.1, samples=2000, floor=True)
    assert plain > 9.0  # the depth of the cliff
    # V(x) - max(V(x'), delta) <= V(x) - V(x') on the smooth part, <= dt anyway here
    assert floored == pytest.approx(dt, rel=1e-3)
    assert step_value_change(vf, env, 0.1, samples=2000) == floored  # avoid: floored by default
    # the bound it gives holds: a state whose step lands at or below the level lies within
    # ``floored`` of it
    x = system.sample_domain(20000, torch.Generator().manual_seed(0))
    v = vf.value(x, T)
    for u in (torch.tensor([[1.0, 0.0]]), torch.tensor([[0.0, 1.0]])):
        y = x - dt * u.expand_as(x) * x.sign()  # towards the disk along each axis
        crossed = (v > 0.1) & (vf.value(y, T) <= 0.1)
        assert bool(crossed.any())
        assert bool((v[crossed] <= 0.1 + floored + 1e-6).all())


def test_band_file_is_bound_to_its_certificate(tmp_path):
    vf = ShiftedValueFunction(analytic_value_function(_si()), 0.15)
    res = verify(vf, 0.02, 1e-3, seed=0, **FAST)
    cert = res.to_dict()
    band = {"width": 0.05, "filter_delta": res.delta + 0.01, "statement": "test"}
    p = tmp_path / "c.band.json"
    write_band(p, cert, band)
    back = load_band(p, cert, vf)
    assert back["band"]["filter_delta"] == res.delta + 0.01
    assert filter_level(cert, str(p)) == res.delta + 0.01
    other = verify(vf, 0.02, 1e-3, seed=1, **FAST).to_dict()
    with pytest.raises(ValueError, match="another certificate"):
        load_band(p, other)
    text = p.read_text().replace('"width": 0.05', '"width": 0.5')
    p.write_text(text)
    with pytest.raises(ValueError, match="band"):
        load_band(p)


def test_filter_switches_at_the_band_level():
    import gymnasium as gym

    from safety_filter import SafetyFilterWrapper
    from safety_filter.trust.shipped import load_verified
    from safety_filter.verification.band import shipped_band, shipped_band_for

    vf, cert = load_verified("dubins3d-avoid")
    d = float(cert["delta"])
    env = SafetyFilterWrapper(gym.make("hj_envs/Dubins3DAvoid-v0"), vf, cert,
                              band={"filter_delta": d + 0.05})
    assert env.delta == d + 0.05 and env.certified_delta == d and env.band_delta == d + 0.05
    plain = SafetyFilterWrapper(gym.make("hj_envs/Dubins3DAvoid-v0"), vf, cert, band=False)
    assert plain.delta == d and plain.band_delta is None
    # by default a shipped certificate switches at its shipped band file's level
    shipped = shipped_band("dubins3d-avoid", cert, vf)["band"]["filter_delta"]
    default = SafetyFilterWrapper(gym.make("hj_envs/Dubins3DAvoid-v0"), vf, cert)
    assert shipped > d and default.delta == default.band_delta == shipped
    assert shipped_band_for(dict(cert, integrity={"digest": "0" * 64})) is None
    with pytest.raises(ValueError, match="outside the certified level"):
        SafetyFilterWrapper(gym.make("hj_envs/Dubins3DAvoid-v0"), vf, cert,
                            band={"filter_delta": d - 0.05})


def test_attach_band_goes_into_the_certificate(tmp_path):
    from safety_filter import load_certificate
    from safety_filter.verification.band import attach_band

    vf = AnalyticValueFunction(_si(), lambda x, tau: torch.clamp(x.norm(dim=-1) - R, min=0) + 0.1,
                               name="flat-disk-2")
    res = verify(vf, 0.02, 1e-3, seed=2, **FAST)
    with pytest.raises(ValueError, match="band width"):
        attach_band(res, vf)  # no registered env of this system: the width must be given
    band = attach_band(res, vf, width=0.05)
    assert res.band is band and band["failures_at_delta"] == 0
    res.to_json(tmp_path / "c.json")
    back = load_certificate(tmp_path / "c.json", vf)
    assert back.band["bound_at_delta"] == band["bound_at_delta"]
    assert "Band certificate" in back.guarantee


@pytest.mark.parametrize("name", ["dubins3d-avoid", "dubins3d-reach", "multi-vehicle-collision",
                                  "rocket-landing"])
def test_shipped_band_files_bind_to_the_shipped_certificates(name):
    from safety_filter.trust.shipped import load_verified
    from safety_filter.verification.band import shipped_band

    vf, cert = load_verified(name)
    rec = shipped_band(name, cert, vf)
    band = rec["band"]
    d = float(cert["delta"])
    assert band["delta"] == d and band["status"] == "converged"
    assert band["epsilon"] == cert["epsilon"] and band["beta"] == cert["beta"]
    assert band["width"] == pytest.approx(band["margin"] + band["step_change"])
    # a raised level lies inside the recovered set; an unraised one is delta-hat itself
    sign = 1 if vf.system.mode == "avoid" else -1
    assert sign * (band["filter_delta"] - d) > 0 if band["raised"] else band["filter_delta"] == d
    assert band["bound_at_delta"] == pytest.approx(
        clopper_pearson_upper(band["failures_at_delta"], band["samples"], band["beta"]))
    assert "Band certificate" in band["statement"]
