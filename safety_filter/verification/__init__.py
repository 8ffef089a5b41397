"""Scenario-optimisation verification of a learned value function (Lin & Bansal 2023, Sec. IV).

* sampling and statistics: :mod:`~safety_filter.verification.sampling` (states of a learned
  level set), :mod:`~safety_filter.verification.scenario` (sample counts, Clopper-Pearson bounds,
  the pilot method's confirming test);
* rollouts: :mod:`~safety_filter.verification.rollout` (the value-induced policy, batched);
* the algorithm: :mod:`~safety_filter.verification.algorithm` (paper and pilot methods),
  :mod:`~safety_filter.verification.shards`, :mod:`~safety_filter.verification.journal`
  (resumable runs), :mod:`~safety_filter.verification.executors` and
  :mod:`~safety_filter.verification.distributed` (local and Ray);
* entry points: :func:`verify`, :func:`validate`, :func:`refined_verify` (the binned
  correction), :func:`certify_band` (the band the filter acts in), :func:`audit` (re-run a
  certificate);
* the outcome: :class:`VerificationResult` and certificate files
  (:mod:`~safety_filter.verification.result`);
* :mod:`~safety_filter.verification.round_evaluation`: what a verification-guided retraining round
  (:mod:`training.retraining`) learns from: scenario verification at a reduced setting and
  probe rollouts.
"""

from safety_filter.verification.audit import AuditReport, audit
from safety_filter.verification.band import attach_band, certify_band
from safety_filter.verification.refined import RefinedResult, refined_verify
from safety_filter.verification.result import VerificationResult, load_certificate
from safety_filter.verification.rollout import RolloutConfig, RolloutResult, check_dt, rollout
from safety_filter.verification.sampling import EmptyLevelSetError
from safety_filter.verification.validate import ValidationReport, validate
from safety_filter.verification.verify import verify

__all__ = ["AuditReport", "EmptyLevelSetError", "RefinedResult", "RolloutConfig", "RolloutResult",
           "ValidationReport", "VerificationResult", "attach_band", "audit", "certify_band",
           "check_dt", "load_certificate", "refined_verify", "rollout", "validate", "verify"]
