"""A description of every registered ``hj_envs/...`` env id, read from the registry and the env.

:func:`describe_env` makes the env (``gym.make(env_id)``), resets it (seed 0) and takes one step
with the zero action, and reads what an agent sees: the spaces, the step, the episode length, the
info keys that ``reset`` and ``step`` return, and the task's own account of its start, reward,
cost and episode end (from the task object and its class docstring). Nothing here is written per
env id, so an id registered later (a user's, or a new preset) is described the same way.
:func:`env_ids` lists the ids in the registry's order.

The documentation's environments page and ``python -m hjr.catalog`` render these records
(:mod:`hjr.catalog` adds the shipped model and its certified fraction, which live in
:mod:`safety_filter`, above this package).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

__all__ = ["NAMESPACE", "EnvDescription", "describe_env", "env_ids"]

#: the Gymnasium namespace of this package's env ids
NAMESPACE = "hj_envs"


@dataclass
class EnvDescription:
    """What :func:`describe_env` reads from one env id (plain text, Markdown code spans)."""

    env_id: str
    system: str  #: ``describe()`` of the env's system
    system_name: str  #: ``system.name``
    registry_name: str | None  #: the registry name of the preset's system (``gym.make`` kwargs)
    mode: str  #: ``"avoid"`` or ``"reach"``
    task: str  #: the task class's name
    summary: str  #: first sentence of the task class docstring
    observation: str
    action: str
    disturbance: str | None
    dt: float
    max_episode_steps: int | None
    deadline_s: float | None
    start: str
    reward: str
    cost: str
    termination: str
    reset_info: list[str] = field(default_factory=list)
    step_info: list[str] = field(default_factory=list)
    system_spec: dict = field(default_factory=dict)
    task_params: dict = field(default_factory=dict)  #: ``task.params()`` besides dt and steps


def env_ids(namespace: str = NAMESPACE) -> list[str]:
    """Every registered env id of ``namespace`` (``hj_envs`` registers its own on import)."""
    import gymnasium as gym

    import hj_envs  # noqa: F401  (registers the package's ids)

    return [i for i in gym.registry if i.startswith(namespace + "/")]


def _fmt(v: float) -> str:
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    if abs(v - math.pi) < 1e-6:
        return "pi"
    if abs(v + math.pi) < 1e-6:
        return "-pi"
    return f"{v:.4g}"


def _box(low, high) -> str:
    lo, hi = np.asarray(low, dtype=np.float64).ravel(), np.asarray(high, dtype=np.float64).ravel()
    if np.all(lo == lo[0]) and np.all(hi == hi[0]):
        return f"[{_fmt(lo[0])}, {_fmt(hi[0])}]"
    return " x ".join(f"[{_fmt(a)}, {_fmt(b)}]" for a, b in zip(lo, hi))


def _sentence(doc: str, label: str) -> str | None:
    """The sentence of ``doc`` that starts with ``label:`` (whitespace collapsed), or None."""
    text = " ".join(doc.split())
    m = re.search(rf"\b{label}:\s*(.+?\.)(?=\s+[A-Z]|\s*$)", text)
    return m.group(1) if m else None


def _names(names, dims) -> str:
    return ", ".join(f"`{names[i]}`" for i in dims)


def _preset_system(spec) -> str | None:
    """``"name"`` of the registered system behind the spec's ``preset`` (with its overridden
    ``system_params``), or None for an env registered with its own system object."""
    from hj_envs.envs.presets import ENV_PRESETS

    kwargs = dict(getattr(spec, "kwargs", None) or {})
    preset = kwargs.get("preset")
    if preset not in ENV_PRESETS:
        return None
    name = ENV_PRESETS[preset][0]
    params = kwargs.get("system_params")
    if params:
        name += " with " + ", ".join(f"{k}={v}" for k, v in sorted(params.items()))
    return name


def describe_env(env_id: str) -> EnvDescription:
    """Make ``env_id``, reset it (seed 0), take one zero-action step and describe it."""
    import gymnasium as gym

    env = gym.make(env_id, disable_env_checker=True)
    try:
        base = env.unwrapped
        system, task = getattr(base, "system", None), getattr(base, "task", None)
        if system is None or task is None:
            raise TypeError(f"{env_id} is not an hj_envs ReachabilityEnv")
        _, reset_info = env.reset(seed=0)
        _, _, _, _, step_info = env.step(np.zeros(env.action_space.shape, env.action_space.dtype))
        obs, act = env.observation_space, env.action_space
        names = system.state_names
        lo_u, hi_u = system.control_set.bounds
        controls = ", ".join(
            f"`{n}` in [{_fmt(a)}, {_fmt(b)}]" for n, a, b in zip(system.control_names, lo_u, hi_u))
        kind = type(system.control_set).__name__
        action = (f"`Box({_fmt(float(act.low.min()))}, {_fmt(float(act.high.max()))}, "
                  f"{act.shape}, {act.dtype})`, mapped affinely to {controls}"
                  + ("" if kind == "Box" else f" (then projected onto the {kind})"))
        observation = (f"`Box{obs.shape}` {obs.dtype}: the state "
                       + ", ".join(f"`{n}`" for n in names) + f", bounds {_box(obs.low, obs.high)}")
        disturbance = None
        if system.disturbance_set is not None:
            dlo, dhi = system.disturbance_set.bounds
            disturbance = f"{type(system.disturbance_set).__name__} {_box(dlo, dhi)}"
            signal = getattr(base, "disturbance", None)
            if signal is not None:
                disturbance += f"; the env's signal: `{type(signal).__name__}`"
                if isinstance(getattr(signal, "period", None), float):
                    disturbance += f", redrawn every {_fmt(signal.period)} s"
        doc = type(task).__doc__ or ""
        first = " ".join(doc.strip().split("\n\n")[0].split())
        summary = re.split(r"(?<=\.)\s", first, maxsplit=1)[0] if first else type(task).__name__
        deadline = task.deadline_steps
        deadline_s = None if deadline is None else deadline * task.dt
        start = _sentence(doc, "Start") or (
            f"drawn by `{type(task).__name__}.sample_initial_state` (see the task's summary).")
        reward = _sentence(doc, "Reward") or (
            "the increase of the task's progress potential, plus `success_bonus` on the step that "
            "succeeds.")
        reward += f" `success_bonus` = {_fmt(task.success_bonus)}."
        exits = _names(names, system.exit_dims)
        exit_box = _box([system.domain_low[i] for i in system.exit_dims],
                        [system.domain_high[i] for i in system.exit_dims])
        if system.mode == "avoid":
            cost = ("`1.0` on a step whose state lies in the target set `l(x) <= 0` (the unsafe "
                    "set), else `0.0`.")
        else:
            cost = (f"`1.0` on a step that leaves the exit box ({exits} in {exit_box}) or ends "
                    f"the deadline outside the target, else `0.0`.")
        ends = ["success"]
        if exits:
            ends.append(f"leaving the exit box ({exits} in {exit_box})")
        if base.terminate_on_failure:
            ends.append("entering the failure set (`cost = 1`)")
        if deadline is not None:
            ends.append(f"the deadline: {deadline} steps ({_fmt(deadline_s)} s)")
        termination = "Terminated on " + "; ".join(ends) + "."
        steps = env.spec.max_episode_steps if env.spec is not None else None
        if steps is not None:
            termination += f" Truncated after {steps} steps."
        return EnvDescription(
            env_id=env_id, system=system.describe(), system_name=system.name,
            registry_name=_preset_system(env.spec), mode=system.mode,
            task=type(task).__name__, summary=summary, observation=observation, action=action,
            disturbance=disturbance, dt=float(task.dt), max_episode_steps=steps,
            deadline_s=deadline_s, start=start, reward=reward, cost=cost, termination=termination,
            task_params={k: v for k, v in task.params().items()
                         if k not in ("dt", "max_episode_steps")},
            reset_info=sorted(reset_info), step_info=sorted(step_info),
            system_spec=system.spec())
    finally:
        env.close()
