"""The registered (system, task) pairs behind each env id."""

from __future__ import annotations

import math
from collections.abc import Callable

from hj_envs.envs.classic_tasks import CartPoleTrackTask, Quadrotor2DGoalTask
from hj_envs.envs.tasks import (
    Air3DEvadeTask,
    Dubins3DGoalTask,
    Dubins3DLayoutGoalTask,
    MultiVehicleSwapTask,
    TargetReachTask,
    Task,
)
from hj_envs.system import ControlAffineSystem
from hj_envs.systems import make_system

__all__ = ["ENV_DEFAULTS", "ENV_PRESETS", "build_preset"]


def _dubins_reach_task(system: ControlAffineSystem) -> Task:
    e = 0.75 * system.extent
    return TargetReachTask(system, (-e, -e, -math.pi), (e, e, math.pi), dt=0.02,
                           reward_scale=1.0 / (system.velocity * 0.02))


def _rocket_task(system: ControlAffineSystem) -> Task:
    # start above the pad, falling slowly; a mostly-vertical descent with small lateral offsets
    return TargetReachTask(system, (-60.0, 40.0, -0.3, -10.0, -20.0, -0.5),
                           (60.0, 90.0, 0.3, 10.0, 0.0, 0.5), dt=0.01, reward_scale=0.1)


#: preset name -> (system registry name, task builder, env id)
ENV_PRESETS: dict[str, tuple[str, Callable[[ControlAffineSystem], Task], str]] = {
    "dubins3d-avoid": ("dubins3d-avoid", Dubins3DGoalTask, "hj_envs/Dubins3DAvoid-v0"),
    "dubins3d-avoid-wind": ("dubins3d-avoid-wind", Dubins3DGoalTask,
                            "hj_envs/Dubins3DAvoidWind-v0"),
    "dubins3d-reach": ("dubins3d-reach", _dubins_reach_task, "hj_envs/Dubins3DReach-v0"),
    "multi-vehicle-collision": ("multi-vehicle-collision", MultiVehicleSwapTask,
                                "hj_envs/MultiVehicleCollision-v0"),
    "rocket-landing": ("rocket-landing", _rocket_task, "hj_envs/RocketLanding-v0"),
    "air3d": ("air3d", Air3DEvadeTask, "hj_envs/Air3D-v0"),
    "cartpole": ("cartpole", CartPoleTrackTask, "hj_envs/CartPoleSafe-v0"),
    "dubins3d-layout": ("dubins3d-layout", Dubins3DLayoutGoalTask,
                        "hj_envs/Dubins3DAvoidRandomLayout-v0"),
    "quadrotor2d": ("quadrotor2d", Quadrotor2DGoalTask, "hj_envs/Quadrotor2DAvoid-v0"),
    "quadrotor2d-wind": ("quadrotor2d-wind", Quadrotor2DGoalTask,
                         "hj_envs/Quadrotor2DAvoidWind-v0"),
}


#: env keyword defaults of a preset's registered id (``gym.make`` arguments override them)
ENV_DEFAULTS: dict[str, dict] = {
    # the windy car blows a random wind unless told otherwise (disturbance="none" is the calm car
    # with the windy car's model; "adversarial" the shipped model's best response)
    "dubins3d-avoid-wind": {"disturbance": "random"},
    # the windy quadrotor likewise: a random gust within the certified bound (0.3 m/s^2 per axis)
    "quadrotor2d-wind": {"disturbance": "random"},
    # the pursuer chases (pure pursuit) unless told otherwise ("random", "adversarial", ...)
    "air3d": {"disturbance": "pursuit"},
}


def build_preset(preset: str, system_params: dict | None = None) -> tuple[ControlAffineSystem, Task]:
    try:
        system_name, task_builder, _ = ENV_PRESETS[preset]
    except KeyError:
        raise ValueError(f"unknown env preset {preset!r}; known: {sorted(ENV_PRESETS)}") from None
    system = make_system(system_name, **(system_params or {}))
    return system, task_builder(system)
