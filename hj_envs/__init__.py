"""hj_envs: Hamilton-Jacobi reachability systems as Gymnasium environments.

Importing the package registers the env ids ``hj_envs/Dubins3DAvoid-v0``,
``hj_envs/Dubins3DReach-v0``, ``hj_envs/MultiVehicleCollision-v0`` and ``hj_envs/RocketLanding-v0``.
"""

from hj_envs.cpu import reproducible_matmul

reproducible_matmul()  # before the first matmul: MKL's strict mode (results independent of the
#                        thread count) and no dynamic threads (hj_envs.cpu)

from hj_envs.envs import ENV_PRESETS, ReachabilityEnv, ReachabilityVectorEnv, register_envs
from hj_envs.integrators import euler_step, rk4_step, step, step_tensor
from hj_envs.sets import Ball, Box, InputSet
from hj_envs.system import ControlAffineSystem
from hj_envs.systems import (
    SYSTEMS,
    Dubins3D,
    MultiVehicleCollision,
    RocketLanding,
    make_system,
    register_system,
    system_from_spec,
)
from hj_envs.value import AnalyticValueFunction, ShiftedValueFunction, ValueFunction

__version__ = "0.1.0"

__all__ = [
    "ENV_PRESETS", "SYSTEMS", "AnalyticValueFunction", "Ball", "Box", "ControlAffineSystem",
    "Dubins3D", "InputSet", "MultiVehicleCollision", "ReachabilityEnv", "ReachabilityVectorEnv",
    "RocketLanding", "ShiftedValueFunction", "ValueFunction", "euler_step", "make_system",
    "register_envs", "register_system", "rk4_step", "step", "step_tensor", "system_from_spec",
]

register_envs()
