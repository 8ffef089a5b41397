"""The trust policy (issue 19, item 4): a certificate or band file without a valid signature from
a trusted key is refused where it claims to be a shipped model, and accepted with one warning
otherwise; ``trust="strict"`` requires a trusted signature always, ``trust="none"`` looks at none;
band files are signed and checked like certificates."""

from __future__ import annotations

import json
import shutil
import warnings

import gymnasium as gym
import numpy as np
import pytest

import hj_envs  # noqa: F401  (registers the env ids)
from hj_envs import ReachabilityEnv
from hj_envs.envs import Task
from hj_envs.systems import SingleIntegrator, analytic_value_function
from hj_envs.value import ShiftedValueFunction
from hjr.main import main
from safety_filter import (
    RolloutConfig,
    SafetyFilter,
    SafetyFilterWrapper,
    VectorSafetyFilterWrapper,
    delta_from_certificate,
    load_certificate,
    verify,
)
from safety_filter.trust import policy, registry
from safety_filter.trust.certificate import seal
from safety_filter.trust.policy import UnsignedCertificateWarning, trust_key, untrust_key
from safety_filter.trust.shipped import certificate_path, load_verified, shipped_claim
from safety_filter.trust.signing import PROJECT_PUBLIC_KEY, generate_keypair, key_id, load_public_key
from safety_filter.verification.band import (
    band_path,
    filter_level,
    load_band,
    shipped_band,
    shipped_band_for,
    write_band,
)

AVOID = "hj_envs/Dubins3DAvoid-v0"
NAMES = ("dubins3d-avoid", "dubins3d-reach", "multi-vehicle-collision", "rocket-landing")
SHIPPED_DIR = registry.CERTIFICATE_DIR  # the real directory (tests that edit files use a copy)


@pytest.fixture(autouse=True)
def _fresh_policy_state(monkeypatch):
    """Each test starts with no registered key and no digest warned about yet."""
    monkeypatch.setattr(policy, "_registered", {})
    monkeypatch.setattr(policy, "_warned", set())
    monkeypatch.delenv(policy.TRUSTED_KEYS_ENV, raising=False)


@pytest.fixture(scope="module")
def shipped():
    return load_verified("dubins3d-avoid")


def _unsigned(record: dict, **edits) -> dict:
    """``record`` with ``edits``, re-sealed (a fresh, consistent digest) and no signature."""
    return seal({k: v for k, v in dict(record, **edits).items() if k != "signature"})


@pytest.fixture()
def forged(tmp_path):
    """An edited (delta), re-sealed, unsigned copy of the shipped dubins3d-avoid certificate."""
    raw = json.loads(certificate_path("dubins3d-avoid").read_text())
    rec = _unsigned(raw, delta=-0.5)
    path = tmp_path / "forged.json"
    path.write_text(json.dumps(rec))
    return path, rec


@pytest.fixture()
def shipped_copy(tmp_path, monkeypatch):
    """The shipped certificate directory copied to ``tmp_path/certificates`` and made the one
    the package reads (the real files stay untouched)."""
    d = tmp_path / "certificates"
    shutil.copytree(SHIPPED_DIR, d)
    monkeypatch.setattr(registry, "CERTIFICATE_DIR", d)
    return d


class _Across(Task):
    dt, max_episode_steps = 0.05, 40

    def sample_initial_state(self, rng):
        return np.array([-0.9, rng.uniform(-0.05, 0.05)])

    def success(self, s, ops):
        return s[0] >= 0.9

    def progress(self, s, ops):
        return s[0]


@pytest.fixture(scope="module")
def own():
    """A user's own model (a shifted exact value of a 2-D single integrator) and its certificate
    file, unsigned."""
    system = SingleIntegrator(dim=2, mode="avoid", speed=1.0, radius=0.25)
    vf = ShiftedValueFunction(analytic_value_function(system), 0.03)
    res = verify(vf, 0.05, 1e-3, seed=0, rollout_config=RolloutConfig(dt=0.05), progress=False,
                 dt_check_samples=0, shard_size=512)
    assert res.certified
    return vf, res, system


@pytest.fixture()
def own_file(own, tmp_path):
    vf, res, system = own
    path = tmp_path / "mine.json"
    res.to_json(path)
    return vf, path, system


def _own_env(system):
    return ReachabilityEnv(system=system, task=_Across(system))


# ---------------------------------------------------------------- shipped certificates
def test_shipped_certificates_and_band_files_carry_the_project_signature():
    for name in NAMES:
        vf, cert = load_verified(name, trust="strict")
        assert cert["signature"]["key_id"] == key_id(load_public_key(PROJECT_PUBLIC_KEY))
        band = load_band(band_path(certificate_path(name)), cert, vf, public_key=PROJECT_PUBLIC_KEY)
        assert band["signature"]["key_id"] == cert["signature"]["key_id"]
        assert shipped_claim(cert) == name and shipped_claim(band) == name


def test_an_edited_resealed_unsigned_shipped_certificate_is_refused(forged, shipped):
    vf, _ = shipped
    path, rec = forged
    assert shipped_claim(rec) == "dubins3d-avoid"  # bound to the shipped weights
    with pytest.raises(ValueError, match="not signed, but it claims to be the shipped model"):
        SafetyFilterWrapper(gym.make(AVOID), vf, str(path))
    with pytest.raises(ValueError, match="not signed, but it claims to be the shipped model"):
        SafetyFilterWrapper(gym.make(AVOID), vf, rec)  # the dict form
    with pytest.raises(ValueError, match="claims to be the shipped model"):
        VectorSafetyFilterWrapper(gym.make_vec(AVOID, num_envs=2,
                                               vectorization_mode="vector_entry_point"), vf, rec)
    with pytest.raises(ValueError, match="claims to be the shipped model"):
        load_certificate(path, vf)
    with pytest.raises(ValueError, match="claims to be the shipped model"):
        load_certificate(path)  # without the model: the fingerprint still names the weights
    plain = {k: v for k, v in rec.items() if k not in ("schema", "integrity")}
    with pytest.raises(ValueError, match="unsealed dict bound to the shipped model"):
        SafetyFilterWrapper(gym.make(AVOID), vf, plain)  # no schema: no seal to check either
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # trust="none": no signature looked at, nothing warned
        assert load_certificate(path, vf, trust="none").delta == -0.5
        assert delta_from_certificate(rec, vf, trust="none") == -0.5
        assert SafetyFilter(vf, rec, dt=0.05, margin=0.0, band=False, trust="none").delta == -0.5


def test_a_shipped_certificate_signed_by_an_unregistered_key_is_refused(tmp_path, shipped):
    vf, cert = shipped
    key, pub = generate_keypair(tmp_path / "other.pem")
    resigned = seal(_unsigned(cert, delta=-0.5), key)
    with pytest.raises(ValueError, match="which is not a trusted key, but it claims"):
        SafetyFilterWrapper(gym.make(AVOID), vf, resigned)
    trust_key(pub)  # a key the user registers is trusted like the project's
    assert SafetyFilter(vf, resigned, dt=0.05, margin=0.0, band=False).delta == -0.5


def test_a_broken_signature_by_a_trusted_key_is_refused_under_every_policy_but_none(shipped):
    vf, cert = shipped
    edited = dict(_unsigned(cert, delta=-0.5), signature=cert["signature"])  # old signature kept
    for trust in ("default", "strict"):
        with pytest.raises(ValueError, match="invalid signature"):
            SafetyFilterWrapper(gym.make(AVOID), vf, edited, trust=trust)
    assert SafetyFilter(vf, edited, dt=0.05, margin=0.0, band=False, trust=False).delta == -0.5


def test_load_verified_refuses_an_edited_shipped_certificate(shipped_copy):
    p = shipped_copy / "dubins3d-avoid.json"
    p.write_text(json.dumps(_unsigned(json.loads(p.read_text()), epsilon=0.5)))
    with pytest.raises(ValueError, match="not signed, but it claims to be the shipped model"):
        load_verified("dubins3d-avoid")
    with pytest.raises(ValueError, match="band file belongs to another certificate"):
        load_verified("dubins3d-avoid", trust="none")  # no signatures, but still the binding
    (shipped_copy / "dubins3d-avoid.band.json").unlink()
    assert load_verified("dubins3d-avoid", trust="none")[1]["epsilon"] == 0.5
    assert load_verified("dubins3d-reach")[1]["certified"]  # the others are untouched


# ---------------------------------------------------------------- band files
def _edit_band(path, level_shift: float, keep_signature: bool) -> None:
    raw = json.loads(path.read_text())
    raw["band"] = dict(raw["band"], filter_delta=raw["band"]["filter_delta"] + level_shift)
    rec = _unsigned(raw)
    if keep_signature:
        rec["signature"] = raw["signature"]
    path.write_text(json.dumps(rec))


@pytest.mark.parametrize("keep_signature", [False, True])
def test_an_edited_resealed_shipped_band_file_is_refused(shipped_copy, shipped, keep_signature):
    """The band file's level edited and re-sealed (its signature dropped, or kept and now
    invalid): refused by load_verified, by the shipped-band lookups and by the wrapper, which
    reads it by default for a shipped certificate."""
    vf, cert = shipped
    path = shipped_copy / "dubins3d-avoid.band.json"
    _edit_band(path, 0.05, keep_signature)
    match = "invalid signature" if keep_signature else "not signed, but it claims"
    with pytest.raises(ValueError, match=match):
        load_verified("dubins3d-avoid")
    with pytest.raises(ValueError, match=match):
        shipped_band_for(cert)
    with pytest.raises(ValueError, match=match):
        shipped_band("dubins3d-avoid", cert, vf)
    with pytest.raises(ValueError, match=match):
        SafetyFilterWrapper(gym.make(AVOID), vf, cert)  # band=None: the shipped band file
    with pytest.raises(ValueError, match=match):
        SafetyFilterWrapper(gym.make(AVOID), vf, cert, band=str(path))
    with pytest.raises(ValueError, match=match):
        SafetyFilterWrapper(gym.make(AVOID), vf, cert, band=json.loads(path.read_text()))
    # the intact certificate without its band still filters; trust="none" reads the edit
    assert SafetyFilterWrapper(gym.make(AVOID), vf, cert, band=False).band_delta is None
    original = json.loads((SHIPPED_DIR / "dubins3d-avoid.band.json").read_text())["band"][
        "filter_delta"]
    assert filter_level(cert, None, trust="none") == pytest.approx(original + 0.05)


def test_hjr_sign_signs_band_files(tmp_path, shipped, capsys):
    _, cert = shipped
    key, pub = generate_keypair(tmp_path / "k.pem")
    path = tmp_path / "x.band.json"
    shutil.copy(band_path(certificate_path("dubins3d-avoid")), path)
    _edit_band(path, 0.0, keep_signature=False)
    assert main(["sign", str(path), "--key", str(key)]) == 0
    assert load_band(path, cert, public_key=pub)["band"]["filter_delta"] > cert["delta"]
    with pytest.raises(ValueError, match="which is not a trusted key, but it claims"):
        load_band(path, cert)  # signed, but by a key nobody registered
    trust_key(pub)
    assert load_band(path, cert)["signature"]["key_id"] == key_id(load_public_key(pub))
    raw = json.loads(path.read_text())
    raw["band"]["filter_delta"] += 1.0
    path.write_text(json.dumps(raw))
    assert main(["sign", str(path), "--key", str(key)]) == 2  # only an intact record is signed
    assert "edited field band" in capsys.readouterr().err


# ---------------------------------------------------------------- a user's own certificates
def test_an_own_unsigned_certificate_is_accepted_with_one_warning(own_file):
    vf, path, system = own_file
    with pytest.warns(UnsignedCertificateWarning, match="not signed") as record:
        first = SafetyFilterWrapper(_own_env(system), vf, str(path), margin=0.0)
        SafetyFilterWrapper(_own_env(system), vf, str(path), margin=0.0)
        load_certificate(path, vf)
        SafetyFilter(vf, json.loads(path.read_text()), dt=0.05, margin=0.0)
    assert len([w for w in record if issubclass(w.category, UnsignedCertificateWarning)]) == 1
    assert first.delta == load_certificate(path, vf, trust="none").delta
    with pytest.raises(ValueError, match="trust='strict' accepts only certificates signed"):
        SafetyFilterWrapper(_own_env(system), vf, str(path), margin=0.0, trust="strict")
    with pytest.raises(ValueError, match="trust='strict'"):
        load_certificate(path, vf, trust="strict")
    with pytest.raises(ValueError, match="trust must be one of"):
        SafetyFilter(vf, 0.0, dt=0.05, margin=0.0, trust="sometimes")


def test_a_registered_key_makes_an_own_certificate_trusted(own, tmp_path, monkeypatch):
    vf, res, system = own
    key, pub = generate_keypair(tmp_path / "mine.pem")
    path = tmp_path / "signed.json"
    res.to_json(path)
    assert main(["sign", str(path), "--key", str(key)]) == 0
    with pytest.warns(UnsignedCertificateWarning, match="which is not a trusted key"):
        load_certificate(path, vf)  # signed, but by a key not registered yet
    with pytest.raises(ValueError, match="trust='strict'"):
        load_certificate(path, vf, trust="strict")
    kid = trust_key(pub)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_certificate(path, vf, trust="strict").certified
        assert SafetyFilterWrapper(_own_env(system), vf, str(path), margin=0.0,
                                   trust="strict").delta == res.delta
    untrust_key(kid)
    with pytest.raises(ValueError, match="trust='strict'"):
        load_certificate(path, vf, trust="strict")
    monkeypatch.setenv(policy.TRUSTED_KEYS_ENV, str(pub))  # the environment variable trusts too
    assert load_certificate(path, vf, trust="strict").certified
    monkeypatch.setenv(policy.TRUSTED_KEYS_ENV, str(tmp_path / "missing.pub.pem"))
    with pytest.raises(ValueError, match="HJR_TRUSTED_KEYS"):
        load_certificate(path, vf, trust="strict")


def test_own_band_files_are_signed_and_checked_like_certificates(own, tmp_path):
    vf, res, _ = own
    cert = res.to_dict()
    band = {"width": 0.05, "filter_delta": res.delta + 0.01, "statement": "test"}
    unsigned, signed = tmp_path / "u.band.json", tmp_path / "s.band.json"
    key, pub = generate_keypair(tmp_path / "k.pem")
    write_band(unsigned, cert, band)
    rec = write_band(signed, cert, band, private_key=key)
    assert "signature" in rec and "signature" not in json.loads(unsigned.read_text())
    with pytest.warns(UnsignedCertificateWarning, match="band file not signed"):
        assert filter_level(cert, str(unsigned)) == res.delta + 0.01
    with pytest.raises(ValueError, match="trust='strict' accepts only band files"):
        load_band(unsigned, cert, vf, trust="strict")
    trust_key(pub)
    assert load_band(signed, cert, vf, trust="strict")["band"]["filter_delta"] == res.delta + 0.01
    assert filter_level(cert, str(signed), trust="strict") == res.delta + 0.01


def test_numbers_and_in_memory_results_are_the_callers_own_level(own):
    """A number or a VerificationResult made in this process carries no signature to check: it
    is taken as given, under every policy, without a warning."""
    vf, res, _ = own
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for trust in ("default", "strict", "none"):
            assert delta_from_certificate(0.1, vf, trust) == 0.1
            assert delta_from_certificate(res, vf, trust) == res.delta
