"""The map between an env's actions in ``[-1, 1]^m`` and its system's controls, both ways."""

from __future__ import annotations

import numpy as np

from hj_envs.system import ControlAffineSystem

__all__ = ["action_to_control", "control_to_action"]


def action_to_control(system: ControlAffineSystem, action: np.ndarray) -> np.ndarray:
    """Map actions in ``[-1, 1]^m`` affinely onto the control set's bounding box (then project onto
    the set, for non-box sets). Works on ``[m]`` and ``[N, m]``."""
    lo, hi = (np.asarray(b) for b in system.control_set.bounds)
    a = np.clip(action, -1.0, 1.0)
    u = lo + 0.5 * (a + 1.0) * (hi - lo)
    return system.control_set.project(u)


def control_to_action(system: ControlAffineSystem, control: np.ndarray) -> np.ndarray:
    """The inverse of :func:`action_to_control` on the control set's bounding box: the action
    ``clip(2 (u - lo) / (hi - lo) - 1, -1, 1)`` (float32) of a control ``u``. Works on ``[m]``
    and ``[N, m]``; a control beyond the box saturates at the action bounds."""
    lo, hi = (np.asarray(b, dtype=np.float64) for b in system.control_set.bounds)
    a = 2.0 * (np.asarray(control, dtype=np.float64) - lo) / (hi - lo) - 1.0
    return np.clip(a, -1.0, 1.0).astype(np.float32)
