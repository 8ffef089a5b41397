"""The levels a filter switches at: the certified delta-hat of a certificate, the band level
that may replace it, and the check that a value function belongs to an env's system."""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from hj_envs.value import ValueFunction

__all__ = ["delta_from_certificate", "filter_levels", "require_env_system"]


def delta_from_certificate(certificate: Any, value_function: ValueFunction | None = None) -> float:
    """The verified level from a certificate: a number, a
    :class:`~safety_filter.verification.verify.VerificationResult`, a certificate dict, or the path of a
    certificate JSON file. A certificate file or dict must be intact (its integrity digest is
    checked: an edited field is refused by name) and certified (an uncertified, non-converged
    result is refused) and, when it records a binding and ``value_function`` is given, bound to
    exactly that value function and its system."""
    from safety_filter.trust.certificate import SCHEMA, check_binding, check_record
    from safety_filter.verification.result import load_certificate

    bound = False  # binding already checked
    if isinstance(certificate, (str, os.PathLike)):
        certificate = load_certificate(certificate, value_function)
        bound = value_function is not None
    if isinstance(certificate, (int, float)):
        delta, record = float(certificate), None
    elif isinstance(certificate, Mapping):
        record = certificate
        if record.get("schema") == SCHEMA:  # a certificate dict: schema, seal and binding
            check_record(record, "certificate", value_function)
            bound = value_function is not None
        delta = float(record["delta"])
    elif hasattr(certificate, "delta"):
        record = certificate.to_dict() if hasattr(certificate, "to_dict") else None
        delta = float(certificate.delta)
    else:
        raise TypeError(f"cannot read a certified level from {type(certificate).__name__}")
    if record is not None:
        if record.get("certified") is False or (
                "certified" not in record and record.get("converged") is False):
            raise ValueError("the verification did not converge: it certifies no level")
        if (value_function is not None and not bound and "value_function" in record
                and "system" in record):
            check_binding(dict(record), value_function)
    if not np.isfinite(delta):
        raise ValueError(f"certified level must be finite, got {delta} (a level of -inf/+inf "
                         "gives the filter no boundary to protect)")
    return delta


def filter_levels(value_function: ValueFunction, certificate: Any, band: Any = None
                  ) -> tuple[float, float, float | None]:
    """``(filter level, certified delta-hat, band level or None)``, chosen exactly as
    :class:`~safety_filter.integrations.wrapper.SafetyFilterWrapper` chooses them: the certificate is checked
    (integrity, certified, bound to ``value_function``), and a band level (``band``, or the
    certificate's own ``band`` field when ``band`` is None; ``band=False`` ignores bands) replaces
    delta-hat when it lies on the safe side of it (avoid ``>=``, reach ``<=``)."""

    certified = delta_from_certificate(certificate, value_function)
    level, band_level = certified, None
    if band is not False:
        from safety_filter.verification.band import filter_level  # noqa: PLC0415

        found = filter_level(certificate, band)
        if found is not None:
            avoid = value_function.system.mode == "avoid"
            if (found < certified) if avoid else (found > certified):
                raise ValueError(f"band level {found} lies outside the certified level "
                                 f"{certified}: it belongs to another certificate")
            level = band_level = float(found)
    return level, certified, band_level


def require_env_system(what: str, system: Any, env_system: Any) -> None:
    """``ValueError`` unless ``system`` (of the value function or filter named ``what``) is the
    env's system."""
    if not system.same_as(env_system):
        raise ValueError(f"{what} is for {system.spec()}, the env's system is "
                         f"{env_system.spec()}")
