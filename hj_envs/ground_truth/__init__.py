"""Ground-truth value functions on a grid (hj_reachability), for systems of state dim <= 4.

    from hj_envs.ground_truth import solve, load_ground_truth
    vf = solve(make_system("dubins3d-avoid"), grid_points=101, times=21)   # GridValueFunction
    vf.save("dubins3d-avoid-gt.npz"); vf = load_ground_truth("dubins3d-avoid-gt.npz")

:func:`solve` needs the ``ground-truth`` extra (``pip install 'hj-envs[ground-truth]'``); jax and
hj_reachability are imported only when it is called. Loading saved solutions and evaluating them
(:class:`GridValueFunction`) needs only NumPy and torch.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

from hj_envs.ground_truth.grid_value import SCHEMA_VERSION, GridValueFunction, load_ground_truth
from hj_envs.system import ControlAffineSystem

__all__ = ["SCHEMA_VERSION", "GridValueFunction", "GroundTruthUnavailableError",
           "load_ground_truth", "solve"]

INSTALL_HINT = "pip install 'hj-envs[ground-truth]'"


class GroundTruthUnavailableError(ImportError):
    """The grid solver's optional dependencies (hj_reachability, jax) are not installed."""


def _solver_module():
    try:
        from hj_envs.ground_truth import solver
    except ImportError as e:  # jax or hj_reachability (or one of theirs) missing
        raise GroundTruthUnavailableError(
            f"ground truth needs hj_reachability and jax ({e}); install them with: {INSTALL_HINT}"
        ) from e
    return solver


def solve(
    system: ControlAffineSystem,
    grid_points: int | Sequence[int] = 101,
    horizon: float | None = None,
    times: int = 21,
    accuracy: str = "very_high",
    progress_bar: bool = False,
) -> GridValueFunction:
    """Solve the system's backward reachable tube on a grid with hj_reachability.

    Args:
        system: any :class:`ControlAffineSystem` with ``state_dim <= 4`` (its own dynamics, input
            sets, target, mode and periodic dims are used; nothing is redefined).
        grid_points: points per dimension (an int, or one per dimension).
        horizon: largest time-to-go ``T`` (default ``system.horizon``).
        times: number of stored tau slices, evenly spaced in ``[0, T]`` (>= 2).
        accuracy: hj_reachability accuracy ("low", "medium", "high", "very_high").
        progress_bar: show hj_reachability's progress bar.

    Returns:
        A :class:`GridValueFunction` with ``V(x, tau)`` for ``tau`` in ``[0, T]``, ``V(x, 0) = l(x)``
        and the BRT ``{V(x, T) <= 0}`` (tube semantics for avoid and reach).

    Raises:
        GroundTruthUnavailableError: hj_reachability / jax are not installed.
        ValueError: bad dimension, grid, horizon or times.
    """
    if not isinstance(system, ControlAffineSystem):
        raise TypeError(f"system must be a ControlAffineSystem, got {type(system).__name__}")
    if system.state_dim > 4:
        raise ValueError(f"grid ground truth supports state_dim <= 4; {system.name} has "
                         f"{system.state_dim} (a grid of that size does not fit in memory)")
    T = float(system.horizon if horizon is None else horizon)
    if not T > 0:
        raise ValueError(f"horizon must be > 0, got {T}")
    if int(times) < 2:
        raise ValueError(f"times must be >= 2 (tau = 0 and tau = T), got {times}")
    solver = _solver_module()
    shape = solver.grid_shape(system, grid_points)
    t0 = time.perf_counter()
    _, taus, values = solver.solve_arrays(system, shape, T, int(times), accuracy, progress_bar)
    elapsed = time.perf_counter() - t0
    meta = {"solver": "hj_reachability", "solver_versions": solver.versions(),
            "accuracy": accuracy, "value_semantics": "backward reachable tube (min over time of l)",
            "solve_seconds": round(elapsed, 3)}
    return GridValueFunction(system, values, taus, metadata=meta)
