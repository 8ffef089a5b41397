"""Value functions shipped with the package: ``training/pretrained/<name>.{json,safetensors}``.

The files sit directly in this package so that the package-data globs (``*.json``,
``*.safetensors``) ship them in wheels too.

    vf = training.load_pretrained("dubins3d-avoid")
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import torch

from training.io import load_value_function
from training.value_function import NeuralValueFunction

__all__ = ["PRETRAINED_DIR", "load_pretrained", "pretrained_names"]

PRETRAINED_DIR = Path(__file__).parent


def pretrained_names() -> list[str]:
    if not PRETRAINED_DIR.is_dir():
        return []
    return sorted(p.stem for p in PRETRAINED_DIR.glob("*.json")
                  if p.with_suffix(".safetensors").is_file())


def _register_adversaries() -> None:
    """Each shipped model of a system with a disturbance input becomes that system's default
    ``disturbance="adversarial"`` value (:mod:`hj_envs.envs.disturbances`), loaded on first use."""
    from hj_envs.envs.disturbances import register_default_adversary
    from hj_envs.systems import SYSTEMS, make_system

    for name in pretrained_names():
        if name in SYSTEMS:
            system = make_system(name)
            if system.disturbance_set is not None:
                register_default_adversary(system, partial(load_pretrained, name))


def load_pretrained(name: str, device: torch.device | str = "cpu") -> NeuralValueFunction:
    """Load a shipped model by name (``ValueError`` naming the known ones if unknown)."""
    names = pretrained_names()
    if name not in names:
        raise ValueError(f"unknown pretrained model {name!r}; shipped: {names}")
    return load_value_function(PRETRAINED_DIR / f"{name}.json", device=device)


_register_adversaries()
