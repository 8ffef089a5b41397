"""Value functions shipped with the package: ``training/pretrained/<name>.{json,safetensors}``.

The files sit directly in this package so that the package-data globs (``*.json``,
``*.safetensors``) ship them in wheels too.

    vf = training.load_pretrained("dubins3d-avoid")
"""

from __future__ import annotations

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


def load_pretrained(name: str, device: torch.device | str = "cpu") -> NeuralValueFunction:
    """Load a shipped model by name (``ValueError`` naming the known ones if unknown)."""
    names = pretrained_names()
    if name not in names:
        raise ValueError(f"unknown pretrained model {name!r}; shipped: {names}")
    return load_value_function(PRETRAINED_DIR / f"{name}.json", device=device)
