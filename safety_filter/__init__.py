"""Scenario-optimisation verification of learned reachability value functions, certificates and
(by the lead) the safety-filter wrapper.

    from safety_filter import verify, load_certificate
    result = verify(vf, epsilon=1e-3, beta=1e-16, seed=0)   # Algorithm 1 (pilot method; "paper")
    attach_band(result, vf)                                  # band certificate where the filter acts
    result.delta, result.converged, result.guarantee
    result.to_json("cert.json")                              # bound to vf.fingerprint()
"""

from safety_filter.band import attach_band, certify_band
from safety_filter.certificate import SCHEMA_VERSION, load_certificate
from safety_filter.episodes import EpisodeCertificate, certify_episodes
from safety_filter.filter import FilterInfo, SafetyFilter
from safety_filter.refined import RefinedResult, refined_verify
from safety_filter.rollout import RolloutConfig, RolloutResult, check_dt, rollout
from safety_filter.scenario import (
    clopper_pearson_upper,
    confirm_plan,
    exact_sample_count,
    paper_sample_count,
    sample_count,
)
from safety_filter.validate import ValidationReport, validate
from safety_filter.vector import VectorSafetyFilterWrapper
from safety_filter.verify import EmptyLevelSetError, VerificationResult, verify
from safety_filter.wrapper import SafetyFilterWrapper, delta_from_certificate

__all__ = [
    "SCHEMA_VERSION", "EmptyLevelSetError", "EpisodeCertificate", "FilterInfo", "RefinedResult",
    "RolloutConfig", "RolloutResult", "SafetyFilter", "SafetyFilterWrapper", "ValidationReport",
    "VectorSafetyFilterWrapper",
    "VerificationResult", "attach_band", "certify_band", "certify_episodes", "check_dt",
    "clopper_pearson_upper", "confirm_plan", "delta_from_certificate", "exact_sample_count",
    "load_certificate", "paper_sample_count", "refined_verify", "rollout", "sample_count",
    "validate", "verify",
]
