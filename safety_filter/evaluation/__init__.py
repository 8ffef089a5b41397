"""Running agents with and without the filter: episodes, episode certificates, the demo and
the RL runner behind ``hjr demo`` and ``hjr rl``.

* :mod:`~safety_filter.evaluation.episodes`: :func:`run_episodes` and :func:`certify_episodes`
  (a Clopper-Pearson bound on one agent's episode failure probability);
* :mod:`~safety_filter.evaluation.demo`: the demo agents, reach episodes and plots;
* :mod:`~safety_filter.evaluation.rl`: SB3 training with and without the filter.
"""

from safety_filter.evaluation.episodes import (
    EpisodeCertificate,
    EpisodeStats,
    certify_episodes,
    run_episodes,
)

__all__ = ["EpisodeCertificate", "EpisodeStats", "certify_episodes", "run_episodes"]
