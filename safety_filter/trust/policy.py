"""The trust policy: which signed (or unsigned) certificate and band records a filter may use.

A sealed record (:mod:`safety_filter.trust.certificate`) catches edits by anyone who did not
recompute its digest; only a signature catches an edit whose author did. The policy decides what
an unsigned record, or one signed by a key nobody trusts, is worth:

* trusted keys: the project's (:data:`safety_filter.trust.signing.PROJECT_PUBLIC_KEY`), the keys
  registered in this process with :func:`trust_key`, and the PEM public-key files listed in the
  environment variable :data:`TRUSTED_KEYS_ENV` (``HJR_TRUSTED_KEYS``, separated by
  ``os.pathsep``). A record is *trusted* when its ``signature`` block names one of them by key id
  and verifies against it over the record's integrity digest. A signature that names a trusted
  key but does not verify is refused under every policy but ``"none"``: the record or its
  signature was changed after signing.
* ``trust="default"`` (also ``None`` or ``True``): a record that is not trusted is refused when it
  *claims to be a shipped model* (its ``value_function`` fingerprint is the fingerprint of a
  shipped verified model's weights, or its file lies in the shipped certificate directory:
  :func:`safety_filter.trust.shipped.shipped_claim`), and accepted with one
  :class:`UnsignedCertificateWarning` per record digest (per process) otherwise: a user's own
  certificate for their own model.
* ``trust="strict"``: every record must be trusted.
* ``trust="none"`` (also ``False``): no signature is looked at and nothing is warned (the seal,
  the schema and the binding to the value function are still checked).

The policy governs records, files and dicts, the things that can be edited on disk. A number or
an in-memory :class:`~safety_filter.verification.result.VerificationResult` passed as a
certificate is the caller's own level and is taken as given; an explicit ``public_key=`` (where a
loader takes one) replaces the policy by "signed by exactly this key".
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping
from typing import Any

from safety_filter.trust.signing import (
    PROJECT_PUBLIC_KEY,
    key_id,
    load_public_key,
    verify_digest_signature,
)

__all__ = ["TRUSTED_KEYS_ENV", "TRUST_POLICIES", "UnsignedCertificateWarning", "enforce",
           "resolve_trust", "signature_status", "trust_key", "trusted_keys", "untrust_key"]

TRUST_POLICIES = ("default", "strict", "none")
#: environment variable: PEM public-key files (``os.pathsep``-separated) trusted beside the project's
TRUSTED_KEYS_ENV = "HJR_TRUSTED_KEYS"

_registered: dict[str, Any] = {}  # key id -> Ed25519 public key (trust_key)
_warned: set[str] = set()  # digests of untrusted records already warned about


class UnsignedCertificateWarning(UserWarning):
    """A certificate or band record without a signature by a trusted key was accepted (the
    default policy, for a record that does not claim to be a shipped model); issued once per
    record digest."""


def resolve_trust(trust: Any) -> str:
    """The policy name of ``trust``: ``None``/``True``/``"default"`` -> ``"default"``,
    ``"strict"``, ``False``/``"none"`` -> ``"none"``; ``ValueError`` otherwise."""
    if trust is None or trust is True:
        return "default"
    if trust is False:
        return "none"
    if isinstance(trust, str) and trust in TRUST_POLICIES:
        return trust
    raise ValueError(f"trust must be one of {TRUST_POLICIES} (or None/True: 'default', False: "
                     f"'none'), got {trust!r}")


def trust_key(source: Any) -> str:
    """Trust ``source`` (a PEM public-key path, PEM text, a public or private key object) in this
    process, beside the project's key; returns its key id."""
    key = load_public_key(source)
    kid = key_id(key)
    _registered[kid] = key
    return kid


def untrust_key(source_or_id: Any) -> None:
    """Stop trusting a key registered with :func:`trust_key` (by key id or by the key itself);
    the project's key and ``HJR_TRUSTED_KEYS`` are not affected."""
    kid = source_or_id if isinstance(source_or_id, str) and source_or_id in _registered \
        else key_id(load_public_key(source_or_id))
    _registered.pop(kid, None)


def trusted_keys() -> dict[str, Any]:
    """``{key id: public key}`` of every trusted key: the project's, those listed in
    ``HJR_TRUSTED_KEYS`` (read on each call; a file that is not a public key is an error naming
    the variable) and those registered with :func:`trust_key`."""
    keys = {}
    project = load_public_key(PROJECT_PUBLIC_KEY)
    keys[key_id(project)] = project
    for entry in filter(None, os.environ.get(TRUSTED_KEYS_ENV, "").split(os.pathsep)):
        try:
            key = load_public_key(entry)
        except (OSError, ValueError) as e:
            raise ValueError(f"{TRUSTED_KEYS_ENV}: {e}") from None
        keys[key_id(key)] = key
    keys.update(_registered)
    return keys


def signature_status(record: Mapping, where: str = "certificate") -> tuple[bool, str]:
    """``(trusted, why)`` for a sealed ``record``: True when its signature names a trusted key and
    verifies over ``record["integrity"]["digest"]``; a signature by a trusted key that does not
    verify raises ``ValueError``. ``why`` says what was found, in words."""
    sig = record.get("signature")
    if not sig:
        return False, "not signed"
    kid = sig.get("key_id") if isinstance(sig, Mapping) else None
    keys = trusted_keys()
    if kid not in keys:
        return False, f"signed by key {kid}, which is not a trusted key"
    verify_digest_signature(record["integrity"]["digest"], dict(sig), keys[kid], where)
    return True, f"signed by trusted key {kid}"


def enforce(record: Mapping, where: str, trust: Any = "default", claim: str | None = None,
            kind: str = "certificate") -> bool:
    """Apply the policy ``trust`` to a sealed, intact ``record`` (the caller checked its seal);
    ``claim`` is the shipped model it claims to be (None: none). Returns whether it is trusted;
    refuses (``ValueError`` naming the problem) or warns once per digest as the module docstring
    says."""
    policy = resolve_trust(trust)
    if policy == "none":
        return False
    trusted, why = signature_status(record, where)
    if trusted:
        return True
    fix = ("sign it (hjr sign) with a key you trust and register that key "
           "(safety_filter.trust.trust_key, or HJR_TRUSTED_KEYS), or pass trust='none'")
    if claim is not None:
        raise ValueError(f"{where}: {why}, but it claims to be the shipped model {claim!r} (bound "
                         f"to its weights), whose {kind}s must carry a trusted signature: it "
                         f"was changed or re-issued outside the project; {fix}")
    if policy == "strict":
        raise ValueError(f"{where}: {why}; trust='strict' accepts only {kind}s signed by a "
                         f"trusted key; {fix}")
    digest = str((record.get("integrity") or {}).get("digest"))
    if digest not in _warned:
        _warned.add(digest)
        warnings.warn(f"{where}: {kind} {why} (digest {digest[:12]}...): accepted as your own "
                      f"{kind}; trust='strict' refuses such records, trust='none' silences this",
                      UnsignedCertificateWarning, stacklevel=3)
    return False
