"""The per-row record of one filtered batch (:class:`FilterInfo`)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["FilterInfo"]


@dataclass
class FilterInfo:
    """Per-row outcome of :meth:`SafetyFilter.filter` (all tensors on the states' device).

    * ``active``: ``[B]`` bool, the filter replaced the agent's action;
    * ``lookahead_value``: ``[B]``, ``V`` at the state the agent's action leads to (value dtype;
      smooth and barrier modes: the state the corrected action leads to, where it was applied);
    * ``backup_tau``: ``[B]`` float64, the ``tau`` of the backup control, NaN where it was not
      applied;
    * ``agent_action``: ``[B, m]`` float32, the agent's action as given (not clipped);
    * ``applied_action``: ``[B, m]`` float32, the action to send to the env;
    * ``plan_elapsed``: ``[B]`` float64, time into each row's backup plan after this step, NaN for
      rows without a plan (pass it back on the next call);
    * ``fallback``: ``[B]`` bool, the backup control (the switching rule's optimal control) was
      applied; in ``"switch"`` mode the same as ``active``; in ``"smooth"`` mode the changed rows
      where no passing correction no larger than the backup's change was found; in ``"barrier"``
      mode the rows whose barrier condition no action in the box met (``infeasible``) or whose
      projected action failed the look-ahead check;
    * ``infeasible``: ``[B]`` bool, ``"barrier"`` only: no action in the box meets the barrier
      condition (all False in the other modes);
    * ``restarted``: ``[B]`` bool, avoid: the row's backup plan had run its full horizon and
      restarted from the current state, which lies in the certified set (module docstring);
    * ``expired``: ``[B]`` bool, avoid: the row's plan has run its full horizon and the current
      state is outside the certified set: the backup control applied (``tau = T``) carries no
      guarantee;
    * ``rescued``: ``[B]`` bool, with plan checks (``plan_check > 0``): the plan that would have
      started here failed its simulation, and the applied action is the first rescue candidate
      whose next state's plan passes it (:meth:`SafetyFilter.check_plans`);
    * ``plan_unsafe``: ``[B]`` bool, with plan checks: the plan failed its simulation and no
      rescue candidate passed; the backup applied is a best effort.

    ``active`` is ``True`` wherever the filter changed the agent's action: the backup in
    ``"switch"`` mode; the correction or the backup in ``"smooth"`` mode (the same rows as switch
    mode on the same inputs); the projection or the backup in ``"barrier"`` mode.
    """

    active: torch.Tensor
    lookahead_value: torch.Tensor
    backup_tau: torch.Tensor
    agent_action: torch.Tensor
    applied_action: torch.Tensor
    plan_elapsed: torch.Tensor
    fallback: torch.Tensor
    infeasible: torch.Tensor
    restarted: torch.Tensor
    expired: torch.Tensor
    rescued: torch.Tensor | None = None
    plan_unsafe: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.rescued is None:
            self.rescued = torch.zeros_like(self.active)
        if self.plan_unsafe is None:
            self.plan_unsafe = torch.zeros_like(self.active)
