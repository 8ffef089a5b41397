"""The system registry: ``make_system(name, **params)``."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

from hj_envs.system import ControlAffineSystem
from hj_envs.systems.air3d import Air3D
from hj_envs.systems.cartpole import CartPole
from hj_envs.systems.dubins3d import Dubins3D
from hj_envs.systems.dubins3d_layout import Dubins3DLayout
from hj_envs.systems.multi_vehicle import MultiVehicleCollision
from hj_envs.systems.quadrotor2d import PlanarQuadrotor
from hj_envs.systems.rocket import RocketLanding
from hj_envs.systems.single_integrator import SingleIntegrator, analytic_value_function

__all__ = [
    "Air3D", "CartPole", "DUBINS3D_WIND", "Dubins3D", "Dubins3DLayout", "MultiVehicleCollision",
    "PlanarQuadrotor", "QUADROTOR2D_WIND", "RocketLanding",
    "SYSTEMS", "SingleIntegrator", "analytic_value_function", "make_system", "register_system",
    "system_from_spec",
]

#: the windy car's default wind bound (per axis, m/s against the car's 0.6): a sixth of its speed
DUBINS3D_WIND = 0.1
#: the windy quadrotor's default gust bound (m/s^2 per axis): 0.3, under a third of the 0.98 m/s^2 of
#: vertical authority that thrusts within 10% of hover leave
QUADROTOR2D_WIND = 0.3

#: registry name -> factory taking the system's keyword parameters
SYSTEMS: dict[str, Callable[..., ControlAffineSystem]] = {
    "dubins3d-avoid": partial(Dubins3D, mode="avoid"),
    "dubins3d-reach": partial(Dubins3D, mode="reach"),
    "dubins3d-avoid-wind": partial(Dubins3D, mode="avoid", wind=DUBINS3D_WIND),
    "dubins3d-layout": Dubins3DLayout,
    "air3d": Air3D,
    "cartpole": CartPole,
    "multi-vehicle-collision": MultiVehicleCollision,
    "quadrotor2d": PlanarQuadrotor,
    "quadrotor2d-wind": partial(PlanarQuadrotor, wind=QUADROTOR2D_WIND),
    "rocket-landing": RocketLanding,
    "single-integrator": SingleIntegrator,
}


def register_system(name: str, factory: Callable[..., ControlAffineSystem]) -> None:
    """Add a system to the registry (e.g. a user's own), so ``make_system(name)`` builds it."""
    if name in SYSTEMS:
        raise ValueError(f"system {name!r} is already registered")
    SYSTEMS[name] = factory


def make_system(name: str, **params) -> ControlAffineSystem:
    """Build a registered system with the paper's parameters, overridden by ``params``."""
    try:
        factory = SYSTEMS[name]
    except KeyError:
        raise ValueError(f"unknown system {name!r}; known: {sorted(SYSTEMS)}") from None
    try:
        return factory(**params)
    except TypeError as e:
        raise ValueError(f"bad parameters for system {name!r}: {e}") from None


def _from_stored(factory: Callable[..., ControlAffineSystem], params: dict
                 ) -> ControlAffineSystem:
    """``factory(**params)`` for parameters read back from a file: keys the factory's
    ``LEGACY_PARAMS`` names and ``params`` lacks take their values from before they existed."""
    legacy = getattr(factory, "LEGACY_PARAMS", None) or {}
    return factory(**{**{k: v for k, v in legacy.items() if k not in params}, **params})


def registry_name(system: ControlAffineSystem) -> str | None:
    """The registry name that rebuilds ``system`` with its params, or None. Where several do
    (a ``partial`` factory's keywords are overridden by the params), the one whose own keywords
    agree with the most params wins: ``"dubins3d-reach"`` for a reach car, not
    ``"dubins3d-avoid"`` with ``mode="reach"``."""
    params = system.params()
    best, best_score = None, -1
    for key, factory in SYSTEMS.items():
        try:
            candidate = _from_stored(factory, params)
        except (TypeError, ValueError):
            continue
        if not candidate.same_as(system):
            continue
        own = getattr(factory, "keywords", None) or {}
        if any(k in params and params[k] != v for k, v in own.items()):
            continue  # the params override this factory's own choice
        score = sum(1 for k, v in own.items() if params.get(k) == v)
        if score > best_score:
            best, best_score = key, score
    return best


def system_from_spec(spec: dict) -> ControlAffineSystem:
    """Rebuild a system from :meth:`ControlAffineSystem.spec` output (as stored in files)."""
    params = dict(spec.get("params", {}))
    name, mode = spec["name"], spec.get("mode")
    if name.endswith("/slice") and "base" in params:  # hj_envs.slices.ParameterSlice
        from hj_envs.slices import ParameterSlice

        return ParameterSlice(system_from_spec(params["base"]), params.get("fixed", {}))
    for factory in SYSTEMS.values():
        try:
            candidate = _from_stored(factory, params)
        except (TypeError, ValueError):
            continue
        if candidate.name == name and (mode is None or candidate.mode == mode):
            return candidate
    raise ValueError(f"no registered system matches name={name!r} mode={mode!r}")
