"""Shipped verified models: a pretrained value function (``training/pretrained/<name>/``) and the
certificate issued for exactly those weights (``safety_filter/certificates/<name>.json``).

    vf, certificate = load_verified("dubins3d-avoid")
    env = SafetyFilterWrapper(gym.make("hj_envs/Dubins3DAvoid-v0"), vf, certificate)

Where the files are and what claims to be one of them: :mod:`safety_filter.trust.registry`
(re-exported here).
"""

from __future__ import annotations

from typing import Any

import torch

from safety_filter.trust.registry import (
    CERTIFICATE_DIR,
    certificate_path,
    check_trust,
    shipped_claim,
    verified_names,
)

__all__ = ["CERTIFICATE_DIR", "certificate_path", "check_trust", "load_verified",
           "shipped_claim", "verified_names"]


def load_verified(name: str, device: torch.device | str = "cpu", trust: Any = "default"):
    """``(value_function, certificate dict)`` for a shipped verified model. Checked on load: the
    certificate's integrity, its binding to the weights and the system, and its signature by a
    trusted key (the project's, :data:`safety_filter.trust.signing.PROJECT_PUBLIC_KEY`, or one
    registered: :mod:`safety_filter.trust.policy`), and the same for the model's band file
    (``<name>.band.json``, when shipped), bound to this certificate. ``trust="none"`` skips the
    signatures; any other ``trust`` requires them (a shipped model's records claim to be one).
    ``ValueError`` naming the problem."""
    from safety_filter.trust.bands import read_band
    from safety_filter.trust.certificate import read_certificate
    from safety_filter.trust.policy import resolve_trust
    from training.pretrained import load_pretrained

    names = verified_names()
    if name not in names:
        raise ValueError(f"no shipped verified model {name!r}; shipped: {names}")
    policy = "none" if resolve_trust(trust) == "none" else "strict"
    vf = load_pretrained(name, device=device)
    path = certificate_path(name)
    cert = read_certificate(path, vf)
    check_trust(cert, str(path), policy, path)
    band = path.with_name(f"{name}.band.json")
    if band.is_file():
        read_band(band, cert, vf, trust=policy)
    return vf, cert
