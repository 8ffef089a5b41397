"""Sound bounds on the target function along every admissible trajectory (for early exits).

A rollout may stop a trajectory as soon as its outcome is decided whatever the inputs do: when ``l``
can no longer reach 0 in the time left (a lower bound above 0), or when ``l`` must reach 0 (an upper
bound on ``min_k l(x_k)`` below 0). The bounds here hold for *any* input signal in the admissible
sets, so they hold under whatever policy a rollout runs.

* The rate bound: ``l(x(s)) >= l(x_0) - c s`` when ``|dl/dt| <= c`` (``system.target_rate_bound``).
* The heading bound for Dubins-type vehicles (``p' = v e(theta)``, ``|theta'| <= omega``,
  ``e(theta) = (cos theta, sin theta)``). Since ``|e(theta(s)) - e(theta_0)| = 2 |sin(dtheta / 2)|
  <= min(2, omega s)``,

      p(s) = p_0 + v s e(theta_0) + eps(s),   |eps(s)| <= v Phi(s),   Phi(s) = int_0^s min(2, omega r) dr,

  so a vehicle stays near the straight line it is heading along. For a relative position
  ``a = p_i - p_j`` (or ``a = p - c`` for a fixed obstacle at ``c``) moving along ``w`` with drift
  allowance ``c_d Phi`` (``c_d = 2 v`` for two cars, ``v`` for one):

      ||a(s)|| >= ||a_0 + s w|| - c_d Phi(s)      and      ||a(s)|| <= ||a_0 + s w|| + c_d Phi(s).

Discrete trajectories. With the input held over a step, the Euler increment of ``p`` over step ``m``
uses ``e(theta_m)`` and the RK4 increment averages ``e`` at headings within ``omega dt`` of
``theta_m``; both deviate from ``e(theta_0)`` by at most ``min(2, omega (m + 1) dt)``. Summing over
the first ``k`` steps, ``dt sum_{m<k} min(2, omega (m+1) dt) <= Phi((k + 1) dt)`` (a right Riemann sum
of an increasing function), so ``Phi(s + dt)`` at ``s = k dt`` covers both integrators.

The lower bound splits ``[0, t]`` into ``pieces`` intervals ``[s_q, s_{q+1}]`` and takes, on each,
``min_{s in [s_q, s_{q+1}]} ||a_0 + s w|| - c_d Phi(s_{q+1} + dt)`` (``Phi`` is increasing); the
minimum over pieces bounds ``min_k ||a_k||`` from below, since the pieces cover every step time.
The upper bound evaluates ``||a_0 + k dt w|| + c_d Phi((k + 1) dt)`` at the two steps next to the
straight-line minimiser: some step of every trajectory is at least that close.

* The ballistic bound for a point mass with bounded thrust (``p'' = c - g e_y``, ``|c| <= A``):
  with the input held over each step, the Euler and RK4 steps give
  ``p_k = p_0 + s v_0 - g e_y s^2 / 2 + e_k`` at ``s = k dt`` with ``|e_k| <= A s^2 / 2 + g s dt / 2``
  (RK4 integrates the held thrust's velocity exactly up to the stage average, bounded by
  ``A dt`` per step, and gravity exactly; Euler's double sum is ``(s^2 - s dt) / 2``). For a box
  target ``l = max(|p_x| - W, p_y - H)`` each coordinate then lies within that radius of the
  ballistic path; see :func:`ballistic_box_bounds`.
"""

from __future__ import annotations

import torch

__all__ = ["ballistic_box_bounds", "heading_drift", "inverse_or_zero", "min_norm_on_segment",
           "straight_line_bounds"]

#: intervals of the piecewise lower bound (more: tighter and a little more element-wise work)
DEFAULT_PIECES = 8


def heading_drift(t, omega: float):
    """``Phi(t) = int_0^t min(2, omega r) dr`` (``t >= 0``; float or tensor).

    ``omega t^2 / 2`` up to the knee ``t = 2 / omega``, then ``2 t - 2 / omega``.
    """
    knee = 2.0 / omega
    if isinstance(t, torch.Tensor):
        q = t.clamp(0.0, knee)
        return 0.5 * omega * q * q + 2.0 * (t - knee).clamp_min(0.0)
    q = min(max(float(t), 0.0), knee)
    return 0.5 * omega * q * q + 2.0 * max(float(t) - knee, 0.0)


def inverse_or_zero(d: torch.Tensor) -> torch.Tensor:
    """``1 / d`` where ``d > 0``, else 0 (no inf or NaN, also in gradients)."""
    pos = d > 0
    return torch.where(pos, 1.0 / torch.where(pos, d, torch.ones_like(d)), torch.zeros_like(d))


def min_norm_on_segment(ax: torch.Tensor, ay: torch.Tensor, wx: torch.Tensor, wy: torch.Tensor,
                        t: float) -> torch.Tensor:
    """``min_{s in [0, t]} ||a + s w||`` for 2-vectors given by broadcastable columns.

    The minimiser of the convex quadratic ``||a + s w||^2`` is ``s* = -<a, w> / ||w||^2`` clamped to
    ``[0, t]`` (``s* = 0`` when ``w = 0``).
    """
    s = _clamped_minimiser(ax, ay, wx, wy, t)
    return torch.hypot(ax + s * wx, ay + s * wy)


def _clamped_minimiser(ax, ay, wx, wy, t: float):
    s = -(ax * wx + ay * wy) * inverse_or_zero(wx * wx + wy * wy)
    return s.clamp(0.0, max(float(t), 0.0))


def straight_line_bounds(
    ax: torch.Tensor, ay: torch.Tensor, wx: torch.Tensor, wy: torch.Tensor, *,
    drift_scale: float, omega: float, time_left: float, dt: float, pieces: int = DEFAULT_PIECES,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounds on ``min_k ||a_k||`` over the steps ``k dt <= time_left`` of every admissible trajectory.

    ``a_k = a_0 + k dt w + eps_k`` with ``|eps_k| <= drift_scale * Phi((k + 1) dt)`` (module
    docstring). Inputs are broadcastable columns (e.g. ``[pairs, B]``); ``drift_scale`` must also
    bound ``|w|`` and the speed of ``||a||`` (true for ``v`` and one vehicle, ``2 v`` and a pair).

    Returns ``(lower, upper)`` of the broadcast shape: ``lower <= min_k ||a_k|| <= upper``. The lower
    bound is the larger of the rate bound ``||a_0|| - drift_scale * time_left`` and the piecewise
    heading bound.
    """
    t = max(float(time_left), 0.0)
    c = float(drift_scale)
    rate = torch.hypot(ax, ay) - c * t
    # piecewise heading bound over [0, t], the pieces stacked on a new leading dim
    p = max(int(pieces), 1)
    h = t / p
    starts = torch.arange(p, dtype=ax.dtype, device=ax.device) * h
    shape = (p,) + (1,) * max(ax.dim(), wx.dim())
    starts = starts.reshape(shape)
    drift = c * heading_drift(starts + (h + dt), omega)
    near = min_norm_on_segment(ax + starts * wx, ay + starts * wy, wx, wy, h) - drift
    lower = torch.maximum(rate, near.amin(0))
    # upper bound at the steps next to the straight-line minimiser
    k_left = round(t / dt)
    k0 = torch.floor(_clamped_minimiser(ax, ay, wx, wy, t) / dt)
    upper = None
    for k in (k0, k0 + 1):
        s = k.clamp(0, k_left) * dt
        u = torch.hypot(ax + s * wx, ay + s * wy) + c * heading_drift(s + dt, omega)
        upper = u if upper is None else torch.minimum(upper, u)
    return lower, upper


def _min_abs_linear(a: torch.Tensor, b: torch.Tensor, s0: torch.Tensor, s1: torch.Tensor
                    ) -> torch.Tensor:
    """``min_{s in [s0, s1]} |a + b s|`` (0 when the line crosses 0 inside the interval)."""
    lo, hi = a + b * s0, a + b * s1
    crosses = (lo * hi) <= 0
    return torch.where(crosses, torch.zeros_like(lo), torch.minimum(lo.abs(), hi.abs()))


def ballistic_box_bounds(
    px: torch.Tensor, py: torch.Tensor, vx: torch.Tensor, vy: torch.Tensor, *,
    thrust: float, gravity: float, half_width: float, height: float, time_left: float,
    dt: float, pieces: int = DEFAULT_PIECES,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounds on ``min_k max(|p_x| - W, p_y - H)`` over the steps ``k dt <= time_left`` of every
    trajectory of ``p'' = c - g e_y`` with ``|c| <= thrust`` (module docstring); columns ``[B]``.

    Lower: ``[0, t]`` split into ``pieces``; on ``[s_q, s_{q+1}]`` the radius is at most
    ``r_{q+1} = A s_{q+1}^2 / 2 + g s_{q+1} dt / 2``, ``|p_x0 + v_x0 s|`` is at least its minimum over
    the piece and the concave ``p_y0 + v_y0 s - g s^2 / 2`` at least its smaller end value.
    Upper: the same expression with ``+ r`` at the step times nearest the piece ends.
    """
    t = max(float(time_left), 0.0)
    p = max(int(pieces), 1)
    A, g = float(thrust), float(gravity)
    k_left = round(t / dt)
    # piece ends snapped to whole steps (they still cover every step time in [0, t])
    ends = sorted({round(k_left * q / p) for q in range(p + 1)})
    times = torch.tensor([k * dt for k in ends], dtype=px.dtype, device=px.device).unsqueeze(-1)
    radius = 0.5 * A * times * times + 0.5 * g * times * dt  # [P+1, 1]
    cy = py + vy * times - 0.5 * g * times * times  # [P+1, B]
    s0, s1 = times[:-1], times[1:]
    x_near = _min_abs_linear(px, vx, s0, s1)  # [P, B]
    y_low = torch.minimum(cy[:-1], cy[1:])
    r1 = radius[1:]
    piece = torch.maximum(x_near - r1 - half_width, y_low - r1 - height)
    lower = piece.amin(0) if piece.shape[0] else \
        torch.maximum(px.abs() - half_width, py - height)
    cx = px + vx * times
    upper = torch.maximum(cx.abs() + radius - half_width, cy + radius - height).amin(0)
    return lower, upper
