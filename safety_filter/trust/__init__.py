"""Certificate records and trust: the bottom layer of :mod:`safety_filter`.

* :mod:`~safety_filter.trust.certificate`: the certificate format (schema, fields, canonical JSON,
  the integrity seal, binding to a value function's weights and system), on plain dicts;
* :mod:`~safety_filter.trust.signing`: Ed25519 keys and signatures of a record's digest;
* :mod:`~safety_filter.trust.policy`: the trust policy (``trust="default" | "strict" | "none"``),
  the trusted keys (the project's, :func:`trust_key`, ``HJR_TRUSTED_KEYS``);
* :mod:`~safety_filter.trust.registry`: what the package ships, and which records claim to be it;
* :mod:`~safety_filter.trust.bands`: the band-file record (sealed and signed like certificates);
* :mod:`~safety_filter.trust.shipped`: the verified models shipped with the package.

Nothing here imports the verification, filtering or integration layers.
"""

from safety_filter.trust.certificate import (
    SCHEMA,
    SCHEMA_VERSION,
    check_binding,
    check_integrity,
    check_record,
    read_certificate,
    seal,
    sign_certificate,
)
from safety_filter.trust.policy import (
    TRUST_POLICIES,
    UnsignedCertificateWarning,
    trust_key,
    trusted_keys,
    untrust_key,
)
from safety_filter.trust.registry import check_trust, shipped_claim
from safety_filter.trust.shipped import certificate_path, load_verified, verified_names

__all__ = ["SCHEMA", "SCHEMA_VERSION", "TRUST_POLICIES", "UnsignedCertificateWarning",
           "certificate_path", "check_binding", "check_integrity", "check_record", "check_trust",
           "load_verified", "read_certificate", "seal", "shipped_claim", "sign_certificate",
           "trust_key", "trusted_keys", "untrust_key", "verified_names"]
