"""The paper's figures (matplotlib), for any value functions: grid, analytic or learned.

Colours follow the paper: the learned ("trained") BRT filled yellow, the recovered BRT blue, the
ground-truth BRT boundary black. With ``delta`` the recovered BRT is ``{V(x, tau) <= delta}``
(avoid: its complement is the recovered safe set ``{V > delta}``; reach: the recovered reach set
``{V < delta}``, the same region up to its boundary).

* :func:`plot_brt_slices` — the generic one: 2-D slices (two state axes, the others fixed) at several
  values of a third coordinate.
* :func:`plot_dubins3d_slices` — px-py slices at three headings.
* :func:`plot_multivehicle_slices` and :func:`plot_min_distance_histogram` — the 9-D system:
  car 1's position slices at three headings, and the minimum pairwise distance along trajectories
  from the learned and the recovered safe sets, with the collision distance marked.
* :func:`plot_rocket_slices` — px-py slices at three vertical speeds with trajectories from the
  recovered set into the landing zone.

Every function returns the :class:`matplotlib.figure.Figure`; :func:`save_figure` writes a PNG
atomically. Matplotlib is imported inside the functions (the Agg backend works headless).
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from hj_envs.metrics import policy_rollout, sample_in_set
from hj_envs.value import ValueFunction

__all__ = ["LEARNED_COLOR", "RECOVERED_COLOR", "TRUTH_COLOR", "plot_brt_slices",
           "plot_dubins3d_slices", "plot_min_distance_histogram", "plot_multivehicle_slices",
           "plot_rocket_slices", "save_figure", "slice_grid"]

LEARNED_COLOR = "#f2c80f"
RECOVERED_COLOR = "#1f5fbf"
TRUTH_COLOR = "black"
TARGET_COLOR = "#2ca02c"


def slice_grid(system, x_axis: int, y_axis: int, base_state: Sequence[float],
               resolution: int = 201, dtype: torch.dtype = torch.float32,
               xlim: tuple[float, float] | None = None, ylim: tuple[float, float] | None = None):
    """States on a ``resolution^2`` mesh over two axes (the domain's range, or ``xlim``/``ylim``),
    the others at ``base_state``: returns ``(X [R, R], Y [R, R], states [R*R, n])`` (``X`` varies
    along columns)."""
    if len(base_state) != system.state_dim:
        raise ValueError(f"base_state needs {system.state_dim} entries, got {len(base_state)}")
    xlim = xlim or (system.domain_low[x_axis], system.domain_high[x_axis])
    ylim = ylim or (system.domain_low[y_axis], system.domain_high[y_axis])
    xs = np.linspace(xlim[0], xlim[1], resolution)
    ys = np.linspace(ylim[0], ylim[1], resolution)
    X, Y = np.meshgrid(xs, ys, indexing="xy")
    states = np.tile(np.asarray(base_state, dtype=np.float64), (X.size, 1))
    states[:, x_axis], states[:, y_axis] = X.ravel(), Y.ravel()
    return X, Y, torch.as_tensor(states, dtype=dtype)


def _values_on(vf: ValueFunction, states: torch.Tensor, tau: float, shape, batch: int = 65536):
    out = []
    with torch.no_grad():
        for i in range(0, states.shape[0], batch):
            out.append(vf.value(states[i:i + batch], tau).detach().cpu().double())
    return torch.cat(out).numpy().reshape(shape)


def _fill_below(ax, X, Y, V, level, color, alpha, label):
    from matplotlib.patches import Patch

    if np.nanmin(V) <= level:
        ax.contourf(X, Y, V, levels=[np.nanmin(V) - 1.0, level], colors=[color], alpha=alpha)
    return Patch(facecolor=color, alpha=alpha, label=label)


def _boundary(ax, X, Y, V, level, color, lw, ls, label):
    from matplotlib.lines import Line2D

    if np.nanmin(V) < level < np.nanmax(V):
        ax.contour(X, Y, V, levels=[level], colors=[color], linewidths=lw, linestyles=ls)
    return Line2D([0], [0], color=color, lw=lw, ls=ls, label=label)


def plot_brt_slices(
    system,
    x_axis: int,
    y_axis: int,
    slice_dim: int,
    slice_values: Sequence[float],
    base_state: Sequence[float] | None = None,
    learned: ValueFunction | None = None,
    delta: float | None = None,
    truth: ValueFunction | None = None,
    tau: float | None = None,
    resolution: int = 201,
    slice_label: str | None = None,
    title: str | None = None,
    trajectories: Sequence[np.ndarray | None] | None = None,
    decorate=None,
    xlim: tuple[float, float] | None = None,
    ylim: tuple[float, float] | None = None,
):
    """Slices of the learned BRT (filled), the recovered BRT (filled, or its border when it lies
    inside the learned one) and the ground-truth BRT boundary (black line), one panel per value of
    ``slice_dim``.

    Args:
        system: the system (gives axes names and the domain).
        x_axis, y_axis: state indices on the panel axes; slice_dim: the coordinate that changes
            between panels, taking ``slice_values``; base_state: the other coordinates (default:
            the domain centre).
        learned: the value function under test (optional); delta: its recovered level (optional).
        truth: the ground-truth value function (optional); its BRT is filled grey when there is
            no learned one, so a ground-truth-only figure still shows the set.
        tau: time-to-go of the slices (default: the horizon).
        trajectories: per panel, an optional ``[S, K, 2]`` array of (x, y) paths to draw.
        decorate: optional ``f(ax)`` called on each panel (e.g. to draw a goal region).
        xlim, ylim: zoom to these ranges (default: the domain).
    """
    import matplotlib.pyplot as plt

    if learned is None and truth is None:
        raise ValueError("plot_brt_slices needs a learned and/or a ground-truth value function")
    t = float(system.horizon if tau is None else tau)
    if base_state is None:
        base_state = [0.5 * (lo + hi) for lo, hi in zip(system.domain_low, system.domain_high)]
    names = system.state_names
    k = len(slice_values)
    fig, axes = plt.subplots(1, k, figsize=(4.2 * k, 4.2), squeeze=False, constrained_layout=True)
    handles = []
    for i, (ax, sv) in enumerate(zip(axes[0], slice_values)):
        base = list(base_state)
        base[slice_dim] = float(sv)
        X, Y, states = slice_grid(system, x_axis, y_axis, base, resolution, xlim=xlim, ylim=ylim)
        handles = []
        if learned is not None:
            Vl = _values_on(learned, states, t, X.shape)
            handles.append(_fill_below(ax, X, Y, Vl, 0.0, LEARNED_COLOR, 0.85, "learned BRT"))
            if delta is not None:
                if delta <= 0:  # recovered BRT inside the learned one: draw its border on top
                    handles.append(_boundary(ax, X, Y, Vl, delta, RECOVERED_COLOR, 2.0, "-",
                                             f"recovered BRT (delta={delta:.3g})"))
                else:  # recovered BRT around the learned one: fill it, learned on top, border
                    h = _fill_below(ax, X, Y, Vl, delta, RECOVERED_COLOR, 0.45,
                                    f"recovered BRT (delta={delta:.3g})")
                    _fill_below(ax, X, Y, Vl, 0.0, LEARNED_COLOR, 0.85, "learned BRT")
                    _boundary(ax, X, Y, Vl, delta, RECOVERED_COLOR, 1.2, "-", "")
                    handles.append(h)
        if truth is not None:
            Vt = _values_on(truth, states, t, X.shape)
            if learned is None:
                handles.append(_fill_below(ax, X, Y, Vt, 0.0, "0.75", 1.0, "ground-truth BRT"))
            handles.append(_boundary(ax, X, Y, Vt, 0.0, TRUTH_COLOR, 1.6, "-",
                                     "ground-truth BRT boundary"))
        if decorate is not None:
            decorate(ax)
        if trajectories is not None and trajectories[i] is not None:
            tr = np.asarray(trajectories[i])
            for j in range(tr.shape[1]):
                ax.plot(tr[:, j, 0], tr[:, j, 1], color="crimson", lw=0.9)
                ax.plot(tr[0, j, 0], tr[0, j, 1], "o", color="crimson", ms=3)
        ax.set_xlim(*(xlim or (system.domain_low[x_axis], system.domain_high[x_axis])))
        ax.set_ylim(*(ylim or (system.domain_low[y_axis], system.domain_high[y_axis])))
        ax.set_xlabel(names[x_axis])
        ax.set_ylabel(names[y_axis])
        lab = slice_label or names[slice_dim]
        ax.set_title(f"{lab} = {_fmt(sv)}")
        ax.set_aspect("auto")
    axes[0][-1].legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.9)
    fig.suptitle(title or f"{system.name} ({system.mode}), tau = {t:g}")
    return fig


def _fmt(v: float) -> str:
    for num, name in ((0, "0"), (math.pi, "pi"), (-math.pi, "-pi"), (math.pi / 2, "pi/2"),
                      (-math.pi / 2, "-pi/2"), (math.pi / 4, "pi/4"), (3 * math.pi / 4, "3pi/4")):
        if abs(v - num) < 1e-9:
            return name
    return f"{v:.3g}"


def plot_dubins3d_slices(
    system=None, learned: ValueFunction | None = None, delta: float | None = None,
    truth: ValueFunction | None = None, headings: Sequence[float] = (-math.pi / 2, 0.0, math.pi / 2),
    tau: float | None = None, resolution: int = 201, title: str | None = None,
    extent: float | None = None,
):
    """Dubins3D px-py slices at three headings: learned / recovered BRT and the true boundary
    (``extent``: show ``[-extent, extent]^2`` instead of the whole domain)."""
    system = system or (learned or truth).system
    if system.state_dim != 3:
        raise ValueError(f"plot_dubins3d_slices needs the 3-D Dubins car, got {system.name}")

    def target(ax):
        ax.add_patch(_circle((0.0, 0.0), system.radius))

    lim = None if extent is None else (-float(extent), float(extent))

    return plot_brt_slices(system, 0, 1, 2, headings, learned=learned, delta=delta, truth=truth,
                           tau=tau, resolution=resolution, slice_label="theta", title=title,
                           decorate=target, xlim=lim, ylim=lim)


def _circle(center, r):
    from matplotlib.patches import Circle

    return Circle(center, r, fill=False, ls=":", ec="0.3", lw=1.0)


#: car 2 and car 3 fixed for the 9-D slices (positions and headings), car 1's position varies
MULTIVEHICLE_BASE = (0.0, 0.0, -0.4, 0.0, 0.4, 0.0, 0.0, math.pi / 4, 3 * math.pi / 4)


def plot_multivehicle_slices(
    learned: ValueFunction, delta: float | None = None, truth: ValueFunction | None = None,
    thetas: Sequence[float] = (-math.pi / 2, 0.0, math.pi / 2),
    base_state: Sequence[float] = MULTIVEHICLE_BASE, tau: float | None = None,
    resolution: int = 161, title: str | None = None,
    xlim: tuple[float, float] | None = None, ylim: tuple[float, float] | None = None,
):
    """9-D slices: car 1's (x1, y1) at three headings theta1, cars 2 and 3 fixed at
    ``base_state`` (drawn as dotted collision circles)."""
    system = learned.system
    r = getattr(system, "collision_radius", 0.25)

    def cars(ax):
        for i in (1, 2):
            ax.add_patch(_circle((base_state[2 * i], base_state[2 * i + 1]), r))

    return plot_brt_slices(system, 0, 1, 6, thetas, base_state=base_state, learned=learned,
                           delta=delta, truth=truth, tau=tau, resolution=resolution,
                           slice_label="theta1", title=title, decorate=cars, xlim=xlim,
                           ylim=ylim)


def min_distances(vf: ValueFunction, x0: torch.Tensor, dt: float = 0.01, method: str = "rk4"):
    """Minimum pairwise distance along each trajectory of the value-induced policy: ``[B]``
    (``J + collision_radius``, since ``l`` is the minimum distance less the radius)."""
    _, J = policy_rollout(vf, x0, dt=dt, method=method, record=False)
    return J + float(vf.system.collision_radius)


def plot_min_distance_histogram(
    learned: ValueFunction | None = None, delta: float | None = None, n: int = 2000, seed: int = 0,
    dt: float = 0.01, distances: dict[str, np.ndarray] | None = None, bins: int = 60,
    collision_radius: float | None = None, title: str | None = None,
):
    """Histogram of the minimum pairwise distance along trajectories started in the learned safe
    set ``{V > 0}`` and in the recovered safe set ``{V > delta}``, collision distance dashed.

    Either give ``learned`` (and ``delta``) to sample ``n`` states per set (seeded) and roll out
    the value-induced policy, or precomputed ``distances`` {label: array}.
    """
    import matplotlib.pyplot as plt

    if distances is None:
        if learned is None:
            raise ValueError("give a learned value function or precomputed distances")
        distances = {"learned safe set": min_distances(
            learned, sample_in_set(learned, n, seed=seed), dt).numpy()}
        if delta is not None:
            distances[f"recovered safe set (delta={delta:.3g})"] = min_distances(
                learned, sample_in_set(learned, n, seed=seed + 1, level=delta), dt).numpy()
    if collision_radius is None:
        collision_radius = float(getattr(getattr(learned, "system", None), "collision_radius", 0.25))
    fig, ax = plt.subplots(figsize=(6.0, 4.0), constrained_layout=True)
    colors = [LEARNED_COLOR, RECOVERED_COLOR, "0.4", "crimson"]
    all_d = np.concatenate([np.asarray(d) for d in distances.values()])
    edges = np.linspace(min(all_d.min(), collision_radius) - 0.02, all_d.max() + 0.02, bins)
    for (label, d), c in zip(distances.items(), colors):
        d = np.asarray(d)
        frac = float((d <= collision_radius).mean())
        ax.hist(d, bins=edges, alpha=0.6, color=c,
                label=f"{label}: {frac:.2%} collide (n={d.size})")
    ax.axvline(collision_radius, color="black", ls=":", lw=1.5,
               label=f"collision distance {collision_radius:g}")
    ax.set_xlabel("minimum pairwise distance along the trajectory")
    ax.set_ylabel("trajectories")
    ax.legend(fontsize=8)
    ax.set_title(title or "Multi-vehicle collision avoidance")
    return fig


#: the rocket slices: theta = 0, vx = 0, omega = 0; px-py varies, vy per panel
ROCKET_BASE = (0.0, 80.0, 0.0, 0.0, 0.0, 0.0)


def plot_rocket_slices(
    learned: ValueFunction, delta: float | None = None, truth: ValueFunction | None = None,
    vys: Sequence[float] = (-100.0, 0.0, 100.0), base_state: Sequence[float] = ROCKET_BASE,
    n_trajectories: int = 5, seed: int = 0, dt: float = 0.01,
    trajectories: Sequence[np.ndarray | None] | None = None, tau: float | None = None,
    resolution: int = 161, title: str | None = None,
    xlim: tuple[float, float] | None = None, ylim: tuple[float, float] | None = None,
):
    """Rocket landing px-py slices at three vertical speeds, the landing zone green, and
    trajectories of the value-induced policy from states of the recovered reach set in each slice
    (``n_trajectories`` per panel, seeded; starts outside the zone preferred; each path drawn up to
    its landing), or precomputed ``trajectories`` ([S, K, 2] each)."""
    from matplotlib.patches import Rectangle

    system = learned.system
    level = 0.0 if delta is None else float(delta)
    if trajectories is None and n_trajectories > 0:
        trajectories = []
        for i, vy in enumerate(vys):
            base = list(base_state)
            base[4] = float(vy)
            _, _, states = slice_grid(system, 0, 1, base, 81, xlim=xlim, ylim=ylim)
            with torch.no_grad():
                v = learned.value(states, system.horizon)
            inside = states[v < level]
            outside_goal = inside[system.target(inside) > 0]
            if outside_goal.shape[0] > 0:  # prefer starts that still have to fly to the zone
                inside = outside_goal
            if inside.shape[0] == 0:
                trajectories.append(None)
                continue
            g = torch.Generator().manual_seed(seed + i)
            pick = inside[torch.randperm(inside.shape[0], generator=g)[:n_trajectories]]
            traj, _ = policy_rollout(learned, pick, dt=dt)
            trajectories.append(_until_target(system, traj)[:, :, :2].numpy())

    def zone(ax):
        w, h = system.zone_half_width, system.zone_height
        ax.add_patch(Rectangle((-w, system.domain_low[1]), 2 * w, h - system.domain_low[1],
                               color=TARGET_COLOR, alpha=0.5))

    return plot_brt_slices(system, 0, 1, 4, vys, base_state=base_state, learned=learned,
                           delta=delta, truth=truth, tau=tau, resolution=resolution,
                           slice_label="vy", title=title, trajectories=trajectories,
                           decorate=zone, xlim=xlim, ylim=ylim)


def _until_target(system, traj: torch.Tensor) -> torch.Tensor:
    """``[S, K, n]`` trajectories with every state after the first entry into the target
    (``l <= 0``) replaced by that entry state, so a drawn path ends where it lands."""
    S, K, n = traj.shape
    l = system.target(traj.reshape(S * K, n)).reshape(S, K)
    hit = l <= 0
    first = torch.where(hit.any(0), hit.float().argmax(0), torch.full((K,), S - 1))
    idx = torch.minimum(torch.arange(S).unsqueeze(1), first.unsqueeze(0))  # [S, K]
    return traj.gather(0, idx.unsqueeze(-1).expand(S, K, n))


def save_figure(fig, path: str | os.PathLike, dpi: int = 130) -> Path:
    """Write ``fig`` as PNG to ``path`` atomically (temp file, then rename); closes the figure."""
    import matplotlib.pyplot as plt

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".png")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=dpi, format="png")
        os.chmod(tmp, 0o644)
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    finally:
        plt.close(fig)
    return p
