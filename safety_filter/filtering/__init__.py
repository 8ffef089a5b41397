"""The batched safety-filter core, with no Gymnasium in it.

* :mod:`~safety_filter.filtering.core`: :class:`SafetyFilter` and the switching rule;
* :mod:`~safety_filter.filtering.smooth`, :mod:`~safety_filter.filtering.barrier`: the other modes;
* :mod:`~safety_filter.filtering.plans`: plan checks (simulate each backup plan as it starts);
* :mod:`~safety_filter.filtering.lookahead`: the step model (controls, look-ahead, worst
  disturbance corner, safe action);
* :mod:`~safety_filter.filtering.levels`: the level a filter switches at, from a certificate and
  its band;
* :mod:`~safety_filter.filtering.info`: :class:`FilterInfo`, the per-row record of a batch;
* :mod:`~safety_filter.filtering.projection`: exact projection onto a half-space within a box.
"""

from safety_filter.filtering.core import MODES, SafetyFilter
from safety_filter.filtering.info import FilterInfo
from safety_filter.filtering.levels import delta_from_certificate, filter_levels

__all__ = ["MODES", "FilterInfo", "SafetyFilter", "delta_from_certificate", "filter_levels"]
