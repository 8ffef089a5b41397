"""Gymnasium envs for reachability systems."""

from hj_envs.envs.classic_tasks import CartPoleTrackTask, Quadrotor2DGoalTask
from hj_envs.envs.core import ReachabilityEnv
from hj_envs.envs.presets import ENV_DEFAULTS, ENV_PRESETS, build_preset
from hj_envs.envs.tasks import (
    Air3DEvadeTask,
    Dubins3DGoalTask,
    Dubins3DLayoutGoalTask,
    MultiVehicleSwapTask,
    TargetReachTask,
    Task,
)
from hj_envs.envs.vector import ReachabilityVectorEnv

__all__ = [
    "ENV_PRESETS", "Air3DEvadeTask", "CartPoleTrackTask", "Dubins3DGoalTask",
    "Dubins3DLayoutGoalTask", "MultiVehicleSwapTask", "Quadrotor2DGoalTask",
    "ReachabilityEnv", "ReachabilityVectorEnv", "Task", "TargetReachTask", "build_preset",
    "register_envs",
]


def register_envs() -> None:
    """Register every preset as ``hj_envs/<Name>-v0`` (idempotent)."""
    import gymnasium as gym

    for preset, (_, task_builder, env_id) in ENV_PRESETS.items():
        if env_id in gym.registry:
            continue
        from hj_envs.systems import make_system

        system_name = ENV_PRESETS[preset][0]
        steps = task_builder(make_system(system_name)).max_episode_steps
        gym.register(
            id=env_id,
            entry_point="hj_envs.envs.core:ReachabilityEnv",
            vector_entry_point="hj_envs.envs.vector:ReachabilityVectorEnv",
            max_episode_steps=steps,
            kwargs={"preset": preset, **ENV_DEFAULTS.get(preset, {})},
        )
