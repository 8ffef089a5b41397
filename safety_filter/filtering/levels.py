"""The levels a filter switches at: the certified delta-hat of a certificate, the band level
that may replace it, the derived margin inside them, and the check that a value function belongs
to an env's system."""

from __future__ import annotations

import json
import os
import weakref
from collections.abc import Mapping
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch

from hj_envs.value import ValueFunction

__all__ = ["delta_from_certificate", "derived_margin", "filter_levels", "require_env_system"]

#: derived margins already computed, per value-function object (weakly held) and then per
#: (fingerprint, system, level, dt, integrator, substeps, samples, seed)
_MARGINS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def derived_margin(value_function: ValueFunction, level: float, dt: float, integrator: str,
                   substeps: int, samples: int, seed: int) -> float:
    """:func:`safety_filter.verification.band.step_value_change` of ``value_function`` at
    ``level`` over one env step (``dt`` seconds in ``substeps`` steps of ``integrator``) on
    ``samples`` states of the recovered set, seeded by ``seed``: the largest one-step drop of
    ``V(., T)`` (reach: rise), at least 0.

    Remembered per value-function object and fingerprint, with the system, level, step,
    integrator, substeps, samples and seed: a second filter for the same value function and env
    (e.g. one single-env wrapper per env of a list) reuses the number instead of sampling again;
    a value function whose fingerprint changed (retrained weights) is sampled afresh. The
    sampling has its own generator, so remembering changes no random stream."""
    from safety_filter.verification.band import step_value_change  # noqa: PLC0415

    if samples < 1:
        raise ValueError(f"margin_samples must be >= 1, got {samples}")
    system = value_function.system
    key = (json.dumps(value_function.fingerprint(), sort_keys=True, default=str),
           json.dumps(system.spec(), sort_keys=True, default=str), float(level), float(dt),
           integrator, int(substeps), int(samples), int(seed))
    try:
        cached = _MARGINS.setdefault(value_function, {})
    except TypeError:  # not weakly referenceable or not hashable: compute, do not remember
        cached = {}
    if key not in cached:
        env = SimpleNamespace(unwrapped=SimpleNamespace(
            system=system, task=SimpleNamespace(dt=float(dt)), substeps=int(substeps),
            integrator=integrator))
        with torch.no_grad():
            cached[key] = float(step_value_change(value_function, env, float(level),
                                                  int(samples), int(seed)))
    return cached[key]


def delta_from_certificate(certificate: Any, value_function: ValueFunction | None = None,
                           trust: Any = "default") -> float:
    """The verified level from a certificate: a number, a
    :class:`~safety_filter.verification.verify.VerificationResult`, a certificate dict, or the path of a
    certificate JSON file. A certificate file or dict must be intact (its integrity digest is
    checked: an edited field is refused by name), pass the trust policy ``trust`` on its
    signature (:mod:`safety_filter.trust.policy`: by default one that claims to be a shipped
    model must be signed by a trusted key, other unsigned ones are warned about once;
    ``"strict"``: every one must be; ``"none"``: no signature is looked at) and be certified (an
    uncertified, non-converged result is refused) and, when it records a binding and
    ``value_function`` is given, bound to exactly that value function and its system. A number,
    a plain dict without the certificate schema, or an in-memory result is the caller's own
    level: no policy applies to it (a plain dict bound to a shipped model's weights is refused:
    it has no seal to check)."""
    from safety_filter.trust.certificate import SCHEMA, check_binding, check_record
    from safety_filter.trust.policy import resolve_trust
    from safety_filter.trust.registry import check_trust, shipped_claim
    from safety_filter.verification.result import load_certificate

    bound = False  # binding already checked
    if isinstance(certificate, (str, os.PathLike)):
        certificate = load_certificate(certificate, value_function, trust=trust)
        bound = value_function is not None
    if isinstance(certificate, (int, float)):
        delta, record = float(certificate), None
    elif isinstance(certificate, Mapping):
        record = certificate
        if record.get("schema") == SCHEMA:  # a certificate dict: schema, seal and binding
            check_record(record, "certificate", value_function)
            check_trust(record, "certificate", trust)
            bound = value_function is not None
        elif resolve_trust(trust) != "none" and shipped_claim(record) is not None:
            raise ValueError(f"certificate: an unsealed dict bound to the shipped model "
                             f"{shipped_claim(record)!r}: only its sealed, signed certificate is "
                             "accepted (load_verified), or pass trust='none'")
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


def filter_levels(value_function: ValueFunction, certificate: Any, band: Any = None,
                  trust: Any = "default") -> tuple[float, float, float | None]:
    """``(filter level, certified delta-hat, band level or None)``, chosen exactly as
    :class:`~safety_filter.integrations.wrapper.SafetyFilterWrapper` chooses them: the certificate is checked
    (integrity, the trust policy ``trust`` on its signature, certified, bound to
    ``value_function``), and a band level (``band``, or the certificate's own ``band`` field when
    ``band`` is None, else its shipped band file; ``band=False`` ignores bands; band files and
    records are checked under the same policy) replaces delta-hat when it lies on the safe side
    of it (avoid ``>=``, reach ``<=``)."""

    certified = delta_from_certificate(certificate, value_function, trust)
    level, band_level = certified, None
    if band is not False:
        from safety_filter.verification.band import filter_level  # noqa: PLC0415

        found = filter_level(certificate, band, trust)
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
