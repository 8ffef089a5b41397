"""Training checkpoints: weights + optimizer + RNG state in safetensors, metadata in JSON.

A run directory holds

* ``state-<step>.safetensors``: tensors ``model.<name>`` (weights), ``optim.<i>.<key>`` (Adam
  moments and step counts per parameter index), ``rng.sample`` (the sampling generator's state),
  ``balance.weight`` (float64, the adaptive boundary weight), ``wall.seconds`` (float64);
* ``state.json``: ``{"schema": "hj-envs/train-state", "schema_version": 1, "step", "state_file",
  "sha256", "config", "system", "losses", "package_version"}``.

The state file is written first under a new name, then ``state.json`` is replaced atomically to
point at it, then older state files are removed: at every instant ``state.json`` names a complete
file, so a run killed at any point (SIGKILL included) resumes from its last checkpoint.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import safetensors.torch
import torch

from hj_envs.fileio import atomic_write_bytes, atomic_write_json, read_verified
from training.io import package_version

__all__ = ["STATE_SCHEMA", "TrainState", "load_train_state", "save_train_state"]

STATE_SCHEMA = "hj-envs/train-state"
SCHEMA_VERSION = 1


@dataclass
class TrainState:
    """What a resume needs beyond the config: the step reached and the tensors of the module doc."""

    step: int
    model: dict[str, torch.Tensor]
    optim: dict
    rng: torch.Tensor
    balance_weight: float
    wall_seconds: float
    losses: dict


def _optim_tensors(optim_state: dict) -> dict[str, torch.Tensor]:
    out = {}
    for idx, st in optim_state["state"].items():
        for key, val in st.items():
            t = val if isinstance(val, torch.Tensor) else torch.tensor(val)
            out[f"optim.{idx}.{key}"] = t.detach().to("cpu").reshape(t.shape).contiguous()
    return out


def save_train_state(run_dir: Path, state: TrainState, config: dict, system_spec: dict) -> Path:
    """Write a checkpoint atomically (see the module docstring); returns ``state.json``'s path."""
    run_dir = Path(run_dir)
    tensors = {f"model.{k}": v.detach().to("cpu").contiguous() for k, v in state.model.items()}
    tensors.update(_optim_tensors(state.optim))
    tensors["rng.sample"] = state.rng.to("cpu").contiguous()
    tensors["balance.weight"] = torch.tensor([state.balance_weight], dtype=torch.float64)
    tensors["wall.seconds"] = torch.tensor([state.wall_seconds], dtype=torch.float64)
    data = safetensors.torch.save(tensors)
    name = f"state-{state.step:08d}.safetensors"
    atomic_write_bytes(run_dir / name, data)
    meta = {"schema": STATE_SCHEMA, "schema_version": SCHEMA_VERSION, "step": state.step,
            "state_file": name, "sha256": hashlib.sha256(data).hexdigest(),
            "param_groups": [{k: v for k, v in g.items() if k != "params"}
                             for g in state.optim["param_groups"]],
            "config": config, "system": system_spec, "losses": state.losses,
            "package_version": package_version()}
    path = run_dir / "state.json"
    atomic_write_json(path, meta)
    for old in run_dir.glob("state-*.safetensors"):
        if old.name != name:
            old.unlink(missing_ok=True)
    return path


def load_train_state(run_dir: Path) -> tuple[TrainState, dict]:
    """Read ``state.json`` and its state file; ``ValueError`` on anything corrupt or mismatched."""
    run_dir = Path(run_dir)
    path = run_dir / "state.json"
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: corrupt or truncated checkpoint metadata ({e})") from None
    if meta.get("schema") != STATE_SCHEMA or meta.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"{path}: not a training checkpoint of schema {STATE_SCHEMA} v1")
    f = run_dir / str(meta.get("state_file"))
    data = read_verified(f, meta.get("sha256"), str(path), "corrupt or truncated checkpoint")
    try:
        t = safetensors.torch.load(data)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"{f}: not a valid safetensors file ({e})") from None
    model = {k[len("model."):]: v for k, v in t.items() if k.startswith("model.")}
    ostate: dict = {}
    for k, v in t.items():
        if k.startswith("optim."):
            _, idx, key = k.split(".", 2)
            ostate.setdefault(int(idx), {})[key] = v
    groups = meta["param_groups"]
    n_params = sum(1 for _ in model)
    optim = {"state": ostate, "param_groups": [{**g, "params": list(range(n_params))}
                                               for g in groups]}
    state = TrainState(step=int(meta["step"]), model=model, optim=optim, rng=t["rng.sample"],
                       balance_weight=float(t["balance.weight"][0]),
                       wall_seconds=float(t["wall.seconds"][0]), losses=meta.get("losses", {}))
    return state, meta
