"""The safety filter on a native batched vector env: :class:`VectorSafetyFilterWrapper`.

Every sub-env follows :class:`~safety_filter.integrations.wrapper.SafetyFilterWrapper`'s rule (the core,
:class:`~safety_filter.filtering.core.SafetyFilter`, runs all rows in one batch). The vector env resets an
ended episode on the *next* step (``AutoresetMode.NEXT_STEP``) and ignores that step's action; on
such a step the row's plan is dropped and the filter reports it inactive (its ``applied_action`` is
the agent's action, which is what the env received and ignored; ``lookahead_value`` is NaN).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from hj_envs.value import ValueFunction
from safety_filter.filtering.core import MARGIN_SAMPLES, PLAN_PACE, SafetyFilter
from safety_filter.filtering.info import FilterInfo

__all__ = ["VectorSafetyFilterWrapper", "run_first_episodes", "vector_pursuit_policy"]

INFO_KEYS = ("filter_active", "filter_fallback", "agent_action", "applied_action",
             "lookahead_value", "backup_tau", "filter_restarted", "filter_expired",
             "filter_rescued", "filter_plan_unsafe")


def _check_vector_env(env: Any) -> Any:
    if not isinstance(env, gym.vector.VectorEnv):
        raise TypeError(f"VectorSafetyFilterWrapper needs a gymnasium VectorEnv, got "
                        f"{type(env).__name__}")
    base = env.unwrapped
    from hj_envs.envs.vector import ReachabilityVectorEnv  # noqa: PLC0415

    if isinstance(base, ReachabilityVectorEnv):
        return base
    subs = getattr(base, "envs", None)
    if subs is not None:
        kinds = sorted({type(e.unwrapped).__name__ for e in subs})
        if all(hasattr(e.unwrapped, "system") and hasattr(e.unwrapped, "task") for e in subs):
            raise TypeError(
                f"{type(base).__name__} of hj_envs envs is not supported: build the native batched "
                "env with gym.make_vec(id, num_envs=N, vectorization_mode='vector_entry_point')")
        raise TypeError(f"VectorSafetyFilterWrapper needs hj_envs envs; the sub-envs of this "
                        f"{type(base).__name__} are {', '.join(kinds)}")
    raise TypeError(f"VectorSafetyFilterWrapper needs an hj_envs ReachabilityVectorEnv "
                    f"underneath, got {type(base).__name__}")


class VectorSafetyFilterWrapper(gym.vector.VectorWrapper):
    """Filter a :class:`hj_envs.ReachabilityVectorEnv`'s actions through a verified value function.

    Args:
        env: ``gym.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point")`` (any
            vector wrappers above it are fine as long as ``env.unwrapped`` is that env).
        value_function, certificate, band: as for
            :class:`~safety_filter.integrations.wrapper.SafetyFilterWrapper`; a certificate of another model
            is refused.
        margin, mode, gamma, hold, anticipate, plan_check, margin_samples, margin_seed, trust:
            see :class:`~safety_filter.filtering.core.SafetyFilter` (the same defaults as the
            single wrapper's and every other entry point's)
            (``margin=None``, the default, derives the margin from the system and the env's
            step; ``self.margin_source`` says where it came from; ``mode="smooth"`` replaces
            the backup by the smallest passing correction where one exists, ``hold`` its agent
            steps, and acts ``anticipate`` steps early; ``mode="barrier"`` projects onto a
            barrier condition, ``gamma`` its rate; ``plan_check=2`` simulates each backup plan
            as it starts and rescues rows whose plan fails).

    ``step(actions [N, m])`` returns the env's step with ``infos`` extended by arrays
    ``filter_active [N]`` (bool: the filter changed the action), ``filter_fallback [N]``
    (bool: the backup control was applied; equal to ``filter_active`` in switch mode),
    ``agent_action [N, m]`` and ``applied_action [N, m]`` (float32;
    ``applied_action`` is exactly what the env received), ``lookahead_value [N]`` and
    ``backup_tau [N]`` (float64, NaN where the single wrapper reports None / on autoreset steps),
    ``filter_restarted [N]`` and ``filter_expired [N]`` (bool: the row's backup plan ran its
    horizon and restarted from a certified state / its state was outside the certified set, no
    guarantee; :mod:`safety_filter.filtering.core`, "plan restart"), ``filter_rescued [N]`` and
    ``filter_plan_unsafe [N]`` (bool, with plan checks: the row's new plan failed its simulation
    and a rescue action was applied / no rescue passed;
    :meth:`~safety_filter.filtering.core.SafetyFilter.check_plans`), each with its ``_``-prefixed mask.
    ``self.filter`` is the core; ``self.plan_elapsed`` the rows' plans (NaN: none);
    ``interventions`` counts filtered row-steps, ``fallbacks`` the row-steps that got the backup
    control, ``restarts`` the backup plans restarted from a certified state after running their
    horizon, ``expired_steps`` the backup row-steps of plans that ran out outside the certified
    set (no guarantee; :mod:`safety_filter.filtering.core`, "plan restart"), ``rescues`` and
    ``unsafe_plans`` the row-steps with ``filter_rescued`` / ``filter_plan_unsafe``.
    """

    def __init__(self, env: gym.vector.VectorEnv, value_function: ValueFunction, certificate: Any,
                 margin: float | None = None, band: Any = None, mode: str = "switch", *,
                 gamma: float | None = None, hold: int | None = None,
                 anticipate: int | None = None, plan_check: int | None = None,
                 plan_pace: int = PLAN_PACE, margin_samples: int = MARGIN_SAMPLES,
                 margin_seed: int = 0, trust: Any = "default", backup: str | None = None):
        base = _check_vector_env(env)
        super().__init__(env)
        self.filter = SafetyFilter.for_env(base, value_function, certificate, margin, mode, band,
                                           gamma=gamma, hold=hold, anticipate=anticipate,
                                           plan_check=plan_check, plan_pace=plan_pace,
                                           margin_samples=margin_samples,
                                           margin_seed=margin_seed, trust=trust, backup=backup)
        self.margin_source = self.filter.margin_source
        self.value_function = value_function
        self.delta, self.certified_delta = self.filter.delta, self.filter.certified_delta
        self.band_delta, self.margin = self.filter.band_delta, self.filter.margin
        self.system, self._base = base.system, base
        self.device = getattr(base, "device", torch.device("cpu"))
        n = self.num_envs
        self.plan_elapsed = torch.full((n,), float("nan"), dtype=torch.float64, device=self.device)
        self._steps = np.zeros(n, dtype=np.int64)
        self._autoreset = np.zeros(n, dtype=bool)
        self._reset_done = False
        self.interventions = 0
        self.fallbacks = 0
        self.restarts = 0
        self.expired_steps = 0
        self.rescues = 0
        self.unsafe_plans = 0
        self.steps = 0

    def _time_left(self) -> np.ndarray:
        """Seconds to each row's deadline, as the single env's ``time_to_go`` (float64 ``[N]``)."""
        task = self._base.task
        if task.deadline_steps is None:
            return np.full(self.num_envs, float(self.system.horizon))
        return np.maximum(task.deadline_steps - self._steps, 0) * task.dt

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        out = self.env.reset(seed=seed, options=options)
        self.plan_elapsed.fill_(float("nan"))
        self._steps[:] = 0
        self._autoreset[:] = False
        self._reset_done = True
        return out

    def step(self, actions):
        if not self._reset_done:
            raise gym.error.ResetNeeded("VectorSafetyFilterWrapper: call reset() before step()")
        n = self.num_envs
        core = self.filter
        agent = core.check_actions(actions, n).cpu()
        resetting = self._autoreset.copy()
        live = np.flatnonzero(~resetting)
        applied = agent.clone()
        active = np.zeros(n, dtype=bool)
        fallback = np.zeros(n, dtype=bool)
        restarted = np.zeros(n, dtype=bool)
        expired = np.zeros(n, dtype=bool)
        rescued = np.zeros(n, dtype=bool)
        unsafe = np.zeros(n, dtype=bool)
        value = np.full(n, np.nan)
        backup_tau = np.full(n, np.nan)
        self.plan_elapsed[torch.as_tensor(np.flatnonzero(resetting), device=self.device)] = (
            float("nan"))
        if live.size:
            idx = torch.as_tensor(live, device=self.device)
            states = torch.as_tensor(self._base.states[live], dtype=torch.float64,
                                     device=self.device)
            time_left = torch.as_tensor(self._time_left()[live], device=self.device)
            out, info = core.filter(states, agent[live].to(self.device), time_left,
                                    self.plan_elapsed[idx], row_ids=idx)
            info: FilterInfo
            applied[live] = out.cpu()
            active[live] = info.active.cpu().numpy()
            fallback[live] = info.fallback.cpu().numpy()
            value[live] = info.lookahead_value.double().cpu().numpy()
            backup_tau[live] = info.backup_tau.cpu().numpy()
            self.plan_elapsed[idx] = info.plan_elapsed
            restarted[live] = info.restarted.cpu().numpy()
            expired[live] = info.expired.cpu().numpy()
            rescued[live] = info.rescued.cpu().numpy()
            unsafe[live] = info.plan_unsafe.cpu().numpy()
        applied_np = applied.numpy()
        obs, reward, terminated, truncated, infos = self.env.step(applied_np)
        self._steps += 1
        self._steps[resetting] = 0
        self._autoreset = np.asarray(terminated) | np.asarray(truncated)
        self.steps += int(live.size)
        self.interventions += int(active.sum())
        self.fallbacks += int(fallback.sum())
        self.restarts += int(restarted.sum())
        self.expired_steps += int(expired.sum())
        self.rescues += int(rescued.sum())
        self.unsafe_plans += int(unsafe.sum())
        infos = dict(infos)
        extra = {"filter_active": active, "filter_fallback": fallback, "agent_action": agent.numpy(),
                 "applied_action": applied_np.copy(), "lookahead_value": value,
                 "backup_tau": backup_tau, "filter_restarted": restarted,
                 "filter_expired": expired, "filter_rescued": rescued,
                 "filter_plan_unsafe": unsafe}
        mask = np.ones(n, dtype=bool)
        for key, val in extra.items():
            infos[key] = val
            infos["_" + key] = mask
        return obs, reward, terminated, truncated, infos


def vector_pursuit_policy(vector_env: gym.vector.VectorEnv, gain: float = 3.0):
    """The demo's greedy agent (:func:`safety_filter.evaluation.demo.pursuit_policy`) on a batch:
    ``obs [N, n] -> actions [N, m]`` (float32), ``a = clip(gain * wrap(atan2(gy - y, gx - x) -
    theta), -1, 1)`` for each Dubins car, computed in float64. On Air3D the evader steers at its
    waypoint (``obs[:, 3:5]``, in the evader's frame) and ignores the pursuer. A task with its own
    greedy agent (``task.tracking_action``: the cart-pole's set-point tracker, the quadrotor's
    PD controller) gives that one. ``ValueError`` where the env has no such agent (another
    system, or a task without one goal per car)."""
    base = vector_env.unwrapped
    tracking = getattr(base.task, "tracking_action", None)
    if tracking is not None:
        return tracking
    if base.system.name == "air3d":
        def evade(obs: np.ndarray) -> np.ndarray:
            o = np.asarray(obs, dtype=np.float64)
            return np.clip(gain * np.arctan2(o[:, 4], o[:, 3]), -1.0, 1.0)[:, None].astype(
                np.float32)

        return evade
    goals = [(gx, gy) for gx, gy, _ in base.task.goals()]
    cars = {"dubins3d": [(0, 1, 2)], "dubins3d-layout": [(0, 1, 2)],
            "multi-vehicle-collision": [(0, 1, 6), (2, 3, 7), (4, 5, 8)]}.get(base.system.name)
    if cars is None:
        raise ValueError(f"no pursuit agent for {base.system.name!r}")
    if len(goals) != len(cars):
        raise ValueError("the task must give one goal per car")

    def act(obs: np.ndarray) -> np.ndarray:
        o = np.asarray(obs, dtype=np.float64)
        out = []
        for (ix, iy, ith), (gx, gy) in zip(cars, goals):
            err = np.arctan2(gy - o[:, iy], gx - o[:, ix]) - o[:, ith]
            err = np.mod(err + np.pi, 2 * np.pi) - np.pi
            out.append(np.clip(gain * err, -1.0, 1.0))
        return np.stack(out, -1).astype(np.float32)

    return act


def run_first_episodes(vector_env: gym.vector.VectorEnv, policy, seed: int,
                       options: dict | None = None, classify=None) -> dict:
    """Run every row of ``vector_env`` (reset with ``seed``: row ``i`` from ``seed + i``) to the end
    of its first episode under ``policy(obs [N, n]) -> [N, m]``. Returns counts over the ``N``
    episodes: ``failures`` (``cost > 0`` on some step), ``successes``, ``steps`` (env steps run),
    and, behind a filter, ``interventions`` (row-steps within first episodes whose action the
    filter changed), ``fallbacks`` (of those, the row-steps that got the backup control),
    ``row_steps`` (row-steps within first episodes), ``change_sum`` (the sum over them of
    ``||applied - clip(agent, -1, 1)||_2``), ``mean_change`` (``change_sum / row_steps``) and
    ``mean_change_when_changed`` (``change_sum / interventions``); and per
    failed row (by row index): ``failed_rows``, ``failure_step`` (0-based), ``start_states``
    (``[k, n]`` list) and, behind a filter, ``backup_tau_at_failure`` (NaN: the agent's action
    had passed; 0: the backup plan had run its full horizon, before plans restarted; ``T`` with
    ``filter_expired``). Behind a filter also ``restarts`` and ``expired_steps`` (row-steps within
    first episodes whose plan restarted / ran past its horizon outside the certified set) and
    ``expired_rows`` (episodes with such a step), ``rescues`` and ``unsafe_plans`` (row-steps
    with ``filter_rescued`` / ``filter_plan_unsafe``) and ``failures_unflagged`` (failed episodes
    with no ``filter_plan_unsafe`` step up to their failure: the failures a plan-checked filter
    did not announce; without plan-check info, every failure). ``options`` go to ``reset`` (e.g. ``{"state":
    starts}``); ``classify(starts [N, n]) -> [N]`` bool (e.g. start in the certified set,
    :func:`safety_filter.integrations.starts.in_certified_set`) adds ``starts_in`` (its count),
    ``failures_in`` and ``failures_out`` (failures from starts it marks and from the others)."""
    n = vector_env.num_envs
    obs, _ = vector_env.reset(seed=seed, options=options)
    starts = np.asarray(vector_env.unwrapped.states)
    when = np.full(n, -1, dtype=np.int64)
    tau_at = np.full(n, np.nan)
    alive = np.ones(n, dtype=bool)
    failed = np.zeros(n, dtype=bool)
    succeeded = np.zeros(n, dtype=bool)
    interventions = steps = fallbacks = row_steps = restarts = expired_steps = 0
    rescues = unsafe_plans = 0
    expired_rows = np.zeros(n, dtype=bool)
    flagged = np.zeros(n, dtype=bool)  # a filter_plan_unsafe step before or at the failure
    change_sum = 0.0
    while alive.any():
        actions = policy(obs)
        obs, _, term, trunc, info = vector_env.step(actions)
        row_steps += int(alive.sum())
        new = alive & ~failed & (np.asarray(info["cost"]) > 0)
        when[new] = steps
        if "backup_tau" in info:
            tau_at[new] = np.asarray(info["backup_tau"])[new]
        steps += 1
        failed |= new
        succeeded |= alive & np.asarray(info.get("success", np.zeros(n, dtype=bool)))
        if "filter_active" in info:
            interventions += int((alive & info["filter_active"]).sum())
            fallbacks += int((alive & info.get("filter_fallback", info["filter_active"])).sum())
            agent = np.clip(np.asarray(info["agent_action"], dtype=np.float64), -1.0, 1.0)
            diff = np.asarray(info["applied_action"], dtype=np.float64) - agent
            change_sum += float(np.linalg.norm(diff, axis=-1)[alive].sum())
        if "filter_expired" in info:
            restarts += int((alive & info["filter_restarted"]).sum())
            expired_steps += int((alive & info["filter_expired"]).sum())
            expired_rows |= alive & info["filter_expired"]
        if "filter_rescued" in info:
            rescues += int((alive & info["filter_rescued"]).sum())
            unsafe_plans += int((alive & info["filter_plan_unsafe"]).sum())
            flagged |= alive & ~(failed & ~new) & np.asarray(info["filter_plan_unsafe"])
        alive &= ~(np.asarray(term) | np.asarray(trunc))
    rows = np.flatnonzero(failed)
    out = {"episodes": n, "failures": int(failed.sum()), "successes": int(succeeded.sum()),
           "steps": steps, "interventions": interventions, "fallbacks": fallbacks,
           "restarts": restarts, "expired_steps": expired_steps,
           "expired_rows": int(expired_rows.sum()), "rescues": rescues,
           "unsafe_plans": unsafe_plans,
           "failures_unflagged": int((failed & ~flagged).sum()),
           "row_steps": row_steps, "change_sum": change_sum,
           "mean_change": change_sum / row_steps if row_steps else 0.0,
           "mean_change_when_changed": change_sum / interventions if interventions else 0.0,
           "failed_rows": rows.tolist(),
           "failure_step": when[rows].tolist(), "start_states": starts[rows].tolist(),
           "backup_tau_at_failure": tau_at[rows].tolist()}
    if classify is not None:
        inside = np.asarray(classify(starts), dtype=bool)
        out.update(starts_in=int(inside.sum()), failures_in=int((failed & inside).sum()),
                   failures_out=int((failed & ~inside).sum()),
                   failed_start_in=inside[rows].tolist())
    return out
