"""DeepReach training: SIREN value functions learned from the HJB variational inequality.

Public API::

    from training import train, TrainConfig, preset, load_value_function, import_reference
    result = train(system, preset("dubins3d-avoid", "cpu"), "runs/dubins3d-avoid")
    vf = load_value_function("runs/dubins3d-avoid", device="cpu")   # vf.value / vf.gradient
    vf = training.random_value_function(system, width=512, depth=3, seed=0)
    vf = training.load_pretrained("dubins3d-avoid")     # shipped: dubins3d-avoid, dubins3d-reach,
                                                        # single-integrator
    vf = import_reference(".../deepreach-verification/dubins3d-avoid-poor")  # published nets
    res = training.refine(vf, safety_filter.verification.round_evaluation.scenario_evaluator(), "runs/refine")
                                                        # verification-guided refinement

Command line: ``hjr train SYSTEM --preset cpu --out DIR [--resume] [--FIELD VALUE ...]`` and
``hjr import-reference DIR --out OUT``. Modules: :mod:`training.networks` (SIREN),
:mod:`training.value_function` (encoding, parameterisations, fast gradient),
:mod:`training.losses`, :mod:`training.sampling`, :mod:`training.config` (config + presets),
:mod:`training.loop`, :mod:`training.checkpoint`, :mod:`training.io`, :mod:`training.reference`,
:mod:`training.evaluate`, :mod:`training.retraining`.
"""

from __future__ import annotations

from typing import Any

from training.io import load_value_function, save_value_function
from training.networks import Siren
from training.reference import import_reference
from training.value_function import InputEncoding, NeuralValueFunction, random_value_function

__all__ = [
    "InputEncoding", "NeuralValueFunction", "PRESETS", "RefineConfig", "RefineResult",
    "RoundEvaluation", "Siren", "TrainConfig", "TrainResult",
    "import_reference", "load_pretrained", "load_value_function", "preset",
    "random_value_function", "refine", "save_value_function", "train",
]

_LAZY = {
    "train": "training.loop", "TrainResult": "training.loop",
    "TrainConfig": "training.config", "preset": "training.config", "PRESETS": "training.config",
    "load_pretrained": "training.pretrained",
    "refine": "training.retraining", "RefineConfig": "training.retraining",
    "RefineResult": "training.retraining", "RoundEvaluation": "training.retraining",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'training' has no attribute {name!r}")
