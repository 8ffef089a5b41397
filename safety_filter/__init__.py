"""Verified neural reachability for RL: scenario verification, certificates and the safety filter.

The package has five layers, each importing only the ones before it:

1. :mod:`safety_filter.trust`: the certificate format, integrity seals, signatures, shipped models;
2. :mod:`safety_filter.verification`: scenario-optimisation verification (:func:`verify`), its
   validation, the binned correction, band certificates and audits;
3. :mod:`safety_filter.filtering`: the batched filter core :class:`SafetyFilter` (no Gymnasium);
4. :mod:`safety_filter.integrations`: :class:`SafetyFilterWrapper`, the vector wrapper, SB3 and
   safe-RL adapters;
5. :mod:`safety_filter.evaluation`: episodes, episode certificates, the demo and the RL runner.

    from safety_filter import verify, load_certificate
    result = verify(vf, epsilon=1e-3, beta=1e-16, seed=0)   # Algorithm 1 (pilot method; "paper")
    attach_band(result, vf)                                  # band certificate where the filter acts
    result.delta, result.converged, result.guarantee
    result.to_json("cert.json")                              # bound to vf.fingerprint()
"""

from safety_filter.evaluation.episodes import EpisodeCertificate, certify_episodes
from safety_filter.filtering.core import SafetyFilter
from safety_filter.filtering.info import FilterInfo
from safety_filter.integrations.vector import VectorSafetyFilterWrapper
from safety_filter.integrations.wrapper import SafetyFilterWrapper, delta_from_certificate
from safety_filter.trust.certificate import SCHEMA_VERSION
from safety_filter.trust.policy import UnsignedCertificateWarning, trust_key
from safety_filter.trust.shipped import load_verified
from safety_filter.verification.band import attach_band, certify_band
from safety_filter.verification.refined import RefinedResult, refined_verify
from safety_filter.verification.result import load_certificate
from safety_filter.verification.rollout import RolloutConfig, RolloutResult, check_dt, rollout
from safety_filter.verification.scenario import (
    clopper_pearson_upper,
    confirm_plan,
    exact_sample_count,
    paper_sample_count,
    sample_count,
)
from safety_filter.verification.validate import ValidationReport, validate
from safety_filter.verification.verify import EmptyLevelSetError, VerificationResult, verify

__all__ = [
    "SCHEMA_VERSION", "EmptyLevelSetError", "EpisodeCertificate", "FilterInfo", "RefinedResult",
    "RolloutConfig", "RolloutResult", "SafetyFilter", "SafetyFilterWrapper",
    "UnsignedCertificateWarning", "ValidationReport", "VectorSafetyFilterWrapper",
    "VerificationResult", "attach_band", "certify_band", "certify_episodes", "check_dt",
    "clopper_pearson_upper", "confirm_plan", "delta_from_certificate", "exact_sample_count",
    "load_certificate", "load_verified", "paper_sample_count", "refined_verify", "rollout", "sample_count",
    "trust_key", "validate", "verify",
]
