"""The filter's episode-long statement: what backs it, the evidence, and its replay.

A certificate speaks about one horizon ``T``: a backup plan started in the recovered set stays
safe for ``T`` (at most ``epsilon`` of the set by volume fails). Episodes last longer (the
Dubins avoid car 6 s, the 9-D env 5 s, Air3D 4 s, each ``T = 1 s``), so what the default filter
promises over a whole episode depends on how the filter is built. :func:`episode_backing` names
it for a filter at its defaults:

* ``"plan-checks"`` (deterministic avoid filters, ``plan_check = H > 0``): every running backup
  plan is simulated ahead at the env's own step and integrator (its shadow,
  :mod:`safety_filter.filtering.ahead`), a failing shadow is rescued before the failure, and a
  plan restarts only where its next horizon has been simulated safely. This is a computation
  along the trajectory the filter follows, for any agent and any number of horizons; its
  exceptions are the steps marked ``filter_plan_unsafe`` (no rescue passed). It assumes the
  env is the model.
* ``"horizon"`` (reach filters whose episode is no longer than ``T``): the plan runs to the
  task's deadline and the certificate's horizon covers the whole episode.
* ``"one-horizon"`` (everything else, e.g. systems with a disturbance input, whose plan checks
  are off by default): the certificate covers one plan horizon; restarts are not checked, and
  the record says so.

:func:`episode_promise` writes the record stored in a model's band file (``episode``, sealed and
signed with it, :mod:`safety_filter.trust.bands`): the backing, the default filter's settings
(level, margin, plan checks, pace, backup action), the episode's length in horizons, the statement in words,
and the evidence: for each agent (:data:`PROMISE_AGENTS`), the first episodes of ``N`` rows of
the native vector env behind :class:`~safety_filter.VectorSafetyFilterWrapper` at its defaults,
started uniformly on the certified set (:func:`~safety_filter.integrations.starts.sample_certified_starts`,
seeded), with their failure, rescue, unsafe-plan, restart and intervention counts and the
one-sided Clopper-Pearson bound on the agent's failure probability from such starts.
:func:`audit_episode_promise` (``hjr audit NAME``) rebuilds the default filter, checks that its
settings are the recorded ones (a record made under other defaults is stale) and re-runs the
evidence: every count must agree exactly.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from safety_filter.verification.scenario import clopper_pearson_upper

__all__ = ["PROMISE_AGENTS", "PROMISE_COUNTS", "PROMISE_COUNTS_LATER", "audit_episode_promise",
           "episode_agent", "episode_backing", "episode_promise", "episode_statement"]

#: the agents whose episodes are the evidence (``episode_agent``)
PROMISE_AGENTS = ("zero", "random", "greedy")
#: the counts of one agent's evidence that a replay must reproduce exactly
PROMISE_COUNTS = ("episodes", "failures", "successes", "interventions", "restarts",
                  "expired_steps", "rescues", "unsafe_plans", "row_steps")
#: counts added to the evidence later: a replay checks them where the record has them
#: (``failures_unflagged``: failed episodes with no ``filter_plan_unsafe`` step up to the failure)
PROMISE_COUNTS_LATER = ("failures_unflagged",)
#: relative tolerance on the recorded filter level and margin (float32 network values)
SETTING_RTOL = 1e-5


def episode_agent(kind: str, vector_env: gym.vector.VectorEnv, seed: int = 0
                  ) -> Callable[[np.ndarray], np.ndarray] | None:
    """``obs [N, n] -> actions [N, m]`` (float32) of agent ``kind``, or None where the env has
    no such agent: ``"zero"`` (the action 0: a do-nothing agent), ``"random"`` (uniform in
    ``[-1, 1]``, from ``numpy.random.default_rng(seed)``) or ``"greedy"`` (the task's greedy agent,
    :func:`~safety_filter.integrations.vector.vector_pursuit_policy`: the Dubins cars steer at
    their goals, Air3D's evader at its waypoint; none for the reach tasks)."""
    from safety_filter.integrations.vector import vector_pursuit_policy  # noqa: PLC0415

    m = vector_env.single_action_space.shape[0]
    if kind == "zero":
        return lambda obs: np.zeros((obs.shape[0], m), np.float32)
    if kind == "random":
        rng = np.random.default_rng(seed)
        return lambda obs: rng.uniform(-1, 1, (obs.shape[0], m)).astype(np.float32)
    if kind == "greedy":
        try:
            return vector_pursuit_policy(vector_env)
        except ValueError:
            return None
    raise ValueError(f"unknown agent {kind!r}; known: {PROMISE_AGENTS}")


def _default_filter(env_id: str, vf, certificate) -> dict:
    """What the default filter of ``vf`` on ``env_id`` is, in the record's fields: the env's
    episode (steps, seconds, horizons), the backing and the filter's settings."""
    probe = _defaults_env(env_id, 1, vf, certificate)
    base = probe.unwrapped
    steps = int(getattr(base, "max_episode_steps", 0) or 0)
    if steps <= 0:
        raise ValueError("the env's episodes have no step limit: no episode-long statement")
    seconds = steps * float(base.task.dt)
    T = float(vf.system.horizon)
    return {"env_id": env_id, "episode_steps": steps, "episode_seconds": seconds, "horizon": T,
            "horizons": round(seconds / T, 6), "backing": episode_backing(probe.filter, seconds),
            "filter": _settings(probe)}


def episode_backing(filter_, episode_seconds: float) -> str:
    """What backs the episode-long statement of ``filter_`` (a
    :class:`~safety_filter.filtering.core.SafetyFilter`) over episodes of ``episode_seconds``
    (module docstring): ``"plan-checks"``, ``"horizon"`` or ``"one-horizon"``."""
    system = filter_.system
    if system.mode == "avoid" and filter_.plan_check > 0 and system.disturbance_set is None:
        return "plan-checks"
    if system.mode == "reach" and episode_seconds <= system.horizon * (1 + 1e-9):
        return "horizon"
    return "one-horizon"


def _settings(env) -> dict:
    f = env.filter
    return {"level": float(f.delta), "certified_delta": float(f.certified_delta),
            "margin": float(env.margin), "mode": f.mode, "plan_check": int(f.plan_check),
            "plan_pace": int(f.plan_pace), "backup": f.backup, "dt": float(f.dt),
            "integrator": f.integrator, "substeps": int(f.substeps)}


def _defaults_env(env_id: str, n: int, vf, certificate):
    from safety_filter import VectorSafetyFilterWrapper  # noqa: PLC0415

    venv = gym.make_vec(env_id, num_envs=int(n), vectorization_mode="vector_entry_point")
    return VectorSafetyFilterWrapper(venv, vf, certificate)


def _evidence_row(env_id: str, starts: np.ndarray, kind: str, vf, certificate, seed: int,
                  beta: float) -> dict | None:
    from safety_filter.integrations.vector import run_first_episodes  # noqa: PLC0415

    env = _defaults_env(env_id, len(starts), vf, certificate)
    policy = episode_agent(kind, env, seed)
    if policy is None:
        return None
    t0 = time.perf_counter()
    out = run_first_episodes(env, policy, int(seed), {"state": starts})
    row = {key: int(out[key]) for key in PROMISE_COUNTS + PROMISE_COUNTS_LATER}
    row["failure_bound"] = clopper_pearson_upper(row["failures"], row["episodes"], beta)
    row["failure_bound_95"] = clopper_pearson_upper(row["failures"], row["episodes"], 0.05)
    row["failure_rows"] = [int(i) for i in out["failed_rows"]]
    row["seconds"] = round(time.perf_counter() - t0, 2)
    return row


def episode_statement(record: Mapping) -> str:
    """The episode-long statement of a record of :func:`episode_promise`, in words."""
    s = record["filter"]
    horizons = record["horizons"]
    head = (f"Episodes of {record['episode_steps']} steps ({record['episode_seconds']:g} s, "
            f"{horizons:g} plan horizons of T = {record['horizon']:g} s) behind the default "
            f"filter (level {s['level']:.6g}, margin {s['margin']:.4g}, {s['mode']} mode). ")
    backing = record["backing"]
    if backing == "plan-checks":
        body = (f"Backed by plan checks (H = {s['plan_check']} horizons, {s['plan_pace']} "
                "shadow steps per call ahead of each plan): every step on a backup plan follows "
                "a plan that the filter has simulated safe at the env's own step and integrator "
                "up to its shadow's head, and a plan restarts only where its next horizon has "
                "been simulated safely, so the statement holds for the whole episode and any "
                "agent, except on steps marked filter_plan_unsafe (no rescue passed). It is a "
                "computation along the trajectory, not a sampled bound, and assumes the env is "
                "the model.")
    elif backing == "horizon":
        body = ("Backed by the certificate's horizon: a reach episode is no longer than T, so "
                "the backup plan runs to the task's deadline and the certificate's statement "
                "covers the whole episode (at most epsilon of the certified set by volume "
                "misses; the starts below are uniform on it).")
    else:
        body = ("Backed by one plan horizon only: plan checks are off at this filter's "
                "defaults, so restarts after the first horizon are not checked; no statement "
                "beyond T is made, and the counts below are measurements, not a guarantee.")
    ev = record["evidence"]
    parts = []
    for kind, row in ev["agents"].items():
        unflagged = (f", {row['failures_unflagged']} of them not announced by a "
                     "filter_plan_unsafe step" if row.get("failures_unflagged") is not None
                     and row["failures"] else "")
        parts.append(f"{kind} agent {row['failures']}/{row['episodes']} failures{unflagged} (at "
                     f"most {row['failure_bound']:.3g} of its episodes from such starts with "
                     f"confidence 1 - {ev['beta']:g}), {row['rescues']} rescues, "
                     f"{row['unsafe_plans']} unsafe-plan steps")
    tail = (f" Evidence ({ev['episodes']} starts uniform on the certified set, seed "
            f"{ev['seed']}): " + "; ".join(parts) + ".") if parts else ""
    return head + body + tail


def episode_promise(vf, certificate: Any, env_id: str, episodes: int = 4096, seed: int = 0,
                    agents: Sequence[str] = PROMISE_AGENTS, beta: float | None = None,
                    progress: bool = False) -> dict:
    """The episode-long record of the default filter of ``vf`` (certified by ``certificate``) on
    ``env_id`` (module docstring); ``beta`` (default the certificate's) is the confidence of the
    per-agent Clopper-Pearson bounds. JSON-ready."""
    from safety_filter.integrations.starts import sample_certified_starts  # noqa: PLC0415

    if int(episodes) < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes!r}")
    unknown = [a for a in agents if a not in PROMISE_AGENTS]
    if unknown:
        raise ValueError(f"unknown agents {unknown}; known: {PROMISE_AGENTS}")
    cert = dict(certificate)
    b = float(cert.get("beta", 1e-16) if beta is None else beta)
    t0 = time.perf_counter()
    starts = sample_certified_starts(vf, cert, int(episodes), int(seed))
    rows: dict = {}
    for kind in agents:
        row = _evidence_row(env_id, starts, kind, vf, cert, int(seed), b)
        if row is not None:
            rows[kind] = row
            if progress:
                print(f"  {kind}: {row['failures']}/{row['episodes']} failures, "
                      f"{row['rescues']} rescues, {row['seconds']:.1f} s", flush=True)
    record = {**_default_filter(env_id, vf, cert),
              "evidence": {"starts": "sample_certified_starts", "episodes": int(episodes),
                           "seed": int(seed), "beta": b, "agents": rows},
              "seconds": round(time.perf_counter() - t0, 2)}
    record["statement"] = episode_statement(record)
    return record


def _close(a: float, b: float, rtol: float) -> bool:
    return a == b or (math.isfinite(a) and math.isfinite(b)
                      and abs(a - b) <= rtol * (1.0 + abs(a)))


def audit_episode_promise(record: Mapping, vf, certificate: Any, rerun: bool = True,
                          exact: bool = False) -> list[str]:
    """The differences (in words; empty: it agrees) between ``record`` (an ``episode`` record of
    a band file) and what the default filter of ``vf`` does now: its settings (level and margin
    up to ``SETTING_RTOL``, bit for bit with ``exact``; the rest exactly), its backing, and, with
    ``rerun``, every agent's counts from the recorded starts (exactly)."""
    diffs: list[str] = []
    cert = dict(certificate)
    env_id = record["env_id"]
    now = _default_filter(env_id, vf, cert)
    rtol = 0.0 if exact else SETTING_RTOL
    for key, was in record["filter"].items():
        cur = now["filter"].get(key)
        same = (_close(float(was), float(cur), rtol) if isinstance(was, float)
                and isinstance(cur, float) else was == cur)
        if not same:
            diffs.append(f"filter {key}: record {was!r}, default filter now {cur!r} (the record "
                         "was made under other defaults)")
    for key in ("backing", "episode_steps"):
        if record[key] != now[key]:
            diffs.append(f"{key}: record {record[key]!r}, now {now[key]!r}")
    if not rerun or diffs:
        return diffs
    ev = record["evidence"]
    again = episode_promise(vf, cert, env_id, ev["episodes"], ev["seed"],
                            tuple(ev["agents"]), ev["beta"])
    for kind, row in ev["agents"].items():
        new = again["evidence"]["agents"].get(kind)
        if new is None:
            diffs.append(f"{kind} agent: recorded, but the env has none now")
            continue
        later = tuple(k for k in PROMISE_COUNTS_LATER if k in row)  # older records lack them
        for key in PROMISE_COUNTS + later + ("failure_rows",):
            if row.get(key) != new.get(key):
                diffs.append(f"{kind} agent {key}: record {row.get(key)!r}, re-run "
                             f"{new.get(key)!r}")
    return diffs
