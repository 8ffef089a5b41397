"""Shipped verified models: a pretrained value function (``training/pretrained/<name>/``) and the
certificate issued for exactly those weights (``safety_filter/certificates/<name>.json``).

    vf, certificate = load_verified("dubins3d-avoid")
    env = SafetyFilterWrapper(gym.make("hj_envs/Dubins3DAvoid-v0"), vf, certificate)
"""

from __future__ import annotations

from pathlib import Path

import torch

__all__ = ["CERTIFICATE_DIR", "certificate_path", "load_verified", "verified_names"]

CERTIFICATE_DIR = Path(__file__).parents[1] / "certificates"


def verified_names() -> list[str]:
    """Names that have both shipped weights and a shipped certificate."""
    from training.pretrained import pretrained_names

    return [n for n in pretrained_names() if certificate_path(n).is_file()]


def certificate_path(name: str) -> Path:
    return CERTIFICATE_DIR / f"{name}.json"


def load_verified(name: str, device: torch.device | str = "cpu"):
    """``(value_function, certificate dict)`` for a shipped verified model; the certificate's
    integrity, its signature by the project's key (:data:`safety_filter.trust.signing.PROJECT_PUBLIC_KEY`)
    and its binding to the weights and the system are checked on load."""
    from safety_filter.trust.certificate import read_certificate
    from training.pretrained import load_pretrained

    names = verified_names()
    if name not in names:
        raise ValueError(f"no shipped verified model {name!r}; shipped: {names}")
    vf = load_pretrained(name, device=device)
    return vf, read_certificate(certificate_path(name), vf, public_key="project")
