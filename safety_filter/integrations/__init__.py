"""The filter in Gymnasium, stable-baselines3 and safe-RL code.

* :mod:`~safety_filter.integrations.wrapper`: :class:`SafetyFilterWrapper` (one env);
* :mod:`~safety_filter.integrations.vector`: :class:`VectorSafetyFilterWrapper` (a Gymnasium
  vector env, all rows in one batch);
* :mod:`~safety_filter.integrations.sb3`: a native stable-baselines3 ``VecEnv`` behind the filter;
* :mod:`~safety_filter.integrations.safe_rl`: the 6-tuple ``(obs, reward, cost, ...)`` adapter;
* :mod:`~safety_filter.integrations.starts`: certified initial states.
"""

from safety_filter.integrations.starts import in_certified_set, sample_certified_starts
from safety_filter.integrations.vector import VectorSafetyFilterWrapper
from safety_filter.integrations.wrapper import SafetyFilterWrapper

__all__ = ["SafetyFilterWrapper", "VectorSafetyFilterWrapper", "in_certified_set",
           "sample_certified_starts"]
