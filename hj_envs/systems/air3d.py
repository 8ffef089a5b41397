"""Air3D: the classic two-aircraft pursuit-evasion game in relative coordinates.

Mitchell, Bayen and Tomlin (2005), "A time-dependent Hamilton-Jacobi formulation of reachable sets
for continuous dynamic games", and the Air3D example of DeepReach (Bansal & Tomlin 2021). The
evader sits at the origin heading along ``+x``; the pursuer's position relative to it is
``(x, y)`` and its heading relative to the evader's is ``psi``:

    x'   = -v_e + v_p cos(psi) + u y
    y'   =        v_p sin(psi) - u x
    psi' = d - u

with the evader's turn rate ``|u| <= omega_e`` (the control) and the pursuer's ``|d| <= omega_p``
(the disturbance). Capture is ``x^2 + y^2 <= r^2``: the target ``l(x) = sqrt(x^2 + y^2) - r`` is
unsafe (avoid mode), so the control maximises the Hamiltonian and the disturbance minimises it.
Defaults are DeepReach's (``v_e = v_p = 0.75``, ``omega_e = omega_p = 3``, ``r = 0.25``,
``T = 1``); the domain is ``[-1, 1]^2 x [-pi, pi)`` with ``psi`` periodic.

The control matrix is ``G = (y, -x, -1)^T`` and the disturbance matrix ``E = (0, 0, 1)^T``: the
Hamiltonian is ``H = p_x (-v_e + v_p cos psi) + p_y v_p sin psi
+ omega_e |p_x y - p_y x - p_psi| - omega_p |p_psi|``.
"""

from __future__ import annotations

import math

from hj_envs.sets import Box
from hj_envs.system import ControlAffineSystem

__all__ = ["Air3D"]

#: relative slack on the rate bound ``v_e + v_p``: the continuous-time bound is exact; an RK4
#: step deviates from the exact flow by ``O(dt^5)``, far below this slack at any step the envs use
RATE_SLACK = 1e-3


class Air3D(ControlAffineSystem):
    """Relative-coordinates pursuit-evasion (module docstring). Avoid mode only: the evader must
    stay out of the capture disk against every admissible pursuer turn rate."""

    name = "air3d"
    state_names = ("x", "y", "psi")
    control_names = ("omega_e",)
    periodic_dims = (2,)

    def __init__(
        self,
        mode: str = "avoid",
        evader_speed: float = 0.75,
        pursuer_speed: float = 0.75,
        evader_omega: float = 3.0,
        pursuer_omega: float = 3.0,
        radius: float = 0.25,
        horizon: float = 1.0,
        extent: float = 1.0,
    ):
        if mode != "avoid":
            raise ValueError("Air3D: the game is an avoid problem (capture is unsafe); mode must "
                             f"be 'avoid', got {mode!r}")
        if evader_speed <= 0 or pursuer_speed <= 0 or evader_omega <= 0 or pursuer_omega < 0:
            raise ValueError("Air3D: need speeds > 0, evader_omega > 0 and pursuer_omega >= 0")
        if radius <= 0 or extent <= radius:
            raise ValueError("Air3D: need radius > 0 and extent > radius")
        self.evader_speed, self.pursuer_speed = float(evader_speed), float(pursuer_speed)
        self.evader_omega, self.pursuer_omega = float(evader_omega), float(pursuer_omega)
        self.radius, self.extent = float(radius), float(extent)
        # the rotation terms u (y, -x) are tangential: only the translation changes ||(x, y)||
        self.target_rate_bound = (self.evader_speed + self.pursuer_speed) * (1.0 + RATE_SLACK)
        self._setup(
            mode=mode,
            horizon=horizon,
            control_set=Box([-self.evader_omega], [self.evader_omega]),
            # a pursuer that cannot turn (omega_p = 0) is no disturbance at all
            disturbance_set=(Box([-self.pursuer_omega], [self.pursuer_omega])
                             if self.pursuer_omega > 0 else None),
            domain=((-extent, -extent, -math.pi), (extent, extent, math.pi)),
        )

    def drift(self, s, ops):
        return [-self.evader_speed + self.pursuer_speed * ops.cos(s[2]),
                self.pursuer_speed * ops.sin(s[2]), 0.0]

    def control_matrix(self, s, ops):
        return [[s[1]], [-s[0]], [-1.0]]

    def disturbance_matrix(self, s, ops):
        return [[0.0], [0.0], [1.0]]

    def target_columns(self, s, ops):
        return ops.sqrt(s[0] * s[0] + s[1] * s[1]) - self.radius

    def params(self) -> dict:
        return {
            "mode": self.mode, "evader_speed": self.evader_speed,
            "pursuer_speed": self.pursuer_speed, "evader_omega": self.evader_omega,
            "pursuer_omega": self.pursuer_omega, "radius": self.radius, "horizon": self.horizon,
            "extent": self.extent,
        }
