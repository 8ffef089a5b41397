"""Import the published DeepReach reference networks (Lin & Bansal's deepreach-verification).

Each reference directory holds ``model_final.pth`` (a PyTorch state dict; read with
``torch.load(weights_only=True)``, which refuses arbitrary pickled objects) and ``config.json``
(layout, input and output conversions, system, sha256, check points). Their network is a SIREN
``4 -> 512 -> 512 -> 512 -> 512 -> 1`` with ``sin(30 z)`` after every affine layer but the last,
which is our :class:`~training.networks.Siren` with ``hidden_layers = 3``; their state-dict keys
``net.net.{k}.0.weight/bias`` map to ours (``layers.{k}`` for ``k < 4``, ``out`` for the last).

Input (time first): ``[tau, (x_i - mean_i) / var_i]`` with the heading wrapped to ``[-pi, pi)``;
``tau`` is not normalised. That is an affine :class:`~training.value_function.InputEncoding` with
``time_mean = 0, time_scale = 1`` and ``wrap`` on the heading. Output:
``V = out * value_var / value_normto + value_mean``, i.e. the ``vanilla`` parameterisation with
``a = value_var / value_normto`` and ``b = value_mean``.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path

import torch

from hj_envs.systems import make_system
from training.networks import Siren
from training.value_function import InputEncoding, NeuralValueFunction

__all__ = ["REFERENCE_CONFIGS", "import_reference", "reference_system"]

#: configs of the three networks published with the paper (``runs/<name>/training/checkpoints/
#: model_final.pth`` in the paper's code repository, sia-lab-git/deepreach-verification, MIT):
#: dubins3d-avoid-expert, dubins3d-avoid-poor, dubins3d-reach-expert
REFERENCE_CONFIGS = Path(__file__).parent / "reference_configs"


def _locate(path: Path) -> tuple[Path, dict, str]:
    """``(the .pth file, its config, where the config came from)`` for a reference path."""
    if path.is_dir():
        cfg_path = path / "config.json"
        pths = sorted(path.glob("*.pth"))
        if len(pths) != 1:
            raise ValueError(f"{path}: expected exactly one .pth file, found "
                             f"{[p.name for p in pths]}")
        pth = pths[0]
    elif path.suffix == ".pth" and path.is_file():
        pth, cfg_path = path, path.parent / "config.json"
    else:
        raise FileNotFoundError(f"{path}: not a reference network (a .pth file or a directory "
                                "with one)")
    if cfg_path.is_file():
        try:
            return pth, json.loads(cfg_path.read_text()), str(cfg_path)
        except json.JSONDecodeError as e:
            raise ValueError(f"{cfg_path}: corrupt JSON ({e})") from None
    sha = hashlib.sha256(pth.read_bytes()).hexdigest()
    for known in sorted(REFERENCE_CONFIGS.glob("*.json")):
        cfg = json.loads(known.read_text())
        if cfg.get("sha256") == sha:
            return pth, cfg, f"shipped config {known.stem}"
    names = ", ".join(p.stem for p in sorted(REFERENCE_CONFIGS.glob("*.json")))
    raise ValueError(f"{pth}: no config.json beside it and its sha256 {sha} is none of the "
                     f"published networks ({names})")

_LAYERS_RE = re.compile(r"^\s*\d+(\s*->\s*\d+)+\s*$")


def _parse_vector(text: str, name: str) -> list[float]:
    m = re.search(rf"{name}\s*=\s*\[([^\]]*)\]", text)
    if not m:
        raise ValueError(f"reference config: cannot find '{name} = [...]' in {text!r}")
    return [float(v) for v in m.group(1).split(",")]


def reference_system(cfg: dict):
    """Our system for a reference ``config.json``'s ``system`` block."""
    s = cfg["system"]
    name, mode = s.get("name"), s.get("mode")
    if name != "dubins3d":
        raise ValueError(f"reference import supports dubins3d networks, got system {name!r}")
    return make_system(f"dubins3d-{mode}", velocity=s["velocity"], omega_max=s["omega_max"],
                       radius=s["goal_radius"], horizon=s["horizon"])


def import_reference(
    directory: str | os.PathLike,
    device: torch.device | str = "cpu",
    check: bool = True,
    atol: float = 2e-5,
) -> NeuralValueFunction:
    """Load a reference network as a :class:`NeuralValueFunction`.

    ``directory``: a directory with one ``.pth`` and its ``config.json``, or a ``.pth`` file (or a
    directory with only the ``.pth``) of one of the three published networks, whose config then
    comes from :data:`REFERENCE_CONFIGS` (matched by the file's sha256). Verifies the ``.pth``
    file's sha256 against the config and, when ``check``, that every ``check_points`` entry
    (``x``, ``tau`` -> ``V``) is reproduced to ``atol`` (else ``ValueError``).
    """
    pth, cfg, where = _locate(Path(directory))
    data = pth.read_bytes()
    sha = hashlib.sha256(data).hexdigest()
    if "sha256" in cfg and sha != cfg["sha256"]:
        raise ValueError(f"{pth}: sha256 {sha} does not match {where}'s {cfg['sha256']}")
    pths = [pth]
    try:
        sd = torch.load(pths[0], map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises several error types here
        raise ValueError(f"{pths[0]}: cannot read the state dict safely ({e})") from None

    layers = cfg["network"]["layers"]
    if not _LAYERS_RE.match(layers):
        raise ValueError(f"reference config: cannot parse layers {layers!r}")
    widths = [int(v) for v in layers.split("->")]
    if widths[-1] != 1 or len(set(widths[1:-1])) != 1:
        raise ValueError(f"reference config: unsupported layout {layers!r}")
    act = cfg["network"].get("activation", "")
    m = re.search(r"sin\(\s*([0-9.]+)\s*z\s*\)", act)
    omega = float(m.group(1)) if m else 30.0
    n_affine = len(widths) - 1
    net = Siren(widths[0], widths[1], n_affine - 2, 1, omega, omega)
    mapping = {f"net.net.{k}.0.{p}": (f"layers.{k}.{p}" if k < n_affine - 1 else f"out.{p}")
               for k in range(n_affine) for p in ("weight", "bias")}
    if set(sd) != set(mapping):
        raise ValueError(f"{pths[0]}: unexpected keys {sorted(set(sd) ^ set(mapping))}")
    net.load_state_dict({mapping[k]: v.float() for k, v in sd.items()})
    net.to(device)

    system = reference_system(cfg)
    inp = cfg["input"]
    if inp.get("order", [None])[0] != "time_to_go":
        raise ValueError(f"reference config: expected time first, got order {inp.get('order')}")
    mean = _parse_vector(inp["state_normalisation"], "mean")
    var = _parse_vector(inp["state_normalisation"], "var")
    n = system.state_dim
    if len(mean) != n or len(var) != n or widths[0] != n + 1:
        raise ValueError("reference config: normalisation or input width does not match the system")
    enc = InputEncoding(
        time_mean=0.0, time_scale=1.0, kinds=("affine",) * n, means=tuple(mean),
        scales=tuple(var), periods=tuple(h - lo for lo, h in zip(system.domain_low,
                                                                 system.domain_high)),
        wrap=tuple(i in system.periodic_dims for i in range(n)),
    )
    out = cfg["output"]
    if out.get("residual_on_target"):
        raise ValueError("reference config: residual_on_target networks are not supported")
    a = float(out["value_var"]) / float(out["value_normto"])
    vf = NeuralValueFunction(
        system, net, "vanilla", enc, output_scale=a, output_offset=float(out["value_mean"]),
        metadata={"imported_from": str(directory), "source": cfg.get("source"),
                  "source_sha256": sha, "training": cfg.get("training")},
    )
    if check:
        pts = cfg.get("check_points", [])
        if not pts:
            raise ValueError(f"{where}: no check_points to verify the import against")
        x = torch.tensor([p["x"] for p in pts], dtype=torch.float32, device=device)
        tau = torch.tensor([p["tau"] for p in pts], dtype=torch.float32, device=device)
        want = torch.tensor([p["V"] for p in pts], dtype=torch.float32, device=device)
        with torch.no_grad():
            got = vf.value(x, tau)
        err = (got - want).abs().max().item()
        if err > atol:
            raise ValueError(f"{directory}: imported network misses the check points by {err:.3g} > {atol}")
        vf.metadata["check_points_max_error"] = err
    return vf
