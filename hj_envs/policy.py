"""The value-induced policy with a nominal stabiliser (``ControlAffineSystem.policy_control``).

The paper's policy is ``u*(x, tau) = argmax_u <grad V(x, tau), G(x) u>`` (avoid), so it is only
as good as the sign of the switching function ``G^T grad V``. Where a state has margin in the
directions the control moves, that function is zero in truth and noise in a network: a cart-pole
near upright has ``V(x, T) = l(x)``, which does not depend on the velocities the force acts on,
and a hovering quadrotor's value is flat in its attitude. On an unstable plant a noisy bang-bang
control tips it over. A system with a stabiliser ``u_n = nominal_control(x)`` (the cart-pole's
LQR, the quadrotor's hover hold) sets :attr:`~hj_envs.system.ControlAffineSystem.nominal_level`
``kappa`` and, optionally, :attr:`~hj_envs.system.ControlAffineSystem.nominal_rate` ``gamma``;
its policy is then

    u(x, tau) = u_n                    if  V(x, tau) > kappa  and
                                           <grad V, f(x, u_n, d*)> >= -gamma (V(x, tau) - kappa),
                u*(x, grad V(x, tau))  otherwise,

with ``d*`` the value's worst-case disturbance (none on a system without one). The stabiliser
acts while it keeps the value above ``kappa`` and does not make it fall faster than the rate
``gamma`` allows (a control-barrier condition on ``V``; no such gate when ``gamma`` is None);
the value's control takes over where the margin runs out or the stabiliser would spend it too
fast. Why the gate: on the cart-pole the LQR can lose 0.3 of value in 0.1 s (a cart running at
the track's end while the pole swings back), so a level alone hands over too late
(``docs/classics.md`` has the measurements).

The scenario guarantee holds for any fixed policy, so a certificate for this one is as sound as
one for ``u*``. The level and the rate are system parameters, so a certificate (which records the
system's parameters) names the policy it was verified for, and an audit or a filter rebuilt from
it applies the same one.
"""

from __future__ import annotations

import math

import torch

from hj_envs.ops import stack_columns

__all__ = ["StabilisedPolicy"]


class StabilisedPolicy:
    """The policy part of :class:`~hj_envs.system.ControlAffineSystem` (a base class of it):
    :meth:`policy_control` and the stabiliser it may hand over to (module docstring)."""

    #: the level ``kappa`` above which the value's policy may hand over to
    #: :meth:`nominal_control` (None: ``u*`` everywhere), and the gate's rate ``gamma`` (None:
    #: no gate); a system with a stabiliser sets both with :meth:`_setup_nominal`
    nominal_level: float | None = None
    nominal_rate: float | None = None
    #: parameters that set only the policy (a system's stabiliser and its gate): two systems that
    #: differ in these have the same value function (``same_dynamics_as``)
    POLICY_PARAMS: tuple[str, ...] = ("nominal_level", "nominal_rate", "nominal_gain")

    def _setup_nominal(self, level: float | None, rate: float | None,
                       level_max: float = math.inf) -> None:
        """Set :attr:`nominal_level` (None or finite in ``[0, level_max)``) and
        :attr:`nominal_rate` (None or finite ``> 0``), after ``_setup`` (avoid systems only)."""
        name = type(self).__name__
        if level is not None and not (math.isfinite(level) and 0 <= level < level_max):
            raise ValueError(f"{name}: nominal_level must be None or in [0, {level_max:g}), got "
                             f"{level!r}")
        if rate is not None and not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"{name}: nominal_rate must be None or finite and > 0, got {rate!r}")
        if level is not None and self.mode != "avoid":
            raise ValueError(f"{name}: a nominal stabiliser is for avoid systems")
        self.nominal_level = None if level is None else float(level)
        self.nominal_rate = None if rate is None else float(rate)

    def nominal_control(self, x: torch.Tensor) -> torch.Tensor:
        """A nominal stabiliser ``[B, n] -> [B, m]`` (admissible controls), for systems that set
        :attr:`nominal_level`; the base class has none."""
        raise NotImplementedError(f"{type(self).__name__} has no nominal controller")

    def policy_control(self, x: torch.Tensor, value: torch.Tensor, p: torch.Tensor
                       ) -> torch.Tensor:
        """The value-induced policy's control, ``[B, n], [B], [B, n] -> [B, m]``, the one every
        rollout, certificate, audit and filter backup applies: ``optimal_control`` unless the
        system has a nominal stabiliser, the rule of the module docstring then (values
        ``V(x, tau)``, gradients ``p = grad_x V``)."""
        if self.nominal_level is None:
            return self.optimal_control(x, p)
        self._check(x)
        self._check(p, "p")
        # one pass over f, G and E: <p, f + G u + E d> = p.f + (G^T p).u + (E^T p).d
        p_f, pG, pE = self._input_directions(x, p)
        pG = stack_columns(pG, x)
        u_star = self.control_set.extreme_point(self.sign * pG)  # optimal_control(x, p)
        u_nom = self.nominal_control(x).to(u_star.dtype)
        margin = value - self.nominal_level
        keep = margin > 0
        if self.nominal_rate is not None:
            rate = p_f + (pG * u_nom).sum(-1)
            if pE is not None:  # the disturbance's best response, optimal_disturbance(x, p)
                pE = stack_columns(pE, x)
                rate = rate + (pE * self.disturbance_set.extreme_point(-self.sign * pE)).sum(-1)
            keep = keep & (rate >= -self.nominal_rate * margin)
        return torch.where(keep.reshape(-1, *([1] * (u_star.ndim - 1))), u_nom, u_star)
