"""Band files: the record format of a band certificate stored beside a (signed) certificate.

A shipped certificate is sealed and signed, so the band certificate of its model
(:mod:`safety_filter.verification.band`) is a file of its own, ``<name>.band.json``, bound to the
certificate: a record with

* ``schema`` / ``schema_version``: :data:`BAND_SCHEMA`, :data:`BAND_SCHEMA_VERSION`;
* ``certificate_digest`` and ``delta``: the certificate's integrity digest and level;
* ``value_function`` and ``system``: the certificate's binding (weights fingerprint, system spec);
* ``band``: the band certificate itself (``filter_delta``, ``width``, ``statement``, ...);
* ``episode`` (optional): the default filter's episode-long statement, what backs it and its
  evidence (:func:`safety_filter.evaluation.promise.episode_promise`), replayed by
  ``hjr audit NAME``;
* ``integrity`` and ``signature``: sealed and signed exactly as certificates are
  (:func:`safety_filter.trust.certificate.seal`, :mod:`safety_filter.trust.signing`), and read under
  the same trust policy (:mod:`safety_filter.trust.policy`): a band file that claims a shipped
  model (bound to its weights, or in the shipped directory) must be signed by a trusted key.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from safety_filter.trust.certificate import check_binding, check_integrity, decode, seal
from safety_filter.trust.registry import check_trust

__all__ = ["BAND_SCHEMA", "BAND_SCHEMA_VERSION", "band_record", "check_band_record", "read_band",
           "sign_band"]

BAND_SCHEMA = "hjr-band-certificate"
BAND_SCHEMA_VERSION = 1
#: the fields an ``episode`` record must have
EPISODE_FIELDS = ("env_id", "episode_steps", "backing", "filter", "evidence", "statement")


def band_record(certificate: Mapping, band: Mapping, episode: Mapping | None = None) -> dict:
    """The (unsealed) band record bound to ``certificate`` (a sealed certificate dict), with the
    episode-long record ``episode`` when given."""
    rec = {"schema": BAND_SCHEMA, "schema_version": BAND_SCHEMA_VERSION,
           "certificate_digest": certificate["integrity"]["digest"],
           "value_function": certificate["value_function"], "system": certificate["system"],
           "delta": certificate["delta"], "band": dict(band)}
    if episode is not None:
        missing = [k for k in EPISODE_FIELDS if k not in episode]
        if missing:
            raise ValueError(f"episode record lacks {missing}")
        rec["episode"] = dict(episode)
    return rec


def check_band_record(raw: Any, where: str = "band file", certificate: Mapping | None = None,
                      vf=None, trust: Any = "default", path: str | os.PathLike | None = None,
                      public_key: Any = None) -> dict:
    """Validate a band record (schema, version, seal, the trust policy ``trust`` on its
    signature, or a signature by exactly ``public_key`` when given) and, when given, its binding
    to ``certificate`` (digest and delta) and to ``vf``; returns it decoded. ``ValueError``
    naming the problem."""
    if not isinstance(raw, Mapping) or raw.get("schema") != BAND_SCHEMA:
        raise ValueError(f"{where}: not a {BAND_SCHEMA} file")
    if raw.get("schema_version") != BAND_SCHEMA_VERSION:
        raise ValueError(f"{where}: band schema version {raw.get('schema_version')!r}")
    check_integrity(raw, where, public_key)
    if public_key is None:
        check_trust(raw, where, trust, path, kind="band file")
    if certificate is not None:
        if raw["certificate_digest"] != certificate["integrity"]["digest"]:
            raise ValueError(f"{where}: band file belongs to another certificate")
        if float(decode(raw["delta"])) != float(decode(certificate["delta"])):
            raise ValueError(f"{where}: band file is for delta {raw['delta']}, the certificate's "
                             f"is {certificate['delta']}")
    if vf is not None:
        check_binding(dict(raw), vf)
    out = decode(dict(raw))
    episode = out.get("episode")
    if episode is not None and (not isinstance(episode, Mapping)
                                or any(k not in episode for k in EPISODE_FIELDS)):
        raise ValueError(f"{where}: malformed episode record (needs {EPISODE_FIELDS})")
    return out


def read_band(path: str | os.PathLike, certificate: Mapping | None = None, vf=None,
              trust: Any = "default", public_key: Any = None) -> dict:
    """The checked band record of the file ``path`` (:func:`check_band_record`)."""
    try:
        raw = json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not a JSON band file ({e})") from None
    return check_band_record(raw, str(path), certificate, vf, trust, path, public_key)


def sign_band(record: Mapping, private_key: Any, where: str = "band file") -> dict:
    """A sealed band ``record`` signed with ``private_key``; its schema and seal are checked
    first (no trust policy: re-signing is how a record becomes trusted), so only an intact band
    record can be signed."""
    check_band_record(record, where, trust="none")
    return seal(record, private_key)
