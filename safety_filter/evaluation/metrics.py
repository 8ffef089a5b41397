"""Per-step safety and smoothness metrics of an RL run, computed from its step log.

A step log is what a batched env reports row by row at every vector step: the cost
(``info["cost"]``), whether the filter acted (``info["filter_active"]``), the agent's action
(``info["agent_action"]``), the action the env executed (``info["applied_action"]``) and whether
the row's episode ended on that step (``done``; the next step of that row is a new episode's
first). :class:`StepMetrics` consumes the log one vector step at a time (nothing is stored per
step, so a run of millions of steps costs ``O(rows)`` memory) and :meth:`StepMetrics.summary`
returns, with these definitions (a *step* is one row-step; masked rows do not count):

* ``steps``: steps logged; ``episodes``: episodes that ended in the log;
* ``failures``: ended episodes with at least one step of ``cost > 0`` (avoid tasks: entering the
  failure set; reach tasks: leaving the domain or missing the deadline);
* ``failures_per_1000_steps``: ``1000 * failures / steps``;
* ``cost_steps``: steps with ``cost > 0``;
* ``intervention_rate``: steps with ``filter_active`` / steps;
* ``mean_deviation``: the mean over steps of ``||applied - agent||`` (Euclidean norm);
* ``chattering``: the mean over pairs of consecutive steps of one episode of
  ``||applied_t - applied_{t-1}||`` (an episode of ``L`` steps gives ``L - 1`` pairs; no pair
  spans two episodes); NaN when there is no pair;
* ``longest_cost_run``: the most consecutive steps of ``cost > 0`` within one episode.

:func:`learning_curve` samples a run's finished episodes (stamped with the learner's timestep)
at evenly spaced timesteps, and :func:`mean_last` is the mean return of the last episodes.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["StepMetrics", "learning_curve", "mean_last", "step_metrics"]


class StepMetrics:
    """Streaming metrics over the step log of ``rows`` env rows (module docstring).

    Args:
        rows: the rows of the batched env (``>= 1``).
    """

    def __init__(self, rows: int):
        if int(rows) < 1:
            raise ValueError(f"rows must be >= 1, got {rows}")
        self.rows = int(rows)
        self.steps = self.episodes = self.failures = self.cost_steps = self.interventions = 0
        self.deviation_sum = self.chatter_sum = 0.0
        self.chatter_pairs = self.longest_cost_run = 0
        self._prev: np.ndarray | None = None  # [rows, m] the row's last applied action
        self._has_prev = np.zeros(self.rows, dtype=bool)  # the row's episode has a step already
        self._run = np.zeros(self.rows, dtype=np.int64)  # current run of cost steps
        self._episode_cost = np.zeros(self.rows, dtype=bool)  # the episode has had a cost step

    def update(self, cost: Sequence[float], active: Sequence[bool], agent: np.ndarray,
               applied: np.ndarray, done: Sequence[bool], mask: Sequence[bool] | None = None
               ) -> None:
        """Log one vector step: ``cost``, ``active`` and ``done`` are ``[rows]``, ``agent`` and
        ``applied`` ``[rows, m]``; rows where ``mask`` is False are ignored (their state is left
        as it was)."""
        cost = np.asarray(cost, dtype=np.float64).reshape(self.rows)
        active = np.asarray(active, dtype=bool).reshape(self.rows)
        done = np.asarray(done, dtype=bool).reshape(self.rows)
        agent = np.asarray(agent, dtype=np.float64).reshape(self.rows, -1)
        applied = np.asarray(applied, dtype=np.float64).reshape(self.rows, -1)
        keep = (np.ones(self.rows, dtype=bool) if mask is None
                else np.asarray(mask, dtype=bool).reshape(self.rows))
        if self._prev is None:
            self._prev = np.zeros_like(applied)
        hit = cost > 0
        self.steps += int(keep.sum())
        self.cost_steps += int((keep & hit).sum())
        self.interventions += int((keep & active).sum())
        self.deviation_sum += float(np.linalg.norm(applied - agent, axis=1)[keep].sum())
        pair = keep & self._has_prev
        self.chatter_sum += float(np.linalg.norm(applied - self._prev, axis=1)[pair].sum())
        self.chatter_pairs += int(pair.sum())
        run = np.where(hit, self._run + 1, 0)
        self._run = np.where(keep, run, self._run)
        if keep.any():
            self.longest_cost_run = max(self.longest_cost_run, int(self._run[keep].max()))
        self._episode_cost = np.where(keep, self._episode_cost | hit, self._episode_cost)
        self._prev[keep] = applied[keep]
        self._has_prev = np.where(keep, ~done, self._has_prev)
        ended = keep & done
        self.episodes += int(ended.sum())
        self.failures += int((ended & self._episode_cost).sum())
        self._run[ended] = 0
        self._episode_cost[ended] = False

    def summary(self) -> dict:
        """The metrics so far (module docstring for each definition)."""
        steps = max(self.steps, 1)
        return {
            "steps": self.steps, "episodes": self.episodes, "failures": self.failures,
            "failures_per_1000_steps": 1000.0 * self.failures / steps,
            "cost_steps": self.cost_steps,
            "intervention_rate": self.interventions / steps,
            "mean_deviation": self.deviation_sum / steps,
            "chattering": (self.chatter_sum / self.chatter_pairs if self.chatter_pairs
                           else float("nan")),
            "longest_cost_run": self.longest_cost_run,
        }


def step_metrics(cost: np.ndarray, active: np.ndarray, agent: np.ndarray, applied: np.ndarray,
                 done: np.ndarray) -> dict:
    """:meth:`StepMetrics.summary` of a whole log: ``cost``, ``active``, ``done`` ``[T, rows]``
    (or ``[T]`` for one row), ``agent``, ``applied`` ``[T, rows, m]`` (or ``[T, m]``)."""
    cost = np.asarray(cost)
    rows = 1 if cost.ndim == 1 else cost.shape[1]
    acc = StepMetrics(rows)
    for t in range(cost.shape[0]):
        acc.update(cost[t], np.asarray(active)[t], np.asarray(agent)[t], np.asarray(applied)[t],
                   np.asarray(done)[t])
    return acc.summary()


def mean_last(values: Sequence[float], last: int = 100) -> float | None:
    """The mean of the last ``last`` values (None when there are none)."""
    tail = list(values)[-int(last):]
    return float(np.mean(tail)) if tail else None


def learning_curve(t: Sequence[int], returns: Sequence[float], failed: Sequence[bool],
                   timesteps: int, points: int) -> dict:
    """At ``points`` evenly spaced timesteps up to ``timesteps``: the mean return of the last 100
    episodes finished by then (NaN before the first), and the cumulative finished episodes and
    failed episodes. ``t[k]`` is the learner's timestep when episode ``k`` ended (non-decreasing),
    ``returns[k]`` its return and ``failed[k]`` whether it had a step of positive cost."""
    grid = np.linspace(timesteps / points, timesteps, points).round().astype(int)
    t_arr = np.asarray(t, dtype=np.int64)
    ret = np.asarray(returns, dtype=np.float64)
    cum_fail = np.cumsum(np.asarray(failed, dtype=np.int64))
    out: dict = {"timesteps": grid.tolist(), "return_last100": [], "episodes": [],
                 "failures": []}
    for g in grid:
        k = int(np.searchsorted(t_arr, g, side="right"))  # episodes finished by timestep g
        out["episodes"].append(k)
        out["failures"].append(int(cum_fail[k - 1]) if k else 0)
        out["return_last100"].append(float(ret[max(k - 100, 0):k].mean()) if k else float("nan"))
    return out
