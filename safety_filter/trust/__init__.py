"""Certificate records and trust: the bottom layer of :mod:`safety_filter`.

* :mod:`~safety_filter.trust.certificate`: the certificate format (schema, fields, canonical JSON,
  the integrity seal, binding to a value function's weights and system), on plain dicts;
* :mod:`~safety_filter.trust.signing`: Ed25519 keys and signatures of a record's digest;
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
from safety_filter.trust.shipped import certificate_path, load_verified, verified_names

__all__ = ["SCHEMA", "SCHEMA_VERSION", "certificate_path", "check_binding", "check_integrity",
           "check_record", "load_verified", "read_certificate", "seal", "sign_certificate",
           "verified_names"]
