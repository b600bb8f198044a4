"""The physical world of one episode, held in a :class:`pymunk.Space`.

Agents (robot = index 0, then humans) are kinematic circles: their motion is dictated by their commanded
velocities (ORCA or the policy), which pymunk integrates exactly (p <- p + v dt, CrowdNav's holonomic
update).  Static obstacles (pillars, walls) are static shapes.  Agents only collide with obstacles, so a
step in which no agent comes within reach of one (:mod:`crowdsim.proximity`: its compiled distance check,
with a margin far above rounding) can start no contact: there the step is that same update done on the
positions array (bit-identical to pymunk's) and pymunk is left out; in a world without obstacles that is
every step.  The space is built, and its bodies are moved to the positions, when pymunk is next needed (a
disc within reach, a query, a read of the space).  From the space come

* the agents' positions (the space is the state; arrays are read back after each step),
* clearance queries: signed distance from an agent's disc to the nearest obstacle,
* swept robot-obstacle collision checks (a circle cast along the step),
* contact events between agents and obstacles (``on_collision`` begin callbacks), counted per agent,
* the geometry used for rendering.

A fresh space is built on every reset: pymunk caches contact impulses, so reusing a space would make
episodes depend on what happened before (pymunk issue #181).
"""

from __future__ import annotations

import numpy as np
import pymunk

from crowdsim import proximity
from crowdsim.proximity import discs_near, obstacle_outlines, path_near

AGENT_TYPE = 1
OBSTACLE_TYPE = 2
# agents (category 01) touch obstacles (category 10) only; a query filter posing as an agent sees obstacles only
_AGENT_FILTER = pymunk.ShapeFilter(categories=0b01, mask=0b10)
_OBSTACLE_FILTER = pymunk.ShapeFilter(categories=0b10, mask=0b01)
_OBSTACLES_ONLY = _AGENT_FILTER
#: thickness of segment walls in pymunk (m): thin, so clearance matches the ORCA segment geometry
WALL_RADIUS = 0.0


class World:
    """Agents and static obstacles of one episode.

    :param positions: (n_agents, 2) float64 positions, robot first. The world keeps this array as its state
        and updates it in place on every step (a row of a batch's positions array stays that row).
    :param radii: (n_agents,) agent radii.
    :param obstacles: polygons (K, 2) counter-clockwise; K == 2 is a wall segment.
    :param dt: integration step (s).
    """

    def __init__(self, positions: np.ndarray, radii: np.ndarray, obstacles: list[np.ndarray], dt: float):
        self.dt = float(dt)
        self.positions = positions if _is_float_rows(positions) else np.array(positions, dtype=np.float64)
        self.radii = [float(r) for r in radii]
        self.contact_counts = np.zeros(len(self.positions), dtype=np.int64)
        self._obstacles = [np.asarray(polygon, dtype=np.float64) for polygon in obstacles]
        self._space: pymunk.Space | None = None
        self._bodies: list[pymunk.Body] = []
        self._agent_shapes: list[pymunk.Circle] = []
        self._obstacle_shapes: list[pymunk.Shape] = []
        self._outlines = obstacle_outlines(self._obstacles) if self._obstacles else None
        self._radii_array = np.asarray(self.radii, dtype=np.float64)
        # pymunk stepped last with an agent within reach of an obstacle: a contact may be on, so the next step
        # is pymunk's too (it has to see the agent leave)
        self._engaged = False
        # built on first need (see the module docstring): most steps of most episodes never need it

    def _build(self) -> None:
        space = self._space = pymunk.Space()
        # metres, not pixels: pymunk's default slop of 0.1 would hide 10 cm overlaps
        space.collision_slop = 1e-3
        for i, ((x, y), radius) in enumerate(zip(self.positions.tolist(), self.radii, strict=True)):
            body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            body.position = (x, y)
            shape = pymunk.Circle(body, radius)
            shape.collision_type = AGENT_TYPE
            shape.filter = _AGENT_FILTER
            shape.agent_index = i
            space.add(body, shape)
            self._bodies.append(body)
            self._agent_shapes.append(shape)
        for polygon in self._obstacles:
            self._add_obstacle(polygon)
        space.on_collision(AGENT_TYPE, OBSTACLE_TYPE, begin=self._on_agent_obstacle_contact)

    @property
    def space(self) -> pymunk.Space:
        """The pymunk space, its bodies at the current positions."""
        self._move_bodies()
        return self._space

    @property
    def bodies(self) -> list[pymunk.Body]:
        """The agents' kinematic bodies (robot first), at the current positions."""
        self._move_bodies()
        return self._bodies

    @property
    def agent_shapes(self) -> list[pymunk.Circle]:
        """The agents' circle shapes (robot first)."""
        self._move_bodies()
        return self._agent_shapes

    @property
    def obstacle_shapes(self) -> list[pymunk.Shape]:
        """The obstacles' static shapes."""
        if self._space is None:
            self._build()
        return self._obstacle_shapes

    def _move_bodies(self) -> None:
        if self._space is None:
            self._build()
        else:  # the positions array leads, the bodies follow
            for body, (x, y) in zip(self._bodies, self.positions.tolist(), strict=True):
                if body.position != (x, y):
                    body.position = (x, y)
                    # without a space step the spatial index keeps the old place: queries would miss
                    self._space.reindex_shapes_for_body(body)

    def _add_obstacle(self, polygon: np.ndarray) -> None:
        body = self._space.static_body
        if len(polygon) == 2:
            shape: pymunk.Shape = pymunk.Segment(body, tuple(polygon[0]), tuple(polygon[1]), WALL_RADIUS)
        else:
            shape = pymunk.Poly(body, [tuple(v) for v in polygon], radius=0.0)
        shape.collision_type = OBSTACLE_TYPE
        shape.filter = _OBSTACLE_FILTER
        self._space.add(shape)
        self._obstacle_shapes.append(shape)

    def _on_agent_obstacle_contact(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        agent_shape = (
            arbiter.shapes[0] if arbiter.shapes[0].collision_type == AGENT_TYPE else arbiter.shapes[1]
        )
        self.contact_counts[agent_shape.agent_index] += 1
        arbiter.process_collision = False  # kinematic bodies: we only want the event, not a response

    @property
    def outlines(self) -> proximity.ObstacleOutlines | None:
        """The obstacles as the proximity check reads them (:func:`crowdsim.proximity.obstacle_outlines`, one
        object per map), None without obstacles."""
        return self._outlines

    @property
    def engaged(self) -> bool:
        """Whether pymunk stepped last with an agent within reach of an obstacle (its next step is pymunk's
        too). A world neither engaged nor within reach after a step moves by ``p <- p + v dt`` alone, which a
        batch may do for all its worlds at once (:class:`crowdsim.batch.CrowdBatch`)."""
        return self._engaged

    @property
    def has_obstacles(self) -> bool:
        return bool(self._obstacles)

    def step(self, velocities: np.ndarray) -> np.ndarray:
        """Move every agent with its velocity for one ``dt``; returns the new positions (n_agents, 2).

        pymunk steps the world (and counts the contacts that begin) when an agent ends the step within reach
        of an obstacle, or was within reach after pymunk's last step; otherwise no contact can begin or end,
        and the positions move by ``v dt`` here, as pymunk would move them."""
        if not self._obstacles:
            self.advance(velocities)
            return self.positions
        moved = self.positions + velocities * self.dt
        if not (self._engaged or self._within_reach(moved)):
            self.positions[:] = moved
            return self.positions
        self._move_bodies()
        for body, velocity in zip(self._bodies, velocities.tolist(), strict=True):
            body.velocity = velocity
        self._space.step(self.dt)
        self.positions[:] = [body.position for body in self._bodies]
        self._engaged = self._within_reach(self.positions)
        return self.positions

    def _within_reach(self, positions: np.ndarray) -> bool:
        return discs_near(positions, self._radii_array, *self._outlines, proximity.PROXIMITY_MARGIN)

    def advance(self, velocities: np.ndarray) -> None:
        """The step of a world without obstacles: ``p <- p + v dt`` on the positions (what pymunk computes
        for kinematic bodies, to the bit); the bodies follow when the space is next read."""
        if self._obstacles:
            raise RuntimeError("a world with obstacles steps in pymunk (contacts): call step()")
        self.positions += velocities * self.dt

    def clearance(self, index: int) -> float:
        """Signed gap between agent ``index``'s disc and the nearest obstacle (inf without obstacles)."""
        if not self._obstacles:
            return float("inf")
        body = self.bodies[index]
        hit = self.space.point_query_nearest(body.position, float("inf"), _OBSTACLES_ONLY)
        if hit is None:
            return float("inf")
        return float(hit.distance) - self.radii[index]

    def swept_hit(self, index: int, displacement: np.ndarray) -> bool:
        """Whether agent ``index``'s disc touches an obstacle anywhere along ``displacement`` from now (pymunk's
        circle cast, asked where the path comes within reach of an obstacle)."""
        if not self._obstacles:
            return False
        sx, sy = self.positions[index].tolist()
        dx, dy = float(displacement[0]), float(displacement[1])
        if not path_near(
            sx, sy, sx + dx, sy + dy, self.radii[index], *self._outlines, proximity.PROXIMITY_MARGIN
        ):
            return False
        start = self.bodies[index].position
        end = (start[0] + float(displacement[0]), start[1] + float(displacement[1]))
        radius = self.radii[index]
        # segment_query with a radius is a circle cast; a zero-length cast is a point query
        if start == end:
            return self.clearance(index) < 0
        return self.space.segment_query_first(start, end, radius, _OBSTACLES_ONLY) is not None


def _is_float_rows(positions: np.ndarray) -> bool:
    return isinstance(positions, np.ndarray) and positions.dtype == np.float64 and positions.ndim == 2
