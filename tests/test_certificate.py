"""Certificates: round trip, binding to the value function and system, schema checks."""

import json
import math

import pytest
import torch

from hj_envs.systems import SingleIntegrator, analytic_value_function
from hj_envs.value import ShiftedValueFunction
from safety_filter import RolloutConfig, load_certificate, verify
from safety_filter.trust.certificate import SCHEMA_VERSION, seal

FAST = {"rollout_config": RolloutConfig(dt=0.05), "progress": False, "shard_size": 256,
        "dt_check_samples": 200}


@pytest.fixture(scope="module")
def reach_case():
    system = SingleIntegrator(mode="reach", horizon=0.5)
    vf = ShiftedValueFunction(analytic_value_function(system), -0.1)
    return vf, verify(vf, 0.02, 1e-3, seed=0, **FAST)


def test_round_trip_preserves_result(tmp_path, reach_case):
    vf, res = reach_case
    path = tmp_path / "sub" / "cert.json"
    text = res.to_json(path)
    assert json.loads(path.read_text()) == json.loads(text)
    assert [p.name for p in path.parent.iterdir()] == ["cert.json"]  # no temp file left
    assert path.stat().st_mode & 0o044  # readable by others, unlike mkstemp's default
    raw = json.loads(text)
    assert raw["schema_version"] == SCHEMA_VERSION and raw["certified"] is True
    assert raw["value_function"] == vf.fingerprint() and raw["system"] == vf.system.spec()
    assert raw["dt_check"]["states"] == 200 and raw["rollout"]["dt"] == 0.05
    back = load_certificate(path, vf)
    assert back.delta == res.delta and back.history == res.history
    assert back.certified and back.guarantee == res.guarantee
    x = vf.system.sample_domain(500, torch.Generator().manual_seed(0))
    assert torch.equal(back.recovered_mask(vf, x), res.recovered_mask(vf, x))


def test_certificate_refuses_another_value_function_or_system(tmp_path, reach_case):
    vf, res = reach_case
    path = tmp_path / "cert.json"
    res.to_json(path)
    other = ShiftedValueFunction(vf.base, -0.2)  # same network, other offset: other function
    with pytest.raises(ValueError, match="value function"):
        load_certificate(path, other)
    raw = json.loads(path.read_text())
    raw["system"]["params"]["radius"] = 0.3
    path.write_text(json.dumps(raw))
    with pytest.raises(ValueError, match="edited field system"):
        load_certificate(path, vf)
    path.write_text(json.dumps(seal(raw)))  # re-sealed: intact, but bound to another system
    with pytest.raises(ValueError, match="certificate is for system"):
        load_certificate(path, vf)


def test_schema_and_corruption_errors(tmp_path, reach_case):
    _, res = reach_case
    raw = json.loads(res.to_json())
    p = tmp_path / "c.json"
    p.write_text(json.dumps(dict(raw, schema_version=99)))
    with pytest.raises(ValueError, match="schema version"):
        load_certificate(p)
    p.write_text(json.dumps({k: v for k, v in raw.items() if k != "delta"}))
    with pytest.raises(ValueError, match="removed delta"):
        load_certificate(p)
    p.write_text(json.dumps(seal({k: v for k, v in raw.items() if k != "delta"})))
    with pytest.raises(ValueError, match="misses"):
        load_certificate(p)
    p.write_text("{not json")
    with pytest.raises(ValueError, match="JSON"):
        load_certificate(p)
    p.write_text(json.dumps(seal(dict(raw, certified=False))))
    with pytest.raises(ValueError, match="certified"):
        load_certificate(p)


def test_infinite_delta_is_encoded(tmp_path):
    system = SingleIntegrator(mode="avoid", horizon=0.5)
    vf = analytic_value_function(system)
    # avoid from a domain that never meets the target: no failure at all, delta_hat = -inf
    res = verify(vf, 0.02, 1e-3, seed=0, region=lambda x: x.norm(dim=-1) > 0.9, **FAST)
    assert res.certified and res.delta == -math.inf
    path = tmp_path / "inf.json"
    res.to_json(path)
    assert json.loads(path.read_text())["delta"] == "-inf"
    assert load_certificate(path, vf).delta == -math.inf


def test_wrapper_reads_the_certificate(tmp_path, reach_case):
    wrapper = pytest.importorskip("safety_filter.integrations.wrapper")
    vf, res = reach_case
    path = tmp_path / "cert.json"
    res.to_json(path)
    assert wrapper.delta_from_certificate(str(path), vf) == pytest.approx(res.delta)
    assert wrapper.delta_from_certificate(res, vf) == pytest.approx(res.delta)
