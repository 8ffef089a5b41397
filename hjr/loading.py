"""What the command line accepts for a system and for a model.

* A **system** is a registry name (``hjr list``) or ``module:Class``, an importable subclass of
  :class:`~hj_envs.system.ControlAffineSystem` (the module is imported from the current directory
  or ``sys.path``); its constructor arguments come from repeatable ``--param KEY=VALUE`` flags
  (values parsed as JSON where they parse, else taken as strings).
* A **model** is a shipped name (``training/pretrained``, e.g. ``dubins3d-avoid``), a run
  directory, a model ``.json`` / ``.safetensors``, a ground-truth ``.npz``, or a published
  DeepReach network: its ``.pth`` (the three of the paper are recognised by their sha256) or a
  directory with the ``.pth`` and a ``config.json`` (:func:`training.import_reference`).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from hjr.errors import CLIError

if TYPE_CHECKING:  # imported where used: `hjr --help` must not import torch
    from hj_envs.system import ControlAffineSystem

__all__ = ["add_system_arguments", "describe_shipped", "load_model", "parse_params",
           "resolve_system", "shipped_certificate", "shipped_models"]


def parse_params(items: list[str] | None) -> dict:
    """``["velocity=0.8", "name=x"]`` -> ``{"velocity": 0.8, "name": "x"}``."""
    params: dict = {}
    for item in items or []:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise CLIError(f"--param expects KEY=VALUE, got {item!r}")
        try:
            params[key] = json.loads(raw)
        except json.JSONDecodeError:
            params[key] = raw
    return params


def parse_fixed(items: list[str] | None) -> dict[str, float]:
    """``--fix NAME=VALUE`` items (``["ox=0.2", "radius=0.3"]``) as ``{"ox": 0.2, ...}``: the
    state dimensions (parameters, usually) a slice, a plot or a certificate holds fixed."""
    fixed: dict[str, float] = {}
    for item in items or []:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise CLIError(f"--fix expects NAME=VALUE, got {item!r}")
        try:
            fixed[key] = float(raw)
        except ValueError:
            raise CLIError(f"--fix {key}: {raw!r} is not a number") from None
    return fixed


def add_fix_argument(p: argparse.ArgumentParser, what: str) -> None:
    """``--fix NAME=VALUE`` (repeatable): hold a parameter dimension at a value."""
    p.add_argument("--fix", action="append", default=[], metavar="NAME=VALUE",
                   help=f"hold a parameter dimension (e.g. a layout's ox, oy, radius) at a "
                        f"value: {what} (repeatable)")


def slice_model(vf, fixed: dict[str, float]):
    """``vf`` read on the slice ``fixed`` (:class:`hj_envs.slices.SlicedValueFunction`), or
    ``vf`` itself when nothing is fixed; a bad name or value is a :class:`CLIError`."""
    if not fixed:
        return vf
    from hj_envs.slices import SlicedValueFunction

    try:
        return SlicedValueFunction(vf, fixed)
    except ValueError as e:
        raise CLIError(str(e)) from None


def _import_class(spec: str) -> type:
    from hj_envs.system import ControlAffineSystem

    module_name, _, cls_name = spec.partition(":")
    if not module_name or not cls_name:
        raise CLIError(f"--system expects module:Class, got {spec!r}")
    if os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.insert(0, os.getcwd())
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise CLIError(f"cannot import module {module_name!r} of --system {spec}: {e}") from None
    cls = getattr(module, cls_name, None)
    if cls is None:
        raise CLIError(f"module {module_name!r} has no {cls_name!r} (--system {spec})")
    if not (isinstance(cls, type) and issubclass(cls, ControlAffineSystem)):
        raise CLIError(f"--system {spec}: {cls_name} is not a ControlAffineSystem subclass")
    return cls


def resolve_system(spec: str, params: dict | None = None) -> ControlAffineSystem:
    """A system from a registry name or ``module:Class``, built with ``params``."""
    params = params or {}
    if ":" in spec:
        cls = _import_class(spec)
        try:
            return cls(**params)
        except TypeError as e:
            raise CLIError(f"cannot build {spec} with parameters {params}: {e}") from None
    from hj_envs.systems import SYSTEMS, make_system

    if spec not in SYSTEMS:
        raise CLIError(f"unknown system {spec!r}; registered: {sorted(SYSTEMS)} "
                       "(or give module:Class)")
    try:
        return make_system(spec, **params)
    except TypeError as e:
        raise CLIError(f"bad parameters {params} for system {spec!r}: {e}") from None


def add_system_arguments(parser, required: bool = False) -> None:
    """``--system NAME|module:Class`` and ``--param KEY=VALUE`` (repeatable)."""
    parser.add_argument("--system", default=None, required=required, metavar="NAME|MODULE:CLASS",
                        help="the model's system: a registry name or an importable "
                             "ControlAffineSystem subclass module:Class (needed for a user's "
                             "own system; checked against the model's stored spec)")
    parser.add_argument("--param", action="append", default=None, metavar="KEY=VALUE",
                        help="system constructor argument (JSON value), repeatable")


def system_from_args(args) -> ControlAffineSystem | None:
    """The ``--system``/``--param`` system, or None when ``--system`` is not given."""
    if getattr(args, "system", None) is None:
        if getattr(args, "param", None):
            raise CLIError("--param needs --system")
        return None
    return resolve_system(args.system, parse_params(args.param))


def shipped_models() -> dict[str, bool]:
    """Every shipped model name (``training/pretrained``) -> whether its certificate ships too
    (a *verified* model, which ``hjr demo``, ``hjr rl`` and ``hjr audit NAME`` use as it is; the
    others have weights only, ``hjr verify NAME`` certifies them). The one list that ``hjr list``,
    ``hjr verify`` and ``hjr rl`` show."""
    from safety_filter.trust.shipped import verified_names
    from training.pretrained import pretrained_names

    verified = set(verified_names())
    return {name: name in verified for name in pretrained_names()}


def describe_shipped(models: dict[str, bool] | None = None) -> str:
    """``"a, b (verified); c (weights only, no certificate)"`` for :func:`shipped_models`."""
    models = shipped_models() if models is None else models
    verified = [n for n, v in models.items() if v]
    other = [n for n, v in models.items() if not v]
    parts = [f"{', '.join(verified)} (verified)"] if verified else []
    if other:
        parts.append(f"{', '.join(other)} (weights only, no certificate)")
    return "; ".join(parts) or "none"


def shipped_certificate(model: str) -> Path | None:
    """The shipped certificate of a shipped model name, or None."""
    from safety_filter.trust.shipped import certificate_path

    if Path(model).exists() or model not in shipped_models():
        return None
    path = certificate_path(model)
    return path if path.is_file() else None


def load_model(model: str, device: str = "cpu", system: ControlAffineSystem | None = None):
    """Any value function the command line names (see the module docstring).

    ``system``, when given, must equal the model's stored system (it is how a user's own system
    is rebuilt). Raises :class:`CLIError` naming what was tried when ``model`` is none of them.
    """
    p = Path(model)
    if not p.exists():
        if model in shipped_models():
            from training.pretrained import load_pretrained

            vf = load_pretrained(model, device=device)
            if system is not None and not system.same_as(vf.system):
                raise CLIError(f"shipped model {model!r} is for {vf.system.spec()}, not "
                               f"{system.spec()}")
            return vf
        raise CLIError(f"no such model file or run directory: {model} (nor is it a shipped "
                       f"model name: {describe_shipped()})")
    if p.suffix == ".npz" or (p.suffix == ".json" and p.with_suffix(".npz").exists()):
        from hj_envs.ground_truth import load_ground_truth

        if system is None:
            _require_registered_system(p.with_suffix(".json"), model)
        return load_ground_truth(p, system=system)
    if p.suffix == ".pth" or (p.is_dir() and any(p.glob("*.pth"))):
        from training import import_reference

        return import_reference(p, device=device)
    from training import load_value_function
    from training.io import resolve_model_json

    if system is None:
        try:
            _require_registered_system(resolve_model_json(p), model)
        except FileNotFoundError:
            pass  # the loader names the missing file
    return load_value_function(p, device=device, system=system)


def _require_registered_system(meta_path: Path, model: str) -> None:
    """A model whose stored system is not a registered one is loaded with ``--system``: say so
    in the command line's words (the library's message is about its ``system=`` argument)."""
    from hj_envs.systems import system_from_spec

    try:
        spec = json.loads(meta_path.read_text()).get("system")
    except (OSError, ValueError, AttributeError):
        return  # the loader names what is wrong with the file
    if not isinstance(spec, dict) or "name" not in spec:
        return
    try:
        system_from_spec(spec)
    except ValueError:
        raise CLIError(f"{model}: its system {spec['name']!r} ({spec.get('mode')}) is not a "
                       "registered system (hjr list); name its class with --system module:Class, "
                       "and its parameters with --param KEY=VALUE") from None
