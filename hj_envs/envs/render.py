"""Matplotlib rendering of env states (Agg canvas for ``rgb_array``: no display needed)."""

from __future__ import annotations

import math

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, FancyArrow, Rectangle

from hj_envs.envs.tasks import Task
from hj_envs.system import ControlAffineSystem

__all__ = ["Renderer"]

CAR_COLOURS = ("tab:blue", "tab:orange", "tab:purple")


class Renderer:
    """Draws the plane of a system's first two position dimensions, its target and the task goals."""

    def __init__(self, system: ControlAffineSystem, task: Task, human: bool = False, size: int = 4):
        self.system, self.task, self.human = system, task, human
        if human:
            import matplotlib.pyplot as plt

            self._plt = plt
            self.fig = plt.figure(figsize=(size, size), dpi=100)
        else:
            self.fig = Figure(figsize=(size, size), dpi=100)
            FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_subplot(1, 1, 1)

    def _static(self, s: np.ndarray) -> None:
        ax, sys = self.ax, self.system
        ax.clear()
        ax.set_aspect("equal")
        ax.set_xlim(sys.domain_low[0], sys.domain_high[0])
        ax.set_ylim(sys.domain_low[1], sys.domain_high[1])
        if sys.name == "cartpole":  # the track (its ends at +-x_threshold) seen from the side
            ax.set_ylim(-0.5, 2.5 * sys.half_length + 0.5)
            ax.plot([sys.domain_low[0], sys.domain_high[0]], [0.0, 0.0], color="0.5")
            for end in (-sys.x_threshold, sys.x_threshold):
                ax.axvline(end, color="tab:red", alpha=0.5)
        elif sys.name == "dubins3d":
            colour = "tab:red" if sys.mode == "avoid" else "tab:green"
            ax.add_patch(Circle((0, 0), sys.radius, color=colour, alpha=0.5))
        elif sys.name == "dubins3d-layout":  # this episode's obstacle, read from the state
            ax.add_patch(Circle((s[3], s[4]), s[5], color="tab:red", alpha=0.5))
        elif sys.name == "quadrotor2d":  # the room seen from the side: floor, roof, obstacle
            ax.add_patch(Circle(sys.obstacle, sys.obstacle_radius, color="tab:red", alpha=0.5))
            for z in (sys.ground, sys.ceiling):
                ax.axhline(z, color="tab:red", alpha=0.5)
        elif sys.name == "rocket-landing":
            w, h = sys.zone_half_width, sys.zone_height
            ax.add_patch(Rectangle((-w, sys.domain_low[1]), 2 * w, h - sys.domain_low[1],
                                   color="tab:green", alpha=0.5))
        for gx, gy, r in self.task.goals():
            ax.add_patch(Circle((gx, gy), r, color="tab:green", alpha=0.3))

    def draw(self, s: np.ndarray):
        self._static(s)
        ax, sys = self.ax, self.system
        if sys.name == "multi-vehicle-collision":
            for i in range(3):
                x, y, th = s[2 * i], s[2 * i + 1], s[6 + i]
                ax.add_patch(Circle((x, y), sys.collision_radius / 2, color=CAR_COLOURS[i],
                                    alpha=0.4))
                self._arrow(x, y, th, 0.15, CAR_COLOURS[i])
        elif sys.name == "rocket-landing":
            self._arrow(s[0], s[1], s[2] + math.pi / 2, 12.0, "k")
        elif sys.name == "cartpole":  # theta from upright, positive towards +x
            ax.add_patch(Rectangle((s[0] - 0.25, 0.0), 0.5, 0.2, color="tab:blue"))
            pole = 2.0 * sys.half_length
            ax.plot([s[0], s[0] + pole * math.sin(s[2])], [0.2, 0.2 + pole * math.cos(s[2])],
                    color="tab:brown", linewidth=3)
        elif sys.name == "quadrotor2d":  # the airframe (arm to arm) and its thrust direction
            arm = 0.12  # drawn larger than the Crazyflie's 4 cm so that it shows
            c, sn = math.cos(s[2]), math.sin(s[2])
            ax.plot([s[0] - arm * c, s[0] + arm * c], [s[1] + arm * sn, s[1] - arm * sn],
                    color="tab:blue", linewidth=3)
            self._arrow(s[0], s[1], math.pi / 2 - s[2], 0.2, "k")
        else:
            th = s[2] if sys.state_dim > 2 and 2 in sys.periodic_dims else None
            if th is None:
                ax.plot([s[0]], [s[1]], "ko")
            else:
                self._arrow(s[0], s[1], th, 0.1, "k")
        if self.human:
            self._plt.pause(1.0 / 20)
            return None
        canvas = self.fig.canvas
        canvas.draw()
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()

    def _arrow(self, x: float, y: float, th: float, length: float, colour: str) -> None:
        self.ax.add_patch(FancyArrow(x, y, length * math.cos(th), length * math.sin(th),
                                     width=length * 0.25, color=colour, length_includes_head=True))

    def close(self) -> None:
        if self.human:
            self._plt.close(self.fig)
