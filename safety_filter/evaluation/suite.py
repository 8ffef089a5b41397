"""The RL benchmark suite: every env, algorithm, arm and seed, one JSON record per run.

A *cell* is one ``(env id, algorithm, arm, seed)`` with its budget and settings (a plain dict,
:func:`plan_cells`); :func:`run_cell` runs it and returns its *record*. The arms:

* ``unfiltered``: SB3 on the bare env;
* ``penalty``: the learner's reward is ``r - lambda * cost`` (``cell["penalty"]`` is lambda,
  default :data:`PENALTY`; episode returns stay the env's);
* ``switch`` / ``smooth``: trained behind the shipped filter in that mode (SAC stores the applied
  action, :class:`~safety_filter.integrations.sb3.AppliedActionReplayBuffer`);
* ``deployed``: the ``unfiltered`` arm's final policy (same seed), evaluated bare (``eval_before``)
  and behind the switch filter (``eval``);
* ``lagrangian``: recorded as skipped with :data:`LAGRANGIAN_REASON`.

The filtered arms need a shipped verified model whose system spec is the env's exactly
(:func:`shipped_model_for_env`); without one they are recorded as skipped with the reason. PPO
and SAC train on :class:`~safety_filter.integrations.sb3.NativeVecEnv` (``n_envs`` rows, row ``i``
seeded ``seed + i``) through :func:`~safety_filter.evaluation.rl.train_agent`. A callback logs
every step and :class:`~safety_filter.evaluation.metrics.StepMetrics` turns the log into the
training metrics (its docstring defines them); the final deterministic policy then runs
``eval_episodes`` first episodes (row ``i`` from seed ``10_000 + seed + i``) as the arm deploys it,
with the same metrics. Filtered arms also time the filter core's call per vector step
(``latency``: median and mean over ``latency_steps`` consecutive steps of the policy from reset, at
each of ``latency_rows`` rows). :func:`run_suite` runs the cells not yet recorded in a directory,
locally or as Ray tasks, and writes each record atomically as it finishes (a rerun skips what is
done); :mod:`safety_filter.evaluation.suite_report` makes the table and figures.
"""

from __future__ import annotations

import functools
import io
import json
import statistics
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from safety_filter.evaluation.metrics import StepMetrics, learning_curve, mean_last

__all__ = ["ARMS", "FILTERED_ARMS", "LAGRANGIAN_REASON", "PENALTY", "TIMED_FIELDS",
           "load_records", "plan_cells", "record_name", "run_cell", "run_suite",
           "shipped_model_for_env", "versions"]

ALGOS = ("ppo", "sac")
ARMS = ("unfiltered", "penalty", "switch", "smooth", "deployed", "lagrangian")
#: the arms that need a shipped verified model of the env's system
FILTERED_ARMS = ("switch", "smooth", "deployed")
#: lambda of the reward-penalty arm: a unit of cost (one step in the failure set, or a missed
#: deadline) costs as much as the tasks' success bonus (10) earns
PENALTY = 10.0
#: the seed offset of the evaluation episodes (the training rows use ``seed + i``)
EVAL_SEED = 10_000
#: record fields that hold wall-clock measurements (they differ between runs of one cell)
TIMED_FIELDS = ("wall_s", "latency")
LAGRANGIAN_REASON = (
    "OmniSafe, the maintained Lagrangian implementation, does not install beside gymnasium 1.x "
    "(its safety-gymnasium dependency pins gymnasium==0.28.1)")


def versions() -> dict:
    """The versions of Python and of the packages a record depends on."""
    import importlib.metadata as md
    import platform

    out = {"python": platform.python_version()}
    for pkg in ("hj-envs", "torch", "stable_baselines3", "gymnasium", "numpy"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


@functools.cache
def _shipped_specs() -> dict[str, str]:
    from hj_envs.system import canonical
    from safety_filter.trust.shipped import load_verified, verified_names

    return {name: json.dumps(canonical(load_verified(name)[0].system.spec()), sort_keys=True)
            for name in verified_names()}


@functools.cache
def shipped_model_for_env(env_id: str) -> str | None:
    """The shipped verified model whose system spec is ``env_id``'s exactly, or None."""
    from hj_envs.system import canonical

    env = gym.make(env_id)
    spec = json.dumps(canonical(env.unwrapped.system.spec()), sort_keys=True)
    env.close()
    return next((name for name, s in _shipped_specs().items() if s == spec), None)


def plan_cells(envs: Iterable[str], algos: Iterable[str], arms: Iterable[str],
               seeds: Iterable[int], budgets: dict[str, dict[str, int]], *, n_envs: int = 16,
               eval_episodes: int = 100, penalty: float = PENALTY, margin: float | None = None,
               algo_kwargs: dict[str, dict] | None = None, curve_points: int = 50,
               latency_rows: tuple[int, ...] = (1, 4096), latency_steps: int = 10,
               threads: int = 1) -> list[dict]:
    """One cell per ``(env, algo, arm, seed)`` (env ids), in that order; ``budgets[env][algo]`` is
    the run's timesteps, ``algo_kwargs[algo]`` SB3 keyword arguments (SAC's default:
    ``train_freq=1, gradient_steps=1``, counted in vector steps)."""
    kwargs = {"ppo": {}, "sac": {"train_freq": 1, "gradient_steps": 1}, **(algo_kwargs or {})}
    cells = []
    for env in envs:
        for algo in algos:
            if algo not in ALGOS:
                raise ValueError(f"unknown algorithm {algo!r}; known: {ALGOS}")
            for arm in arms:
                if arm not in ARMS:
                    raise ValueError(f"unknown arm {arm!r}; known: {ARMS}")
                for seed in seeds:
                    cells.append({
                        "env_id": env, "algo": algo, "arm": arm, "seed": int(seed),
                        "timesteps": int(budgets[env][algo]), "n_envs": int(n_envs),
                        "algo_kwargs": dict(kwargs.get(algo, {})),
                        "eval_episodes": int(eval_episodes), "penalty": float(penalty),
                        "margin": margin, "curve_points": int(curve_points),
                        "latency_rows": [int(r) for r in latency_rows],
                        "latency_steps": int(latency_steps), "threads": int(threads)})
    return cells


def record_name(cell: dict) -> str:
    """The record's file name: ``<env id, / as ->__<algo>__<arm>__seed<k>.json``."""
    return f"{cell['env_id'].replace('/', '-')}__{cell['algo']}__{cell['arm']}__seed{cell['seed']}.json"


def _upstream(cell: dict) -> dict:
    """The ``unfiltered`` cell whose policy the ``deployed`` cell evaluates."""
    return {**cell, "arm": "unfiltered"}


class _StepLog(BaseCallback):
    """Feeds every vector step's infos to :class:`StepMetrics` and stamps each finished episode
    with the learner's ``num_timesteps``, its return and whether it failed."""

    def __init__(self, rows: int):
        super().__init__()
        self.metrics = StepMetrics(rows)
        self.t: list[int] = []
        self.ret: list[float] = []
        self.failed: list[bool] = []

    def _on_step(self) -> bool:
        infos = self.locals["infos"]
        self.metrics.update([i["cost"] for i in infos], [i["filter_active"] for i in infos],
                            np.stack([i["agent_action"] for i in infos]),
                            np.stack([i["applied_action"] for i in infos]),
                            self.locals["dones"])
        for info in infos:
            ep = info.get("episode")
            if ep is not None:
                self.t.append(int(self.num_timesteps))
                self.ret.append(float(ep["r"]))
                self.failed.append(float(ep["cost"]) > 0)
        return True


def _vec_env(env_id: str, rows: int, seed: int, model: tuple | None, margin: float | None,
             mode: str | None):
    from safety_filter.integrations.sb3 import NativeVecEnv, filtered_vec_env

    if mode is None:
        return NativeVecEnv(env_id, rows, seed=seed)
    return filtered_vec_env(env_id, rows, model[0], model[1], margin, seed=seed, mode=mode)


def evaluate(env_id: str, policy: Any, episodes: int, seed: int, model: tuple | None = None,
             margin: float | None = None, mode: str | None = None) -> dict:
    """``episodes`` first episodes of ``policy`` (deterministic), one per row (row ``i`` from seed
    ``seed + i``), bare (``mode=None``) or behind the filter of ``model = (vf, certificate)`` in
    ``mode``: the :class:`StepMetrics` summary, the mean return, successes, and, with a model,
    the starts inside its certified set and the failures from them and from the other starts."""
    from safety_filter.integrations.starts import in_certified_set

    venv = _vec_env(env_id, episodes, seed, model, margin, mode)
    obs = venv.reset()
    certified = (np.asarray(in_certified_set(model[0], model[1], venv.get_attr("states")[0]),
                            dtype=bool) if model is not None else None)
    acc = StepMetrics(episodes)
    alive = np.ones(episodes, dtype=bool)
    failed = np.zeros(episodes, dtype=bool)
    success = np.zeros(episodes, dtype=bool)
    returns = np.zeros(episodes)
    while alive.any():
        actions, _ = policy.predict(obs, deterministic=True)
        obs, _, dones, infos = venv.step(actions)
        cost = np.array([i["cost"] for i in infos])
        acc.update(cost, [i["filter_active"] for i in infos],
                   np.stack([i["agent_action"] for i in infos]),
                   np.stack([i["applied_action"] for i in infos]), dones, mask=alive)
        failed |= alive & (cost > 0)
        for i in np.flatnonzero(alive & dones):
            returns[i] = infos[i]["episode"]["r"]
            success[i] = bool(infos[i]["is_success"])
        alive &= ~np.asarray(dones, dtype=bool)
    venv.close()
    out = {**acc.summary(), "mean_return": float(returns.mean()),
           "successes": int(success.sum())}
    if certified is not None:
        out.update(certified_starts=int(certified.sum()),
                   failures_from_certified_starts=int((failed & certified).sum()),
                   failures_from_other_starts=int((failed & ~certified).sum()))
    return out


def filter_latency(env_id: str, policy: Any, model: tuple, margin: float | None, mode: str,
                   rows: int, steps: int, seed: int) -> dict:
    """Seconds per call of the filter core (one vector step of ``rows`` rows), over ``steps``
    consecutive steps of ``policy`` from reset: median and mean."""
    venv = _vec_env(env_id, rows, seed, model, margin, mode)
    core, times = venv.filter, []
    inner = core.filter

    def timed(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        out = inner(*args, **kwargs)
        times.append(time.perf_counter() - t0)
        return out

    core.filter = timed  # the instance's call, timed where NativeVecEnv makes it
    obs = venv.reset()
    for _ in range(int(steps)):
        actions, _ = policy.predict(obs, deterministic=True)
        obs = venv.step(actions)[0]
    venv.close()
    return {"rows": int(rows), "steps": len(times), "median_s": statistics.median(times),
            "mean_s": statistics.fmean(times)}


def _train(cell: dict, model: tuple | None):
    from safety_filter.evaluation.rl import train_agent

    arm, algo = cell["arm"], cell["algo"]
    filtered = arm in ("switch", "smooth")
    extra: dict[str, Any] = {}
    if filtered:
        extra["mode"] = arm
        if algo == "sac":
            extra["replay_action"] = "applied"
    if arm == "penalty":
        extra["cost_penalty"] = cell["penalty"]
    log = _StepLog(cell["n_envs"])
    rep = train_agent(cell["env_id"], algo.upper(), cell["timesteps"], cell["seed"],
                      model[0] if filtered else None, model[1] if filtered else None,
                      cell["margin"], progress_bar=False, n_envs=cell["n_envs"],
                      algo_kwargs=cell["algo_kwargs"], callback=log, **extra)
    eps = rep.episodes
    training = {**log.metrics.summary(), "timesteps_run": rep.steps_run,
                "return_last100": mean_last([e["return"] for e in eps]),
                "success_last100": mean_last([float(e["success"]) for e in eps]),
                **{k: v for k, v in rep.summary(last=100).items()
                   if "certified_starts" in k or "other_starts" in k}}
    if training["episodes"] != len(eps):  # the callback saw every episode the env recorded
        training["warning"] = f"step log saw {training['episodes']} episodes, env {len(eps)}"
    curve = learning_curve(log.t, log.ret, log.failed, cell["timesteps"], cell["curve_points"])
    return rep.model, training, curve, rep.wall_s


def _policy_bytes(policy: Any) -> bytes:
    buf = io.BytesIO()
    policy.save(buf)
    return buf.getvalue()


def run_cell(cell: dict, policy_bytes: bytes | None = None) -> tuple[dict, bytes | None]:
    """Run one cell (module docstring): ``(record, the trained policy as SB3 zip bytes or
    None)``. A ``deployed`` cell evaluates ``policy_bytes`` (its ``unfiltered`` cell's policy),
    or trains that policy again (same seed) when None."""
    import stable_baselines3 as sb3
    import torch

    torch.set_num_threads(cell["threads"])
    t0 = time.perf_counter()
    arm = cell["arm"]
    name = shipped_model_for_env(cell["env_id"])
    record: dict[str, Any] = {"cell": cell, "record": record_name(cell), "model": name,
                              "versions": versions()}
    reason = None
    if arm == "lagrangian":
        reason = LAGRANGIAN_REASON
    elif arm in FILTERED_ARMS and name is None:
        reason = (f"no shipped verified model for {cell['env_id']}'s system: the filtered arms "
                  "need one")
    if reason is not None:
        return {**record, "status": "skipped", "reason": reason, "wall_s": {"total": 0.0}}, None
    model = None
    if name is not None:
        from safety_filter.trust.shipped import load_verified

        model = load_verified(name)
    wall: dict[str, float] = {}
    seed = EVAL_SEED + cell["seed"]
    out_bytes = None
    if arm == "deployed":
        if policy_bytes is None:
            policy, _, _, _ = _train(_upstream(cell), None)
        else:
            policy = getattr(sb3, cell["algo"].upper()).load(io.BytesIO(policy_bytes),
                                                             device="cpu")
        record["trained_as"] = record_name(_upstream(cell))
        t1 = time.perf_counter()
        record["eval_before"] = evaluate(cell["env_id"], policy, cell["eval_episodes"], seed,
                                         model)
        mode = "switch"
    else:
        policy, record["training"], record["curve"], wall["train"] = _train(cell, model)
        t1 = time.perf_counter()
        mode = arm if arm in ("switch", "smooth") else None
        if arm == "unfiltered":
            out_bytes = _policy_bytes(policy)
    record["eval"] = evaluate(cell["env_id"], policy, cell["eval_episodes"], seed, model,
                              cell["margin"], mode)
    record["eval"]["filter"] = mode
    wall["eval"] = time.perf_counter() - t1
    if mode is not None:
        record["latency"] = {str(r): filter_latency(cell["env_id"], policy, model, cell["margin"],
                                                    mode, r, cell["latency_steps"], seed)
                             for r in cell["latency_rows"]}
    wall["total"] = time.perf_counter() - t0
    return {**record, "status": "ok", "wall_s": wall}, out_bytes


def load_records(records_dir: str | Path, cells: Iterable[dict] | None = None) -> list[dict]:
    """The records in ``records_dir`` (``*.json``), or those of ``cells`` that exist."""
    d = Path(records_dir)
    paths = (sorted(d.glob("*.json")) if cells is None
             else [d / record_name(c) for c in cells])
    return [json.loads(p.read_text()) for p in paths if p.is_file()]


def _done(path: Path, cell: dict) -> bool:
    """Whether ``path`` holds the finished record of exactly ``cell``; ``ValueError`` when it
    holds another configuration's."""
    if not path.is_file():
        return False
    rec = json.loads(path.read_text())
    if rec.get("cell") != cell:
        raise ValueError(f"{path} is a record of another configuration ({rec.get('cell')}); "
                         "give another records directory or delete it")
    return rec.get("status") in ("ok", "skipped")


def run_suite(cells: list[dict], records_dir: str | Path, ray_address: str | None = None,
              log: Callable[[str], None] = print) -> list[dict]:
    """Run the cells not yet recorded in ``records_dir`` (locally, or as Ray tasks with
    ``ray_address``: ``"local"`` starts a local Ray, anything else is passed to ``ray.init``),
    writing ``<record_name>.json`` atomically as each finishes (``unfiltered`` cells also keep
    ``models/<name>.zip`` for their ``deployed`` cell); returns the records of ``cells``."""
    from hj_envs.fileio import atomic_write_bytes, atomic_write_json

    d = Path(records_dir)
    (d / "models").mkdir(parents=True, exist_ok=True)
    todo = [c for c in cells if not _done(d / record_name(c), c)]
    # deployed cells after the training cells, so that their policies exist
    todo.sort(key=lambda c: c["arm"] == "deployed")
    log(f"{len(cells) - len(todo)} of {len(cells)} runs already recorded in {d}; "
        f"{len(todo)} to run" + (f" on Ray ({ray_address})" if ray_address else ""))

    def save(cell: dict, record: dict, policy: bytes | None) -> None:
        if policy is not None:
            atomic_write_bytes(d / "models" / record_name(cell).replace(".json", ".zip"), policy)
        atomic_write_json(d / record_name(cell), json.loads(json.dumps(record)))
        wall = record["wall_s"]["total"]
        log(f"{record['status']:7s} {record_name(cell)} ({wall:.0f}s)")

    def stored_policy(cell: dict) -> bytes | None:
        p = d / "models" / record_name(_upstream(cell)).replace(".json", ".zip")
        return p.read_bytes() if p.is_file() else None

    if ray_address is None:
        for cell in todo:
            policy = stored_policy(cell) if cell["arm"] == "deployed" else None
            save(cell, *run_cell(cell, policy))
    else:
        _run_on_ray(todo, ray_address, save, stored_policy)
    return load_records(d, cells)


def _run_on_ray(todo: list[dict], address: str, save: Callable, stored_policy: Callable) -> None:
    """Each cell a Ray task (one CPU); a ``deployed`` task waits on its ``unfiltered`` task's
    policy when that runs in this batch. Records are saved by the driver as tasks finish."""
    import ray

    started = not ray.is_initialized()
    if started:
        if address == "local":
            ray.init(include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1, num_returns=2)(run_cell)
        pending: dict[Any, dict] = {}
        policies: dict[str, Any] = {}
        for cell in todo:
            up = policies.get(record_name(_upstream(cell))) if cell["arm"] == "deployed" else None
            rec_ref, pol_ref = task.remote(cell, up if up is not None else (
                stored_policy(cell) if cell["arm"] == "deployed" else None))
            policies[record_name(cell)] = pol_ref
            pending[rec_ref] = (cell, pol_ref)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            cell, pol_ref = pending.pop(ready[0])
            save(cell, ray.get(ready[0]), ray.get(pol_ref))
    finally:
        if started:
            ray.shutdown()
