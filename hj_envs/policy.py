"""The value-induced policy with a nominal stabiliser (:meth:`ControlAffineSystem.policy_control`).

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

import torch

__all__ = ["value_policy_control"]


def value_policy_control(system, x: torch.Tensor, value: torch.Tensor, p: torch.Tensor
                         ) -> torch.Tensor:
    """The rule of the module docstring for ``system`` (which sets ``nominal_level``): states
    ``x [B, n]``, values ``V(x, tau) [B]``, gradients ``p = grad_x V [B, n]`` -> ``[B, m]``."""
    if system.mode != "avoid":
        raise ValueError(f"{system.name}: a nominal stabiliser is for avoid systems")
    u_star = system.optimal_control(x, p)
    u_nom = system.nominal_control(x).to(u_star.dtype)
    margin = value - system.nominal_level
    keep = margin > 0
    if system.nominal_rate is not None:
        d = system.optimal_disturbance(x, p)
        rate = (p * system.dynamics(x, u_nom, d)).sum(-1)
        keep = keep & (rate >= -system.nominal_rate * margin)
    return torch.where(keep.reshape(-1, *([1] * (u_star.ndim - 1))), u_nom, u_star)
