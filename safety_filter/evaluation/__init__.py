"""Running agents with and without the filter: episodes, episode certificates, the demo and
the RL runner behind ``hjr demo`` and ``hjr rl``.

* :mod:`~safety_filter.evaluation.episodes`: :func:`run_episodes` and :func:`certify_episodes`
  (a Clopper-Pearson bound on one agent's episode failure probability);
* :mod:`~safety_filter.evaluation.demo`: the demo agents, reach episodes and plots;
* :mod:`~safety_filter.evaluation.rl`: SB3 training with and without the filter;
* :mod:`~safety_filter.evaluation.metrics`: per-step safety and smoothness metrics of a run;
* :mod:`~safety_filter.evaluation.suite` and :mod:`~safety_filter.evaluation.suite_report`: the
  RL benchmark suite (``benchmarks/rl_suite.py``, ``hjr bench``) and its table and figures.
"""

from safety_filter.evaluation.episodes import (
    EpisodeCertificate,
    EpisodeStats,
    certify_episodes,
    run_episodes,
)

__all__ = ["EpisodeCertificate", "EpisodeStats", "certify_episodes", "run_episodes"]
