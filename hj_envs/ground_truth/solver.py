"""The hj_reachability adapter: any :class:`ControlAffineSystem` of state dimension <= 4 on a grid.

This module imports jax and hj_reachability at import time; :mod:`hj_envs.ground_truth` imports it
only when ground truth is asked for, so the rest of the package works without the extra.

Conventions (ours vs. hj_reachability's)
----------------------------------------
hj_reachability solves ``dV/dt + H(x, grad V) = 0`` backward in time, from ``t = 0`` to ``t = -T``.
Our value function is indexed by time-to-go ``tau = -t`` in ``[0, T]`` with ``V(x, 0) = l(x)``, so
the slice it returns at ``t = -tau`` is our ``V(x, tau)``. A backward reachable *tube* (reaching the
target at any time within the horizon counts, for avoid and reach alike) is obtained with the
Hamiltonian postprocessor ``min(H, 0)`` (``hj.solver.backwards_reachable_tube``): in tau this is
``dV/dtau = min(H, 0)``, i.e. ``V`` never increases with tau and ``V(x, tau) = min over the
trajectory of l``, the same semantics as ``min(V, l)`` in DeepReach's variational inequality.

The dynamics are not written twice: the adapter calls the system's own column methods
(``drift``, ``control_matrix``, ``disturbance_matrix``, ``target_columns``) with a JAX math
namespace, and maps our input sets to hj_reachability's (Box -> Box, Ball -> Ball). The control
maximises in avoid mode and minimises in reach mode; a disturbance does the opposite.
"""

from __future__ import annotations

from collections.abc import Sequence

import hj_reachability as hj
import jax
import jax.numpy as jnp
import numpy as np

from hj_envs.sets import Ball, Box, InputSet
from hj_envs.system import ControlAffineSystem

__all__ = ["JaxOps", "SystemDynamics", "make_grid", "solve_arrays", "to_hj_set"]

ACCURACIES = ("low", "medium", "high", "very_high")
MAX_STATE_DIM = 4


class JaxOps:
    """Math on jax arrays (the ``ops`` namespace of :mod:`hj_envs.ops`, for JAX)."""

    sin = staticmethod(jnp.sin)
    cos = staticmethod(jnp.cos)
    sqrt = staticmethod(jnp.sqrt)
    exp = staticmethod(jnp.exp)
    abs = staticmethod(jnp.abs)
    minimum = staticmethod(jnp.minimum)
    maximum = staticmethod(jnp.maximum)
    where = staticmethod(jnp.where)
    hypot = staticmethod(jnp.hypot)


def to_hj_set(s: InputSet) -> hj.sets.BoundedSet:
    """Our :class:`Box` / :class:`Ball` as the hj_reachability set with the same extreme points."""
    if isinstance(s, Box):
        return hj.sets.Box(jnp.array(s.low), jnp.array(s.high))
    if isinstance(s, Ball):
        return hj.sets.Ball(jnp.array(s.center), jnp.array(s.radius))
    raise TypeError(f"no hj_reachability counterpart for input set {type(s).__name__}")


def _vector(cols: Sequence, like: jnp.ndarray) -> jnp.ndarray:
    """Stack n columns (jax scalars or Python constants) into an ``[n]`` vector."""
    return jnp.stack([jnp.asarray(c, dtype=like.dtype) * jnp.ones((), like.dtype) for c in cols])


def _matrix(rows: Sequence[Sequence], like: jnp.ndarray) -> jnp.ndarray:
    """An ``n x k`` nested list of entries as a ``[n, k]`` matrix."""
    return jnp.stack([_vector(r, like) for r in rows])


class SystemDynamics(hj.ControlAndDisturbanceAffineDynamics):
    """hj_reachability dynamics that delegate to a :class:`ControlAffineSystem`'s column methods.

    ``state`` is one state vector ``[n]`` (hj_reachability vmaps over the grid); its components are
    handed to the system as columns.
    """

    def __init__(self, system: ControlAffineSystem):
        self.system = system
        control_mode = "max" if system.mode == "avoid" else "min"
        disturbance_mode = "min" if control_mode == "max" else "max"
        if system.disturbance_set is None:
            # a one-dimensional zero disturbance with a zero Jacobian column: no effect at all
            disturbance_space = hj.sets.Box(jnp.zeros(1), jnp.zeros(1))
        else:
            disturbance_space = to_hj_set(system.disturbance_set)
        super().__init__(control_mode, disturbance_mode, to_hj_set(system.control_set),
                         disturbance_space)

    def open_loop_dynamics(self, state, time):
        return _vector(self.system.drift(list(state), JaxOps), state)

    def control_jacobian(self, state, time):
        return _matrix(self.system.control_matrix(list(state), JaxOps), state)

    def disturbance_jacobian(self, state, time):
        E = None if self.system.disturbance_set is None else \
            self.system.disturbance_matrix(list(state), JaxOps)
        if E is None:
            return jnp.zeros((self.system.state_dim, 1), state.dtype)
        return _matrix(E, state)

    # hj_reachability hashes dynamics (a static jit argument): identity is the system object
    def __hash__(self) -> int:
        return id(self)

    def __eq__(self, other) -> bool:
        return self is other


def grid_shape(system: ControlAffineSystem, grid_points: int | Sequence[int]) -> tuple[int, ...]:
    """Per-dimension point counts from an int or a list (validated)."""
    n = system.state_dim
    if isinstance(grid_points, (int, np.integer)):
        shape = (int(grid_points),) * n
    else:
        shape = tuple(int(g) for g in grid_points)
    if len(shape) != n:
        raise ValueError(f"grid_points needs {n} entries for {system.name}, got {len(shape)}")
    if any(g < 3 for g in shape):
        raise ValueError(f"grid_points must be >= 3 per dimension, got {shape}")
    return shape


def make_grid(system: ControlAffineSystem, shape: Sequence[int]) -> hj.Grid:
    """The hj_reachability grid over the system's domain; periodic dims from the system."""
    domain = hj.sets.Box(np.array(system.domain_low), np.array(system.domain_high))
    return hj.Grid.from_lattice_parameters_and_boundary_conditions(
        domain, tuple(shape), periodic_dims=tuple(system.periodic_dims))


def solve_arrays(
    system: ControlAffineSystem,
    shape: Sequence[int],
    horizon: float,
    times: int,
    accuracy: str,
    progress_bar: bool = True,
) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Solve the tube HJ-VI; return ``(axes, taus [times], values [times, *shape])`` (NumPy)."""
    if accuracy not in ACCURACIES:
        raise ValueError(f"accuracy must be one of {ACCURACIES}, got {accuracy!r}")
    grid = make_grid(system, shape)
    states = np.asarray(grid.states)
    initial = jnp.asarray(
        system.target_columns([jnp.asarray(states[..., i]) for i in range(system.state_dim)],
                              JaxOps),
        dtype=grid.states.dtype,
    )
    settings = hj.SolverSettings.with_accuracy(
        accuracy, hamiltonian_postprocessor=hj.solver.backwards_reachable_tube)
    taus = np.linspace(0.0, float(horizon), int(times))
    values = hj.solve(settings, SystemDynamics(system), grid, jnp.asarray(-taus),
                      initial, progress_bar=progress_bar)
    values = np.asarray(jax.device_get(values))
    axes = [np.asarray(v, dtype=np.float64) for v in grid.coordinate_vectors]
    return axes, taus, values


def versions() -> dict:
    """Versions of the solver stack, for the metadata."""
    return {"hj_reachability": getattr(hj, "__version__", "unknown"), "jax": jax.__version__}
