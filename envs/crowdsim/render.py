"""Drawing the world (from its pymunk geometry) and episode trajectories, with matplotlib.

matplotlib is imported only here, so the simulator itself needs numpy, pymunk and gymnasium alone.
"""

from __future__ import annotations

import numpy as np
import pymunk

ROBOT_COLOR = "#f2c200"
HUMAN_CMAP = "tab10"
OBSTACLE_COLOR = "#6b6b6b"


def _pyplot(interactive: bool):
    import matplotlib

    if not interactive:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def draw_obstacles(ax, shapes) -> None:
    """Static obstacles of a pymunk world (polygons and wall segments)."""
    from matplotlib.patches import Polygon

    for shape in shapes:
        if isinstance(shape, pymunk.Segment):
            ax.plot([shape.a[0], shape.b[0]], [shape.a[1], shape.b[1]], color=OBSTACLE_COLOR, lw=3)
        elif isinstance(shape, pymunk.Poly):
            ax.add_patch(Polygon(shape.get_vertices(), closed=True, color=OBSTACLE_COLOR, alpha=0.8))


class Renderer:
    """Frames of one environment: agents as discs, goals as stars, obstacles from the pymunk space.

    :param view: (xmin, xmax, ymin, ymax) in metres.
    :param interactive: draw into a window (``render_mode="human"``) instead of an off-screen canvas.
    :param size: frame size in inches (at 100 dpi).
    """

    def __init__(self, view, interactive: bool = False, size: float = 5.0) -> None:
        self.plt = _pyplot(interactive)
        self.interactive = interactive
        self.view = view
        self.fig, self.ax = self.plt.subplots(figsize=(size, size), dpi=100)
        if interactive:
            self.plt.ion()
            self.plt.show(block=False)

    def draw(self, world, state: dict) -> np.ndarray:
        from matplotlib.patches import Circle

        ax = self.ax
        ax.clear()
        ax.set_xlim(self.view[0], self.view[1])
        ax.set_ylim(self.view[2], self.view[3])
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        draw_obstacles(ax, world.obstacle_shapes)
        cmap = self.plt.get_cmap(HUMAN_CMAP)
        for k, shape in enumerate(world.agent_shapes):
            color = ROBOT_COLOR if k == 0 else cmap((k - 1) % 10)
            ax.add_patch(Circle(tuple(shape.body.position), shape.radius, color=color, alpha=0.9))
            if k > 0:
                ax.text(*shape.body.position, str(k), ha="center", va="center", fontsize=7)
        goal = state["robot_goal"]
        ax.plot(goal[0], goal[1], marker="*", color="red", markersize=14, linestyle="none")
        ax.set_title(f"t = {state['time']:.2f} s")
        self.fig.canvas.draw()
        if self.interactive:
            self.plt.pause(0.001)
        frame = np.asarray(self.fig.canvas.buffer_rgba())[..., :3]
        return frame.copy()

    def close(self) -> None:
        self.plt.close(self.fig)


def plot_trajectory(ax, trajectory: dict, *, title: str | None = None, markers=None) -> None:
    """RGL-style trajectory plot: start circles, goal stars, positions every second with time labels.

    :param trajectory: ``robot`` (T, 2), ``humans`` (T, n, 2), ``robot_goal`` (2,), ``human_goals``
        (n, 2), ``radii`` (1 + n,), ``dt`` and optionally ``obstacles`` (E, 2, 2) segments.
    :param markers: optional boolean (T,) -- steps to mark on the robot path (e.g. shield active).
    """
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    robot, humans = np.asarray(trajectory["robot"]), np.asarray(trajectory["humans"])
    radii, dt = np.asarray(trajectory["radii"]), float(trajectory["dt"])
    cmap = plt.get_cmap(HUMAN_CMAP)
    every = max(1, int(round(1.0 / dt)))
    for seg in np.asarray(trajectory.get("obstacles", np.zeros((0, 2, 2)))):
        ax.plot(seg[:, 0], seg[:, 1], color=OBSTACLE_COLOR, lw=3)
    for k in range(humans.shape[1]):
        color = cmap(k % 10)
        ax.plot(humans[:, k, 0], humans[:, k, 1], color=color, lw=1, alpha=0.7)
        ax.add_patch(Circle(tuple(humans[0, k]), radii[1 + k], fill=False, color=color))
        ax.plot(*trajectory["human_goals"][k], marker="*", color=color, markersize=8, linestyle="none")
    ax.plot(robot[:, 0], robot[:, 1], color=ROBOT_COLOR, lw=2, label="robot")
    ax.add_patch(Circle(tuple(robot[0]), radii[0], fill=False, color=ROBOT_COLOR, lw=2))
    ax.plot(*trajectory["robot_goal"], marker="*", color="red", markersize=14, linestyle="none")
    for t in range(0, len(robot), every):
        ax.add_patch(Circle(tuple(robot[t]), radii[0], fill=False, color=ROBOT_COLOR, alpha=0.5, lw=0.8))
        ax.text(robot[t, 0], robot[t, 1], f"{t * dt:.0f}", fontsize=6, ha="center", va="center")
    if markers is not None:
        marked = np.asarray(markers, dtype=bool)[: len(robot)]
        ax.scatter(robot[: len(marked)][marked, 0], robot[: len(marked)][marked, 1], s=12, c="k", zorder=5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if title:
        ax.set_title(title)
