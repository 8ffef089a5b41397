"""Run configuration: one frozen dataclass whose fields carry their own one-line docs, and presets.

Every field becomes a ``hjr train`` option (``--points 8000``, ``--no-adaptive-balance``), with the
field's doc as its help text (:func:`add_config_arguments`). Presets are per system:

* ``paper``: the paper's / DeepReach's settings: 3 hidden layers of 512 neurons, 65,000 points a
  step, Adam at 2e-5, 100k steps (plus 2k pretraining steps for ``vanilla``/``residual``).
* ``cpu``: sized for the 2-core machine this project is developed on (see each preset's note;
  the budgets are those of issue 3: 5 minutes for the single integrator, 30 for Dubins3D).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass, field, fields
from typing import Any

from training.value_function import PARAMETERIZATIONS, TERMINAL_BUILT_IN

#: config fields that change how a run is executed or reported, never its numbers (on one
#: device): a resumed run may set them differently
NON_SEMANTIC_FIELDS = frozenset({"threads", "progress", "tensorboard", "log_every",
                                 "checkpoint_every", "snapshot_every"})

__all__ = ["NON_SEMANTIC_FIELDS", "PRESETS", "TrainConfig", "add_config_arguments",
           "config_from_args", "preset", "preset_names"]


def _f(default: Any, doc: str) -> Any:
    return field(default=default, metadata={"doc": doc})


@dataclass(frozen=True)
class TrainConfig:
    """Hyperparameters of one DeepReach training run (each field documents itself)."""

    width: int = _f(512, "neurons per hidden SIREN layer")
    depth: int = _f(3, "hidden layers (width x width sine layers after the first)")
    omega_0: float = _f(30.0, "SIREN frequency omega_0 (all sine layers)")
    parameterization: str = _f("exact", "value form: vanilla (a*NN+b), residual (l+a*NN), "
                                        "exact (l+tau*a*NN), tube (l-tau*a*softplus(NN): "
                                        "V <= l by construction)")
    output_scale: float = _f(1.0, "a: scale of the network output in the value")
    output_offset: float = _f(0.0, "b: offset of the value (vanilla only)")
    periodic_embedding: bool = _f(True, "feed periodic state dims as (sin, cos)")
    target_feature: bool = _f(False, "also feed l(x) (scaled) to the network")
    kink_points: int = _f(0, "extra PDE points a step at the kinks of l (top discrepancy of "
                              "dl/dx vs its central difference among 64x as many candidates); "
                              "there the PDE takes dV/dx by central differences (0: off)")
    kink_smoothing: float = _f(0.02, "relative step h of those central differences")
    kink_weight: float = _f(1.0, "weight of the kink-point PDE loss")
    adaptive_points: int = _f(0, "extra PDE points a step where the HJB residual is largest: the "
                                 "top adaptive_points by |residual| under the current network "
                                 "among adaptive_oversample x as many uniform (x, tau) "
                                 "candidates (0: off)")
    adaptive_oversample: int = _f(4, "candidates per adaptive point")
    adaptive_weight: float = _f(1.0, "weight of the adaptive-point PDE loss")
    points: int = _f(65000, "collocation points (x, tau) per step")
    boundary_points: int = _f(10000, "extra points at tau = 0 for the boundary loss "
                                     "(vanilla/residual)")
    pretrain_steps: int = _f(2000, "steps at tau = 0 on the boundary loss only before the "
                                   "curriculum (skipped for exact)")
    steps: int = _f(100000, "training steps after pretraining")
    curriculum_steps: int = _f(90000, "steps over which the largest sampled tau grows from 0 to T")
    lr: float = _f(2e-5, "Adam learning rate")
    lr_final_factor: float = _f(1.0, "learning rate decays exponentially to lr * this at the end")
    loss_norm: str = _f("l1", "residual penalty: l1 (mean |r|) or l2 (mean r^2)")
    boundary_weight: float = _f(1.0, "initial weight of the boundary loss")
    adaptive_balance: bool = _f(True, "adapt the boundary weight to balance gradient sizes")
    balance_every: int = _f(10, "steps between adaptive-balance updates")
    balance_alpha: float = _f(0.1, "moving-average rate of the adaptive balance")
    grad_clip: float = _f(0.0, "clip the gradient norm to this (0: off)")
    seed: int = _f(0, "seed of the initialisation and of every sample")
    device: str = _f("cpu", "torch device")
    threads: int = _f(0, "torch CPU threads (0: auto, the cores idle at the start; "
                         "hj_envs.cpu)")
    checkpoint_every: int = _f(500, "steps between checkpoints")
    snapshot_every: int = _f(0, "steps between kept model snapshots (0: none)")
    log_every: int = _f(10, "steps between CSV log rows")
    progress: bool = _f(True, "show a tqdm progress bar")
    tensorboard: bool = _f(False, "also log to TensorBoard (when installed)")

    def __post_init__(self) -> None:
        def need(cond: bool, msg: str) -> None:
            if not cond:
                raise ValueError(f"TrainConfig: {msg}")

        need(self.parameterization in PARAMETERIZATIONS,
             f"parameterization must be one of {list(PARAMETERIZATIONS)}, got "
             f"{self.parameterization!r}")
        need(self.loss_norm in ("l1", "l2"), f"loss_norm must be l1 or l2, got {self.loss_norm!r}")
        for name in ("width", "points", "checkpoint_every", "log_every", "balance_every"):
            need(int(getattr(self, name)) >= 1, f"{name} must be >= 1")
        for name in ("depth", "pretrain_steps", "steps", "curriculum_steps", "boundary_points",
                     "snapshot_every", "threads"):
            need(int(getattr(self, name)) >= 0, f"{name} must be >= 0")
        need(self.curriculum_steps <= self.steps, "curriculum_steps must be <= steps")
        for name in ("lr", "omega_0", "lr_final_factor"):
            v = getattr(self, name)
            need(math.isfinite(v) and v > 0, f"{name} must be finite and > 0, got {v}")
        need(math.isfinite(self.output_scale) and self.output_scale != 0, "output_scale must be "
             "finite and non-zero")
        need(0 < self.balance_alpha <= 1, "balance_alpha must be in (0, 1]")
        need(0 < self.kink_smoothing < 1, "kink_smoothing must be in (0, 1)")
        need(self.kink_points >= 0 and self.kink_weight >= 0,
             "kink_points and kink_weight must be >= 0")
        need(self.adaptive_points >= 0 and self.adaptive_weight >= 0,
             "adaptive_points and adaptive_weight must be >= 0")
        need(self.adaptive_oversample >= 1, "adaptive_oversample must be >= 1")
        need(self.grad_clip >= 0 and self.boundary_weight >= 0,
             "grad_clip and boundary_weight must be >= 0")
        need(self.parameterization == "vanilla" or self.output_offset == 0.0,
             "output_offset is only used by the vanilla parameterization")
        if self.parameterization not in TERMINAL_BUILT_IN:
            need(self.boundary_points >= 1, "vanilla/residual need boundary_points >= 1")

    @property
    def effective_pretrain_steps(self) -> int:
        return 0 if self.parameterization in TERMINAL_BUILT_IN else self.pretrain_steps

    @property
    def total_steps(self) -> int:
        return self.effective_pretrain_steps + self.steps

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"TrainConfig: unknown fields {sorted(unknown)}")
        return cls(**d)

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)


# --------------------------------------------------------------------------- presets
_PAPER = dict(width=512, depth=3, points=65000, lr=2e-5, steps=100000, curriculum_steps=90000,
              pretrain_steps=2000, boundary_points=10000)

#: Dubins3D cpu preset, shared by avoid and reach
_DUBINS3D_CPU = dict(
    width=96, depth=2, omega_0=15.0, points=8000, boundary_points=2000, lr=1e-3,
    lr_final_factor=0.05, pretrain_steps=300, steps=6000, curriculum_steps=4000,
    checkpoint_every=250)

#: the CPU default of the higher-dimensional and user-defined systems: a short run (a start, not a
#: converged value; the verification says how good it is)
_CPU = dict(
    width=128, depth=2, omega_0=15.0, points=8000, boundary_points=2000, lr=1e-3,
    lr_final_factor=0.1, pretrain_steps=300, steps=4000, curriculum_steps=3000,
    checkpoint_every=250)

#: ``(system registry name, preset) -> field overrides``; "*" applies to every system
PRESETS: dict[tuple[str, str], dict] = {
    ("*", "paper"): _PAPER,
    # Single integrator, 2-D: 2 x 64 SIREN, 4k points + 500 kink points (without them the exact
    # form learns the unclamped ||x|| - tau - R; see training.losses); ~4.7 min on one busy core
    # here, mean |V - V_true| 0.0066, max 0.039 (issue 3, item 1).
    ("single-integrator", "cpu"): dict(
        width=64, depth=2, omega_0=10.0, points=4000, boundary_points=1000, lr=2e-3,
        lr_final_factor=0.05, pretrain_steps=200, steps=3000, curriculum_steps=1500,
        checkpoint_every=250, kink_points=500, kink_smoothing=0.1, kink_weight=5.0),
    # Dubins3D: 2 x 96 SIREN, 8k points, 6k steps; 9.6 min (avoid) / 11.2 min (reach) on one
    # busy core here; exact form: BRT IoU 0.989 / 0.994 and false-safe 0.05% / 0.09% of the domain
    # against a 101^3 grid (issue 3, item 2: <= 30 min, IoU >= 0.95, false-safe <= 1%).
    ("dubins3d-avoid", "cpu"): _DUBINS3D_CPU,
    ("dubins3d-reach", "cpu"): _DUBINS3D_CPU,
    # Air3D: the same 3-D box as the car ([-1, 1]^2 x [-pi, pi)), turn rates of 3 rad/s
    ("air3d", "cpu"): _DUBINS3D_CPU,
    ("dubins3d-avoid-wind", "cpu"): _DUBINS3D_CPU,
    # The 9-D system uses _CPU as it is (the "*" entry). Rocket: l(x) spans about [-10, 130] over
    # the domain, so the network's output is scaled by 50 (V - l reaches tens of units).
    ("rocket-landing", "cpu"): {**_CPU, "output_scale": 50.0},
    # Cart-pole (4-D, l(x) in [-0.43, 1] over the domain): the "*" settings, named here so that
    # they can be tuned in one place; UNTESTED for accuracy (no run against the grid yet).
    ("cartpole", "cpu"): _CPU,
    ("*", "cpu"): _CPU,
}


def preset_names() -> list[str]:
    return sorted({p for _, p in PRESETS})


def preset(system: Any, name: str, **overrides: Any) -> TrainConfig:
    """The ``name`` preset for ``system`` (an object or a registry name), with ``overrides``.

    Raises ``ValueError`` for an unknown preset name.
    """
    key = system if isinstance(system, str) else _registry_key(system)
    if name not in preset_names():
        raise ValueError(f"unknown preset {name!r}; known: {preset_names()}")
    base = PRESETS.get((key, name), PRESETS.get(("*", name)))
    return TrainConfig(**{**base, **overrides})


def _registry_key(system: Any) -> str:
    from hj_envs.systems import registry_name

    return registry_name(system) or "*"


# --------------------------------------------------------------------------- CLI
def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """One option per :class:`TrainConfig` field (default None = "keep the preset's value")."""
    group = parser.add_argument_group("training config (overrides the preset)")
    for f in fields(TrainConfig):
        doc = f.metadata.get("doc", "")
        if f.type in ("bool", bool):
            group.add_argument(_flag(f.name), dest=f.name, default=None,
                               action=argparse.BooleanOptionalAction, help=doc)
        else:
            typ = {"int": int, "float": float, "str": str}.get(str(f.type), str)
            group.add_argument(_flag(f.name), dest=f.name, default=None, type=typ, help=doc,
                               metavar=typ.__name__.upper())


def config_from_args(system: Any, preset_name: str, args: argparse.Namespace) -> TrainConfig:
    overrides = {f.name: getattr(args, f.name) for f in fields(TrainConfig)
                 if getattr(args, f.name, None) is not None}
    return preset(system, preset_name, **overrides)
