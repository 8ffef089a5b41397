"""Cart-pole, 4-D: Gymnasium's CartPole-v1 with a continuous, bounded force (avoid mode).

The physics are those of Gymnasium's ``CartPole-v1`` (``gymnasium/envs/classic_control/
cartpole.py``, after Florian's "Correct equations for the dynamics of the cart-pole system"): a
cart of mass ``m_c`` on a frictionless track, a uniform pole of mass ``m_p`` and half-length
``l`` hinged on it, gravity ``g``, a horizontal force ``F`` on the cart. With ``M = m_c + m_p``,
``s = sin(theta)``, ``c = cos(theta)``, Gymnasium computes

    temp       = (F + m_p l theta_dot^2 s) / M
    theta_ddot = (g s - c temp) / (l (4/3 - m_p c^2 / M))
    x_ddot     = temp - m_p l theta_ddot c / M

(``theta`` is the pole's angle from upright, positive clockwise, i.e. towards ``+x``). Both
accelerations are affine in ``F``. Multiplying the numerator and the denominator of
``theta_ddot`` by ``3 M``, substituting it into ``x_ddot`` and collecting the terms without and
with ``F`` gives, with ``Delta(theta) = 4 M - 3 m_p c^2`` (``>= 4 m_c + m_p > 0``, so nothing is
singular),

    x_ddot     = m_p s (4 l theta_dot^2 - 3 g c) / Delta        +  4 / Delta          * F
    theta_ddot = 3 s (M g - m_p l theta_dot^2 c) / (l Delta)    -  3 c / (l Delta)    * F

so the system is ``x' = f(x) + G(x) u`` with state ``(x, x_dot, theta, theta_dot)``, control the
force ``u = F in [-F_max, F_max]`` and

    f(x) = (x_dot, m_p s (4 l theta_dot^2 - 3 g c) / Delta,
            theta_dot, 3 s (M g - m_p l theta_dot^2 c) / (l Delta)),
    G(x) = (0, 4 / Delta, 0, -3 c / (l Delta))^T.

``tests/test_cartpole.py`` compares one Euler step of ``f + G u`` with Gymnasium's own
``CartPoleEnv.step`` at random states and forces (agreement to 1e-12). Gymnasium's discrete
action is ``F = +-force_mag = +-10``; here the force is any value in ``[-10, 10]``. Defaults are
Gymnasium's: ``g = 9.8``, ``m_c = 1.0``, ``m_p = 0.1``, ``l = 0.5``, ``F_max = 10``.

Failure (the target, avoid mode) is Gymnasium's termination: ``|x| > 2.4`` (the cart leaves the
track) or ``|theta| > 12 deg``. The target function is the smaller of the two margins, each
normalised by its threshold,

    l(x) = min(1 - |x| / x_threshold, 1 - |theta| / theta_threshold),

continuous and piecewise linear, ``1`` at the centre upright, ``> 0`` strictly inside both
thresholds and ``<= 0`` on and beyond either (the threshold itself counts as failed; Gymnasium
ends an episode strictly beyond it, a measure-zero difference). Normalising puts the two
margins on one scale (the whole half-track and the whole 12 degrees both count 1), and ``l``
spans ``[-0.43, 1]`` over the domain (DeepReach-friendly magnitudes).

Domain: ``x in [-3, 3]`` and ``theta in [-0.3, 0.3]`` rad (about 17 deg) -- the failure
thresholds plus a margin of failed states for the grid and the training to sample -- and the
velocity box ``x_dot in [-x_dot_max, x_dot_max]``, ``theta_dot in [-theta_dot_max,
theta_dot_max]`` (defaults 7 m/s and 5 rad/s). The velocity bounds only delimit where states are
sampled: the exits (:attr:`exit_dims`) are ``x`` and ``theta``, the physical limits. The box is
sized so the safe set at the horizon (the complement of the BRT) lies well inside it: on the
31^4 grid below, at ``T = 1.5`` the safe nodes span ``|x_dot| <= 5.6`` and ``|theta_dot| <=
3.33`` (spacings 0.47 and 0.33), and no node on a velocity face is safe, so the grid's boundary
extrapolation does not reach the safe set. (A first 21^4 probe with the box ``(5, 5)`` had safe
nodes on the ``x_dot`` faces, hence 7.)

Horizon ``T = 1.5`` s (75 env steps at Gymnasium's ``dt = 0.02``). The pole's part of the BRT
settles within a quarter second (the safe ``theta_dot`` span is ``+-3.33`` from ``tau = 0.25``
on); the cart's part is slower: the safe ``x_dot`` span stays the whole box up to ``tau = 0.75``
and shrinks to ``+-5.6`` by 1.5 s, once the track's length has come into play. Past 1.5 s the
tube grows slowly (31^4 BRT node fraction by ``tau``: 0.8187 at 0.25, 0.8562 at 0.5, 0.9114 at
1.0, 0.9209 at 1.25, 0.9255 at 1.5; a 21^4 probe gained 0.8% of its nodes from 1.5 s to 3 s),
while the grid's cost and DeepReach's training difficulty grow with ``T``.

Ground truth (``hj_envs.ground_truth``, hj_reachability), measured with ``nice -n 5`` on the
project's 2-core machine while it ran two other jobs:

    hjr ground-truth cartpole --grid 31 --times 7 --out runs/cartpole-gt.npz   # the reference
        12.6 min wall, 447 s CPU (59% of a core), BRT node fraction 0.9255, 16 MB
    hjr ground-truth cartpole --grid 25 --times 7 --out runs/cartpole-gt25.npz  # quick
        3.1 min wall, 127 s CPU, BRT node fraction 0.9306

The cost is set by the time step (CFL): ``theta_dot`` up to 5 rad/s across theta cells of
0.02 rad gives ``dt ~ 0.002`` s, about 720 steps for 1.5 s at 31^4. The two grids agree on the
BRT at ``T`` (IoU 0.994 over 400k uniform states) less well on its complement, the safe set
(IoU 0.938, 7% of the domain): the grid's own resolution error, which a comparison of a learned
safe set against it inherits. Deep inside the BRT the grid's values reach -50 (the boundary
extrapolation of states that leave the domain); their sign is right, their magnitude is not a
reference.
"""

from __future__ import annotations

import math

from hj_envs.sets import Box
from hj_envs.system import ControlAffineSystem

__all__ = ["CartPole", "LQR_GAIN", "NOMINAL_GAIN", "NOMINAL_LEVEL", "NOMINAL_RATE",
           "THETA_THRESHOLD"]

#: Gymnasium's pole-angle failure threshold, 12 degrees in radians (``12 * 2 * pi / 360``)
THETA_THRESHOLD = 12 * 2 * math.pi / 360
#: the stabiliser's gain ``K`` on ``(x, x_dot, theta, theta_dot)``: ``F = -K x``, saturated at
#: ``+-force_max`` (an LQR of the upright linearisation with Gymnasium's parameters)
LQR_GAIN = (-10.0, -12.138, -78.073, -18.677)
#: the value policy's stabiliser gain (default of :attr:`CartPole.nominal_gain`): the LQR of the
#: same linearisation with ``Q = diag(1, 10, 10, 10)``, ``R = 0.1``. It weighs the velocities
#: more and the cart's position less than :data:`LQR_GAIN` (the task's tracker), so it brakes a
#: cart running at the track's end hard enough while the pole swings back. On 40,000 states of a
#: refined network's set ``{V > 0.06}`` it cut the policy's failures from 12 to 4 and the largest
#: failing value from 0.488 to 0.162 (``docs/classics.md``)
NOMINAL_GAIN = (-3.162, -12.185, -85.881, -24.215)
#: the defaults of :attr:`~CartPole.nominal_level` and :attr:`~CartPole.nominal_rate`: the value
#: policy is the LQR above the level while it passes the gate (:mod:`hj_envs.policy`)
NOMINAL_LEVEL, NOMINAL_RATE = 0.05, 50.0


class CartPole(ControlAffineSystem):
    """Gymnasium's CartPole-v1 with a continuous force ``u in [-force_max, force_max]`` (module
    docstring: dynamics, target, domain, horizon). Avoid mode only: the pole must stay within
    ``theta_threshold`` of upright and the cart within ``x_threshold`` of the centre."""

    name = "cartpole"
    #: what files written before a parameter existed meant: no stabiliser before the policy had
    #: one, and the tracker's gain before :attr:`nominal_gain` was a parameter
    LEGACY_PARAMS = {"nominal_level": None, "nominal_rate": None, "nominal_gain": LQR_GAIN}
    state_names = ("x", "x_dot", "theta", "theta_dot")
    control_names = ("force",)

    def __init__(
        self,
        gravity: float = 9.8,
        cart_mass: float = 1.0,
        pole_mass: float = 0.1,
        half_length: float = 0.5,
        force_max: float = 10.0,
        x_threshold: float = 2.4,
        theta_threshold: float = THETA_THRESHOLD,
        horizon: float = 1.5,
        x_extent: float = 3.0,
        theta_extent: float = 0.3,
        x_dot_max: float = 7.0,
        theta_dot_max: float = 5.0,
        nominal_level: float | None = NOMINAL_LEVEL,
        nominal_rate: float | None = NOMINAL_RATE,
        nominal_gain: tuple[float, float, float, float] = NOMINAL_GAIN,
    ):
        vals = (gravity, cart_mass, pole_mass, half_length, force_max, x_threshold,
                theta_threshold, x_extent, theta_extent, x_dot_max, theta_dot_max)
        if not all(math.isfinite(v) for v in vals):
            raise ValueError("CartPole: parameters must be finite")
        if gravity <= 0 or cart_mass <= 0 or pole_mass <= 0 or half_length <= 0 or force_max <= 0:
            raise ValueError("CartPole: need gravity, masses, half_length and force_max > 0")
        if not (0 < x_threshold < x_extent and 0 < theta_threshold < theta_extent < math.pi / 2):
            raise ValueError("CartPole: need 0 < x_threshold < x_extent and 0 < theta_threshold "
                             "< theta_extent < pi / 2 (the domain must hold failed states)")
        if x_dot_max <= 0 or theta_dot_max <= 0:
            raise ValueError("CartPole: need x_dot_max, theta_dot_max > 0")
        self.gravity, self.cart_mass, self.pole_mass = float(gravity), float(cart_mass), \
            float(pole_mass)
        self.half_length, self.force_max = float(half_length), float(force_max)
        self.x_threshold, self.theta_threshold = float(x_threshold), float(theta_threshold)
        self.x_extent, self.theta_extent = float(x_extent), float(theta_extent)
        self.x_dot_max, self.theta_dot_max = float(x_dot_max), float(theta_dot_max)
        self.total_mass = self.cart_mass + self.pole_mass
        self._setup(
            mode="avoid",
            horizon=horizon,
            control_set=Box([-self.force_max], [self.force_max]),
            domain=((-self.x_extent, -self.x_dot_max, -self.theta_extent, -self.theta_dot_max),
                    (self.x_extent, self.x_dot_max, self.theta_extent, self.theta_dot_max)),
        )
        self._setup_nominal(nominal_level, nominal_rate, level_max=1.0)  # l <= 1
        gain = tuple(float(k) for k in nominal_gain)
        if len(gain) != 4 or not all(math.isfinite(k) for k in gain):
            raise ValueError(f"CartPole: nominal_gain must be 4 finite numbers, got {nominal_gain!r}")
        self.nominal_gain = gain

    @property
    def exit_dims(self) -> tuple[int, ...]:
        """``x`` and ``theta``: the track and the pole's angle are the physical limits; the
        velocity bounds only delimit where states are sampled and trained."""
        return (0, 2)

    def _delta(self, c):
        return 4.0 * self.total_mass - 3.0 * self.pole_mass * c * c

    def drift(self, s, ops):
        sn, c = ops.sin(s[2]), ops.cos(s[2])
        w2 = s[3] * s[3]
        delta = self._delta(c)
        mp, ln, g = self.pole_mass, self.half_length, self.gravity
        x_acc = mp * sn * (4.0 * ln * w2 - 3.0 * g * c) / delta
        th_acc = 3.0 * sn * (self.total_mass * g - mp * ln * w2 * c) / (ln * delta)
        return [s[1], x_acc, s[3], th_acc]

    def control_matrix(self, s, ops):
        c = ops.cos(s[2])
        delta = self._delta(c)
        return [[0.0], [4.0 / delta], [0.0], [-3.0 * c / (self.half_length * delta)]]

    def nominal_control(self, x):
        """The LQR stabiliser ``F = clip(-K x, -force_max, force_max)``, ``K`` =
        :attr:`nominal_gain`, ``[B, 4] -> [B, 1]``: it balances the pole and brings the cart back
        to the centre."""
        k = x.new_tensor(self.nominal_gain)
        return (-(x @ k)).clamp(-self.force_max, self.force_max)[..., None]

    def target_columns(self, s, ops):
        return ops.minimum(1.0 - ops.abs(s[0]) / self.x_threshold,
                           1.0 - ops.abs(s[2]) / self.theta_threshold)

    def params(self) -> dict:
        return {
            "gravity": self.gravity, "cart_mass": self.cart_mass, "pole_mass": self.pole_mass,
            "half_length": self.half_length, "force_max": self.force_max,
            "x_threshold": self.x_threshold, "theta_threshold": self.theta_threshold,
            "horizon": self.horizon, "x_extent": self.x_extent,
            "theta_extent": self.theta_extent, "x_dot_max": self.x_dot_max,
            "theta_dot_max": self.theta_dot_max, "nominal_level": self.nominal_level,
            "nominal_rate": self.nominal_rate, "nominal_gain": list(self.nominal_gain),
        }
