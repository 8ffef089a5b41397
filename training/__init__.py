"""DeepReach training: SIREN value functions learned from the HJB variational inequality.

Public API::

    from training import train, TrainConfig, preset, load_value_function, import_reference
    vf = load_value_function("runs/dubins3d-avoid", device="cpu")   # vf.value / vf.gradient
    vf = training.random_value_function(system, width=512, depth=3, seed=0)
"""

from __future__ import annotations

from typing import Any

from training.io import load_value_function, save_value_function
from training.networks import Siren
from training.reference import import_reference
from training.value_function import InputEncoding, NeuralValueFunction, random_value_function

__all__ = [
    "InputEncoding", "NeuralValueFunction", "PRESETS", "Siren", "TrainConfig", "TrainResult",
    "import_reference", "load_pretrained", "load_value_function", "preset",
    "random_value_function", "save_value_function", "train",
]

_LAZY = {
    "train": "training.loop", "TrainResult": "training.loop",
    "TrainConfig": "training.config", "preset": "training.config", "PRESETS": "training.config",
    "load_pretrained": "training.pretrained",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'training' has no attribute {name!r}")
