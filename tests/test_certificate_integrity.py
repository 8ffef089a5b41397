"""Certificates cannot be changed unnoticed: every field is under a digest checked on each load,
shipped certificates carry the project's Ed25519 signature, and ``hjr audit`` re-runs the
recorded verification and confirms it number for number."""

import json
import shutil

import gymnasium as gym
import pytest

from hjr.main import main
from safety_filter import SafetyFilterWrapper, load_certificate
from safety_filter.trust.certificate import read_certificate, seal
from safety_filter.trust.shipped import certificate_path, load_verified, verified_names
from safety_filter.trust.signing import PROJECT_PUBLIC_KEY, generate_keypair
from training import load_pretrained

EDITS = {"delta": -1.0, "epsilon": 0.5, "beta": 0.01, "n_samples": 10,
         "guarantee": "With probability 1 nothing can go wrong."}
FAST = ["--epsilon", "0.05", "--beta", "1e-3", "--dt", "0.01", "--dt-check-samples", "200",
        "--quiet"]


@pytest.fixture(scope="module")
def avoid():
    return load_pretrained("dubins3d-avoid")


@pytest.mark.parametrize("field", sorted(EDITS))
def test_an_edited_field_is_refused_by_name_everywhere(field, tmp_path, avoid, capsys):
    raw = json.loads(certificate_path("dubins3d-avoid").read_text())
    raw[field] = EDITS[field]
    path = tmp_path / "edited.json"
    path.write_text(json.dumps(raw))
    with pytest.raises(ValueError, match=f"edited field {field}"):
        load_certificate(path)
    env = gym.make("hj_envs/Dubins3DAvoid-v0")
    with pytest.raises(ValueError, match=f"edited field {field}"):
        SafetyFilterWrapper(env, avoid, str(path))
    with pytest.raises(ValueError, match=f"edited field {field}"):
        SafetyFilterWrapper(env, avoid, raw)  # the dict form is checked too
    assert main(["audit", str(path), "--model", "dubins3d-avoid", "--no-rerun"]) == 2
    assert f"edited field {field}" in capsys.readouterr().err


def test_an_edited_nested_value_and_an_added_field_are_named(tmp_path):
    raw = json.loads(certificate_path("dubins3d-avoid").read_text())
    raw["history"][0]["failures"] += 1
    raw["note"] = "trust me"
    path = tmp_path / "c.json"
    path.write_text(json.dumps(raw))
    with pytest.raises(ValueError, match=r"edited field history; added note"):
        load_certificate(path)


@pytest.mark.parametrize("name", verified_names())
def test_shipped_certificates_are_signed_by_the_project_key(name, tmp_path):
    vf, cert = load_verified(name)  # checks integrity, signature and binding
    other_private, other_public = generate_keypair(tmp_path / "other.pem")
    with pytest.raises(ValueError, match="signed by key"):
        load_certificate(certificate_path(name), vf, public_key=other_public)
    assert load_certificate(certificate_path(name), vf, public_key=PROJECT_PUBLIC_KEY).certified
    # an edit whose author re-sealed the digest passes the digest but not the signature
    forged = seal(dict(cert, delta=-1.0))
    path = tmp_path / "forged.json"
    path.write_text(json.dumps(forged))
    assert load_certificate(path, vf, trust="none").delta == -1.0  # intact as a sealed file ...
    with pytest.raises(ValueError, match="not signed"):
        load_certificate(path, vf, public_key="project")  # ... but not the project's
    with pytest.raises(ValueError, match="not signed, but it claims to be the shipped model"):
        load_certificate(path, vf)  # and the default trust policy refuses it (shipped weights)
    path.write_text(json.dumps(seal(dict(cert, delta=-1.0), other_private)))
    with pytest.raises(ValueError, match="signed by key"):
        load_certificate(path, vf, public_key="project")
    sig = dict(cert["signature"])
    sig["value"] = sig["value"][:-4] + ("AAA=" if not sig["value"].endswith("AAA=") else "BBB=")
    path.write_text(json.dumps(dict(json.loads(certificate_path(name).read_text()),
                                    signature=sig)))
    with pytest.raises(ValueError, match="invalid signature"):
        load_certificate(path, vf, public_key="project")


def test_verify_sign_then_audit_reproduces_and_catches_a_forgery(tmp_path, capsys, avoid):
    key, pub = generate_keypair(tmp_path / "k.pem")
    cert = tmp_path / "c.json"
    assert main(["verify", "dubins3d-avoid", *FAST, "--out", str(cert), "--sign", str(key)]) == 0
    record = read_certificate(cert, avoid, public_key=pub)
    assert record["signature"]["key_id"] and record["extra"]["training_state"]["complete"]
    capsys.readouterr()
    assert main(["audit", str(cert), "--model", "dubins3d-avoid", "--public-key", str(pub),
                 "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "signature valid" in out and "audit passed: delta_hat" in out  # bit-exact
    # a consistent forgery (re-sealed, another seed claimed): the re-run shows what differs
    raw = json.loads(cert.read_text())
    raw["seed"] = raw["seed"] + 1
    forged = tmp_path / "forged.json"
    forged.write_text(json.dumps(seal(raw)))
    assert main(["audit", str(forged), "--model", "dubins3d-avoid", "--no-progress"]) == 1
    out = capsys.readouterr().out
    assert "audit FAILED" in out and ("delta" in out or "iteration" in out)
    assert main(["audit", str(forged), "--model", "dubins3d-avoid", "--public-key", str(pub),
                 "--quiet"]) == 2  # and the signature refuses it before any re-run
    assert "not signed" in capsys.readouterr().err


def test_hjr_sign_signs_only_intact_certificates(tmp_path, capsys):
    key, pub = generate_keypair(tmp_path / "k.pem")
    path = tmp_path / "c.json"
    shutil.copy(certificate_path("dubins3d-reach"), path)
    assert main(["sign", str(path), "--key", str(key)]) == 0
    assert load_certificate(path, public_key=pub).certified
    raw = json.loads(path.read_text())
    raw["delta"] = 1.0
    path.write_text(json.dumps(raw))
    assert main(["sign", str(path), "--key", str(key)]) == 2
    assert "edited field delta" in capsys.readouterr().err


def test_a_mid_run_checkpoint_is_recorded_and_warned(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "single-integrator", "--out", str(run), "--steps", "40",
                 "--curriculum-steps", "20", "--pretrain-steps", "5", "--points", "256",
                 "--width", "16", "--kink-points", "0", "--no-progress", "--max-steps", "20"]) == 0
    capsys.readouterr()
    cert = tmp_path / "c.json"
    rc = main(["verify", str(run), "--epsilon", "0.2", "--beta", "0.05", "--dt", "0.05",
               "--dt-check-samples", "0", "--max-iterations", "3", "--quiet", "--out", str(cert)])
    err = capsys.readouterr().err
    assert "mid-run (step 20 of 40)" in err
    assert rc in (0, 1)
    assert json.loads(cert.read_text())["extra"]["training_state"] == {
        "step": 20, "total_steps": 40, "complete": False}


def test_audit_separates_float_rounding_from_real_differences():
    from hj_envs.systems import SingleIntegrator, analytic_value_function
    from hj_envs.value import ShiftedValueFunction
    from safety_filter import RolloutConfig, verify
    from safety_filter.verification.audit import audit

    vf = ShiftedValueFunction(analytic_value_function(SingleIntegrator(mode="avoid",
                                                                       horizon=0.5)), 0.05)
    res = verify(vf, 0.1, 0.01, seed=3, rollout_config=RolloutConfig(dt=0.05), progress=False,
                 dt_check_samples=0)
    cert = res.to_dict()
    assert audit(cert, vf).exact
    nudged = json.loads(json.dumps(cert))
    nudged["delta"] = cert["delta"] * (1 + 1e-7)  # a last-digits difference, as another CPU gives
    rep = audit(nudged, vf)
    assert rep.matches and not rep.exact and 0 < rep.max_level_difference < 1e-6
    assert "up to float rounding" in rep.summary()
    assert not audit(nudged, vf, exact=True).matches
    wrong = json.loads(json.dumps(cert))
    wrong["history"][0]["failures"] += 1
    rep = audit(wrong, vf)
    assert not rep.matches and "iteration 0 failures" in rep.summary()
