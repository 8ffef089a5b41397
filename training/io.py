"""Saving and loading value functions: safetensors weights + JSON metadata, atomic, never pickled.

A saved model is two files side by side, ``<stem>.safetensors`` (the SIREN weights, keys as in
``Siren.state_dict()``) and ``<stem>.json``:

    {"schema": "hj-envs/neural-value-function", "schema_version": 1,
     "system": {"name", "mode", "params"}, "weights_file": "<stem>.safetensors",
     "sha256": "<sha256 of the weights file>", "network": {...}, "parameterization": ...,
     "encoding": {...}, "output_scale": a, "output_offset": b, "package_version": ...,
     "metadata": {...training config, step, losses or import provenance...}}

A run directory holds ``model.json`` / ``model.safetensors`` (the latest model); a path to that
directory, to the JSON or to the safetensors file all load the same model.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import safetensors.torch
import torch

import hj_envs
from hj_envs.fileio import atomic_write_bytes, atomic_write_json, read_verified
from hj_envs.system import ControlAffineSystem, canonical
from training.networks import Siren
from training.value_function import InputEncoding, NeuralValueFunction

__all__ = ["MODEL_SCHEMA", "load_value_function", "resolve_model_json", "save_value_function",
           "spec_equal"]

MODEL_SCHEMA = "hj-envs/neural-value-function"
SCHEMA_VERSION = 1


def package_version() -> str:
    return hj_envs.__version__


def save_value_function(
    vf: NeuralValueFunction, path: str | os.PathLike, metadata: dict | None = None
) -> Path:
    """Save ``vf``; ``path`` is a directory (-> ``model.*`` inside) or a ``.json`` file stem.

    Returns the JSON path. The weights file is written first, the JSON (holding its sha256) last, so
    a reader never sees a JSON whose weights are not complete.
    """
    path = Path(path)
    json_path = path / "model.json" if path.suffix not in (".json", ".safetensors") else \
        path.with_suffix(".json")
    weights_path = json_path.with_suffix(".safetensors")
    data = vf.weights_bytes()
    atomic_write_bytes(weights_path, data)
    meta = {"schema": MODEL_SCHEMA, "schema_version": SCHEMA_VERSION,
            "system": vf.system.spec(), "weights_file": weights_path.name,
            "sha256": hashlib.sha256(data).hexdigest(), **vf.model_spec(),
            "package_version": package_version(),
            "metadata": {**vf.metadata, **(metadata or {})}}
    atomic_write_json(json_path, meta)
    return json_path


def resolve_model_json(path: str | os.PathLike) -> Path:
    """The model JSON for a run directory, a ``.json`` or a ``.safetensors`` path."""
    p = Path(path)
    if p.is_dir():
        cand = p / "model.json"
        if not cand.exists():
            raise FileNotFoundError(f"{p} is a directory without model.json (not a model or run dir)")
        return cand
    if p.suffix == ".safetensors":
        p = p.with_suffix(".json")
    if not p.exists():
        raise FileNotFoundError(f"no model metadata at {p}")
    return p


def _read_json(path: Path) -> dict:
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: metadata is not UTF-8 text (corrupt file?)") from None
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: corrupt or truncated JSON metadata ({e})") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: metadata must be a JSON object")
    return meta


def _resolve_system(meta: dict, where: Path, system: ControlAffineSystem | str | None
                    ) -> ControlAffineSystem:
    from hj_envs.systems import make_system, system_from_spec

    spec = meta.get("system")
    if not isinstance(spec, dict) or "name" not in spec:
        raise ValueError(f"{where}: metadata has no system spec")
    if isinstance(system, str):
        system = make_system(system)
    if system is not None:
        if not isinstance(system, ControlAffineSystem):
            raise TypeError(f"system must be a ControlAffineSystem or registry name, got "
                            f"{type(system).__name__}")
        if not spec_equal(system.spec(), spec) and not _same_dynamics(system, spec):
            raise ValueError(
                f"{where}: checkpoint is for system {spec.get('name')!r} ({spec.get('mode')}) "
                f"with params {spec.get('params')}, but the caller named {system.name!r} "
                f"({system.mode}) with params {system.params()}")
        return system
    try:
        return system_from_spec(spec)
    except ValueError as e:
        raise ValueError(f"{where}: cannot rebuild its system ({e}); pass system=... "
                         "(a user-defined system object)") from None


def _same_dynamics(system: ControlAffineSystem, spec: dict) -> bool:
    """``system`` differs from the stored ``spec`` only in its policy's parameters
    (:attr:`~hj_envs.policy.StabilisedPolicy.POLICY_PARAMS`): the network's values are the same,
    and the caller chooses the stabiliser the value policy hands over to."""
    from hj_envs.systems import system_from_spec

    try:
        return system_from_spec(spec).same_dynamics_as(system)
    except ValueError:
        return False


def spec_equal(a: dict, b: dict) -> bool:
    """Whether two system specs describe the same system (:func:`hj_envs.system.canonical`)."""
    return canonical(a) == canonical(b)


def load_value_function(
    path: str | os.PathLike,
    device: torch.device | str = "cpu",
    system: ControlAffineSystem | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> NeuralValueFunction:
    """Load a saved :class:`NeuralValueFunction`.

    Args:
        path: a run/model directory, the model ``.json`` or its ``.safetensors``.
        device: where to put the network.
        system: if given (object or registry name), the checkpoint's system must equal it, else
            ``ValueError``; if None, the system is rebuilt from the stored spec.
        dtype: network dtype.

    Raises:
        FileNotFoundError: missing files. ValueError: corrupt/truncated JSON or weights, sha256
        mismatch, wrong schema, shape mismatch, or a system other than ``system``.
    """
    json_path = resolve_model_json(path)
    meta = _read_json(json_path)
    if meta.get("schema") != MODEL_SCHEMA:
        raise ValueError(f"{json_path}: not a neural value function (schema {meta.get('schema')!r})")
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"{json_path}: unsupported schema_version {meta.get('schema_version')!r}")
    weights_path = json_path.parent / str(meta.get("weights_file", ""))
    data = read_verified(weights_path, meta.get("sha256"), str(json_path),
                         "corrupt, truncated or swapped weights")
    try:
        state = safetensors.torch.load(data)
    except Exception as e:  # noqa: BLE001 - safetensors raises its own error types
        raise ValueError(f"{weights_path}: not a valid safetensors file ({e})") from None
    sysm = _resolve_system(meta, json_path, system)
    try:
        net_cfg = {k: v for k, v in meta["network"].items() if k != "kind"}
        net = Siren(**net_cfg)
        enc = InputEncoding.from_dict(meta["encoding"])
        param = meta["parameterization"]
        a, b = float(meta["output_scale"]), float(meta["output_offset"])
    except (KeyError, TypeError) as e:
        raise ValueError(f"{json_path}: malformed model metadata ({e})") from None
    expected = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in state.items()}
    if expected != got:
        raise ValueError(f"{weights_path}: weight shapes {got} do not match the network {expected}")
    net.load_state_dict(state)
    net.to(device=device, dtype=dtype)
    return NeuralValueFunction(sysm, net, param, enc, output_scale=a, output_offset=b,
                               metadata=meta.get("metadata", {}))
