"""Planar quadrotor, 6-D: safe-control-gym's ``quadrotor_2D`` (a Crazyflie 2.0) avoiding the
ground, the ceiling and a disk obstacle, with an optional bounded wind.

Dynamics (safe-control-gym, ``safe_control_gym/envs/gym_pybullet_drones/quadrotor.py``, the
symbolic 2-D model): the quadrotor flies in the vertical ``x-z`` plane with pitch ``theta``
(positive tilts the thrust towards ``+x``) and two rotor thrusts ``T1, T2 in [T_min, T_max]``,

    x'  = vx,   z'  = vz,   theta' = omega,
    vx' = sin(theta) (T1 + T2) / m + d_x,
    vz' = cos(theta) (T1 + T2) / m - g + d_z,
    omega' = L (T2 - T1) / (I_yy sqrt(2)),

so ``x' = f(x) + G(x) u + E d`` with ``u = (T1, T2)``,

    f(x) = (vx, vz, omega, 0, -g, 0),
    G(x) = rows (0, 0), (0, 0), (0, 0), (s/m, s/m), (c/m, c/m), (-k, k),   k = L / (I_yy sqrt 2),
    E    = rows 0, 0, 0, (1, 0), (0, 1), 0

(``s = sin(theta)``, ``c = cos(theta)``). The state is ordered ``(x, z, theta, vx, vz, omega)``
(positions, pitch, then their rates; safe-control-gym orders it ``(x, x_dot, z, z_dot, theta,
theta_dot)``). Parameters are safe-control-gym's Crazyflie (``cf2x.urdf`` and
``base_aviary.py``): ``m = 0.027`` kg, arm ``L = 0.0397`` m, ``I_yy = 1.4e-5`` kg m^2, ``g = 9.8``
m/s^2, so ``k = 2005`` rad/s^2 per newton of thrust difference.

Thrust range. The default is safe-control-gym's normalised RL action space
(``normalized_rl_action_space=True``): ``T_i = (1 + 0.1 a_i) m g / 2`` for ``a_i in [-1, 1]``,
i.e. each rotor within 10% of hover, ``T_i in [0.1191, 0.1455]`` N. The pitch authority is then
``k * 0.2 * m g / 2 = 53`` rad/s^2 (the rocket's is 75) and the vertical one ``+-0.98`` m/s^2
upright. The motors' full range, ``thrust_min = 0`` and ``thrust_max = 2.25 m g / 2 = 0.2977``
N (thrust-to-weight 2.25), is a parameter away, but it gives 597 rad/s^2 of pitch authority:
the Hamiltonian carries ``597 |dV/domega|``, the training drives ``dV/domega`` to noise, and
the value's bang-bang policy spins the airframe. A 6-D tube-form network trained on that range
(8,000 steps, the cpu preset) failed 2,428 of 2,463 pilot rollouts from its learned safe set,
its pitch rate running out to 30 rad/s within 0.3 s.

Wind (``wind > 0``): a bounded acceleration ``d = (d_x, d_z)``, ``|d_i| <= wind`` (m/s^2), on the
velocities -- a gust pushing the airframe, safe-control-gym's "dynamics" disturbance (a force on
the centre of mass, here divided by the mass). The control maximises the Hamiltonian and the wind
minimises it (avoid mode): the value is safe against every admissible gust.

Failure (the target, avoid mode): the ground ``z <= z_ground``, the ceiling ``z >= z_ceiling`` and
the obstacle disk ``||(x, z) - (ox, oz)|| <= r``; the target function is the smallest margin, in
metres,

    l(x) = min(z - z_ground, z_ceiling - z, ||(x, z) - (ox, oz)|| - r).

Defaults: ground 0, ceiling 2 (safe-control-gym's ``z_threshold``), obstacle centre ``(0, 1)``
radius 0.3. Domain: ``x in [-2, 2]`` (safe-control-gym's ``x_threshold``) and ``z in [-0.2,
2.2]`` (the two flight limits plus a band of failed states to sample), and the sampling box
``theta in [-theta_max, theta_max]`` (default pi/2: beyond it a rotor pair within 10% of hover
cannot hold the altitude, let alone recover it), ``vx, vz in [-v_max, v_max]`` (default 2
m/s) and ``omega in [-omega_max, omega_max]`` (default 6 rad/s). The exits (:attr:`exit_dims`)
are ``x`` and ``z``: leaving the side of the room ends an episode, the other bounds only delimit
where states are sampled and trained. Horizon ``T = 1`` s.
"""

from __future__ import annotations

import math

import torch

from hj_envs.sets import Box
from hj_envs.system import ControlAffineSystem

__all__ = ["CRAZYFLIE", "HOVER_GAINS", "NOMINAL_LEVEL", "NOMINAL_RATE", "NORMALIZED_RANGE",
           "PlanarQuadrotor"]

#: safe-control-gym's Crazyflie 2.0 (``cf2x.urdf``; ``base_aviary.py`` for g and the thrust ratio)
CRAZYFLIE = {"mass": 0.027, "arm": 0.0397, "inertia": 1.4e-5, "gravity": 9.8,
             "thrust_to_weight": 2.25}
#: safe-control-gym's normalised RL action space: each rotor within this fraction of hover
NORMALIZED_RANGE = 0.1
#: the hover stabiliser's gains (:meth:`PlanarQuadrotor.nominal_control`): velocity damping
#: ``k_v`` (1/s), the accelerations it asks for at most (m/s^2, horizontal and vertical), and the
#: attitude loop ``(k_theta, k_omega)`` (1/s^2, 1/s: 10 rad/s, critically damped)
HOVER_GAINS = {"k_v": 2.5, "max_accel": (2.0, 0.8), "attitude": (100.0, 20.0)}
#: the defaults of :attr:`~PlanarQuadrotor.nominal_level` (metres of margin) and
#: :attr:`~PlanarQuadrotor.nominal_rate` (:mod:`hj_envs.policy`): the level-only rule (the
#: stabiliser wherever ``V > 0.05``, no rate gate), the rule the shipped models certify
#: (``quadrotor2d``, 2026-12-22; the gated rule ``nominal_rate = 20`` was the default before)
NOMINAL_LEVEL, NOMINAL_RATE = 0.05, None


class PlanarQuadrotor(ControlAffineSystem):
    """safe-control-gym's planar quadrotor in avoid mode (module docstring: dynamics, wind,
    target, domain). The thrusts default to within 10% of hover (safe-control-gym's normalised
    RL action space); ``thrust_min=0, thrust_max=2.25 m g / 2`` is the motors' full range."""

    name = "quadrotor2d"
    state_names = ("x", "z", "theta", "vx", "vz", "omega")
    control_names = ("T1", "T2")

    def __init__(
        self,
        mass: float = CRAZYFLIE["mass"],
        arm: float = CRAZYFLIE["arm"],
        inertia: float = CRAZYFLIE["inertia"],
        gravity: float = CRAZYFLIE["gravity"],
        thrust_min: float | None = None,
        thrust_max: float | None = None,
        wind: float = 0.0,
        ground: float = 0.0,
        ceiling: float = 2.0,
        obstacle: tuple[float, float] = (0.0, 1.0),
        obstacle_radius: float = 0.3,
        x_extent: float = 2.0,
        z_margin: float = 0.2,
        theta_max: float = math.pi / 2,
        v_max: float = 2.0,
        omega_max: float = 6.0,
        horizon: float = 1.0,
        nominal_level: float | None = NOMINAL_LEVEL,
        nominal_rate: float | None = NOMINAL_RATE,
    ):
        hover = mass * gravity / 2.0
        thrust_min = (1.0 - NORMALIZED_RANGE) * hover if thrust_min is None else thrust_min
        thrust_max = (1.0 + NORMALIZED_RANGE) * hover if thrust_max is None else thrust_max
        obstacle = tuple(float(v) for v in obstacle)
        vals = (mass, arm, inertia, gravity, thrust_min, thrust_max, wind, ground, ceiling,
                *obstacle, obstacle_radius, x_extent, z_margin, theta_max, v_max, omega_max)
        if len(obstacle) != 2 or not all(math.isfinite(v) for v in vals):
            raise ValueError("PlanarQuadrotor: parameters must be finite and obstacle a pair "
                             "(ox, oz)")
        if min(mass, arm, inertia, gravity, obstacle_radius, x_extent, v_max, omega_max,
               theta_max) <= 0:
            raise ValueError("PlanarQuadrotor: need mass, arm, inertia, gravity, "
                             "obstacle_radius, x_extent, theta_max, v_max, omega_max > 0")
        if not 0.0 <= thrust_min < thrust_max:
            raise ValueError(f"PlanarQuadrotor: need 0 <= thrust_min < thrust_max, got "
                             f"[{thrust_min}, {thrust_max}]")
        if not 2.0 * thrust_max > mass * gravity:
            raise ValueError(f"PlanarQuadrotor: the two rotors cannot lift the airframe "
                             f"(2 thrust_max = {2 * thrust_max} <= m g = {mass * gravity})")
        if wind < 0 or z_margin < 0 or not ceiling > ground:
            raise ValueError("PlanarQuadrotor: need wind >= 0, z_margin >= 0, ceiling > ground")
        self.mass, self.arm, self.inertia, self.gravity = (float(mass), float(arm),
                                                           float(inertia), float(gravity))
        self.thrust_min, self.thrust_max = float(thrust_min), float(thrust_max)
        self.wind, self.theta_max = float(wind), float(theta_max)
        self.ground, self.ceiling = float(ground), float(ceiling)
        self.obstacle, self.obstacle_radius = obstacle, float(obstacle_radius)
        self.x_extent, self.z_margin = float(x_extent), float(z_margin)
        self.v_max, self.omega_max = float(v_max), float(omega_max)
        #: pitch acceleration per newton of thrust difference, ``L / (I_yy sqrt 2)``
        self.torque_gain = self.arm / (self.inertia * math.sqrt(2.0))
        self._setup(
            mode="avoid",
            horizon=horizon,
            control_set=Box([self.thrust_min] * 2, [self.thrust_max] * 2),
            disturbance_set=(Box([-self.wind] * 2, [self.wind] * 2) if self.wind > 0 else None),
            domain=((-self.x_extent, self.ground - self.z_margin, -self.theta_max, -self.v_max,
                     -self.v_max, -self.omega_max),
                    (self.x_extent, self.ceiling + self.z_margin, self.theta_max, self.v_max,
                     self.v_max, self.omega_max)),
        )
        self._setup_nominal(nominal_level, nominal_rate)

    @property
    def exit_dims(self) -> tuple[int, ...]:
        """``x`` and ``z``: the room's sides, floor and roof; the pitch, velocity and rate bounds
        only delimit where states are sampled."""
        return (0, 1)

    def drift(self, s, ops):
        return [s[3], s[4], s[5], 0.0, -self.gravity, 0.0]

    def control_matrix(self, s, ops):
        sn, c = ops.sin(s[2]) / self.mass, ops.cos(s[2]) / self.mass
        k = self.torque_gain
        return [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [sn, sn], [c, c], [-k, k]]

    def disturbance_matrix(self, s, ops):
        rows = [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]
        return rows if self.wind > 0 else None

    def nominal_control(self, x):
        """The hover stabiliser, ``[B, 6] -> [B, 2]`` thrusts in ``[T_min, T_max]``: brake to a
        stop wherever it is. The outer loop asks for ``a = -k_v (vx, vz)`` (clipped to
        ``max_accel``, :data:`HOVER_GAINS`); the thrust vector ``m (a + g e_z)`` sets the
        collective thrust and the pitch ``theta_d = atan2(a_x, a_z + g)``; the inner loop asks
        for ``theta'' = k_theta (theta_d - theta) - k_omega omega`` through the thrust
        difference. The same cascade as the goal task's greedy agent, with no position term."""
        kv, (ax_max, az_max) = HOVER_GAINS["k_v"], HOVER_GAINS["max_accel"]
        ax = (-kv * x[..., 3]).clamp(-ax_max, ax_max)
        az = (-kv * x[..., 4]).clamp(-az_max, az_max)
        u = self.cascade_thrusts(ax, az, x[..., 2], x[..., 5], torch)
        return u.clamp(self.thrust_min, self.thrust_max)

    def cascade_thrusts(self, ax, az, theta, omega, xp=torch):
        """The rotor thrusts ``[..., 2]`` (not clipped) by which the cascade asks for the
        acceleration ``(ax, az)``: the thrust vector ``m (a + g e_z)`` sets the collective thrust
        and the pitch ``theta_d = atan2(F_x, F_z)``, and the attitude loop asks for ``theta'' =
        k_theta (theta_d - theta) - k_omega omega`` (``HOVER_GAINS["attitude"]``) through the
        thrust difference. ``xp`` is ``torch`` or ``numpy``, for tensors or arrays; the hover
        stabiliser and the goal task's greedy agent share it."""
        k_th, k_om = HOVER_GAINS["attitude"]
        fx, fz = self.mass * ax, self.mass * (az + self.gravity)
        collective = xp.hypot(fx, fz)
        err = xp.remainder(xp.arctan2(fx, fz) - theta + math.pi, 2 * math.pi) - math.pi
        diff = (k_th * err - k_om * omega) / self.torque_gain
        return xp.stack([0.5 * (collective - diff), 0.5 * (collective + diff)], -1)

    def target_columns(self, s, ops):
        dx, dz = s[0] - self.obstacle[0], s[1] - self.obstacle[1]
        obstacle = ops.sqrt(dx * dx + dz * dz) - self.obstacle_radius
        return ops.minimum(ops.minimum(s[1] - self.ground, self.ceiling - s[1]), obstacle)

    def params(self) -> dict:
        return {
            "mass": self.mass, "arm": self.arm, "inertia": self.inertia,
            "gravity": self.gravity, "thrust_min": self.thrust_min,
            "thrust_max": self.thrust_max, "wind": self.wind,
            "ground": self.ground, "ceiling": self.ceiling, "obstacle": list(self.obstacle),
            "obstacle_radius": self.obstacle_radius, "x_extent": self.x_extent,
            "z_margin": self.z_margin, "theta_max": self.theta_max, "v_max": self.v_max,
            "omega_max": self.omega_max,
            "horizon": self.horizon, "nominal_level": self.nominal_level,
            "nominal_rate": self.nominal_rate,
        }
