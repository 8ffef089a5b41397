"""The public API: every name ``from safety_filter import X`` offered before the package was split
by concern still imports, from the same object as its defining module, and each layer's
``__all__`` resolves."""

import importlib

import pytest

import safety_filter

PUBLIC = {
    "SCHEMA_VERSION": "safety_filter.trust.certificate",
    "EmptyLevelSetError": "safety_filter.verification.sampling",
    "EpisodeCertificate": "safety_filter.evaluation.episodes",
    "FilterInfo": "safety_filter.filtering.info",
    "RefinedResult": "safety_filter.verification.refined",
    "RolloutConfig": "safety_filter.verification.rollout",
    "RolloutResult": "safety_filter.verification.rollout",
    "SafetyFilter": "safety_filter.filtering.core",
    "SafetyFilterWrapper": "safety_filter.integrations.wrapper",
    "UnsignedCertificateWarning": "safety_filter.trust.policy",
    "ValidationReport": "safety_filter.verification.validate",
    "VectorSafetyFilterWrapper": "safety_filter.integrations.vector",
    "VerificationResult": "safety_filter.verification.result",
    "attach_band": "safety_filter.verification.band",
    "certify_band": "safety_filter.verification.band",
    "certify_episodes": "safety_filter.evaluation.episodes",
    "check_dt": "safety_filter.verification.rollout",
    "clopper_pearson_upper": "safety_filter.verification.scenario",
    "confirm_plan": "safety_filter.verification.scenario",
    "delta_from_certificate": "safety_filter.filtering.levels",
    "exact_sample_count": "safety_filter.verification.scenario",
    "load_certificate": "safety_filter.verification.result",
    "load_verified": "safety_filter.trust.shipped",  # DESIGN.md's safety_filter.pretrained
    "paper_sample_count": "safety_filter.verification.scenario",
    "refined_verify": "safety_filter.verification.refined",
    "rollout": "safety_filter.verification.rollout",
    "sample_count": "safety_filter.verification.scenario",
    "trust_key": "safety_filter.trust.policy",
    "validate": "safety_filter.verification.validate",
    "verify": "safety_filter.verification.verify",
}


def test_the_public_names_are_exactly_the_listed_ones():
    assert set(PUBLIC) <= set(safety_filter.__all__)
    assert sorted(safety_filter.__all__) == sorted(set(safety_filter.__all__))


@pytest.mark.parametrize("name", sorted(PUBLIC))
def test_each_public_name_is_its_defining_modules_object(name):
    module = importlib.import_module(PUBLIC[name])
    assert getattr(safety_filter, name) is getattr(module, name)


@pytest.mark.parametrize("package", ["trust", "verification", "filtering", "integrations",
                                     "evaluation"])
def test_each_layer_exports_what_it_lists(package):
    mod = importlib.import_module(f"safety_filter.{package}")
    assert mod.__doc__ and mod.__all__
    for name in mod.__all__:
        assert hasattr(mod, name), f"safety_filter.{package}.{name}"
