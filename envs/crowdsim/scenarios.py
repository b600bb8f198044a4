"""Scenario generators: where the robot and the humans start, where they go, and the static map.

The two paper scenarios reproduce CrowdNav's human generation call for call (``crowd_sim.py``
``generate_circle_crossing_human`` / ``generate_square_crossing_human``), drawing from a
``numpy.random.RandomState`` seeded like CrowdNav's global ``np.random.seed(1000 + i)``, so test case ``i``
here is test case ``i`` there.  Further scenarios (a pillar in the crossing, a two-way corridor) follow the
same pattern and add static obstacles, which the paper's method never saw.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from crowdsim import placement

#: CrowdNav's ``discomfort_dist``: starts (and goals) closer than r_i + r_j + this are rejected.
DISCOMFORT_DIST = 0.2
#: Draws per human before a layout is declared impossible (CrowdNav loops forever instead).
MAX_PLACEMENT_TRIES = 10_000


@dataclass(frozen=True)
class AgentSpec:
    """Physical attributes of the robot or of a (non-randomised) human."""

    radius: float = 0.3
    v_pref: float = 1.0


@dataclass
class Layout:
    """One episode's initial condition (world frame, metres)."""

    robot_start: np.ndarray  # (2,)
    robot_goal: np.ndarray  # (2,)
    robot_radius: float
    robot_v_pref: float
    human_starts: np.ndarray  # (n, 2)
    human_goals: np.ndarray  # (n, 2)
    human_radii: np.ndarray  # (n,)
    human_v_prefs: np.ndarray  # (n,)
    obstacles: list[np.ndarray] = field(default_factory=list)  # CCW polygons (K, 2); K == 2 is a segment

    @property
    def n_humans(self) -> int:
        return len(self.human_starts)


@dataclass
class LayoutBatch:
    """Several episodes' initial conditions as stacked arrays, the robot in row 0 of each episode (the layout
    of a batch's state arrays, so a batch resets many episodes with one write per array).

    :meth:`layout` gives episode ``i`` as a :class:`Layout` whose arrays are views of these.
    """

    starts: np.ndarray  # (k, 1 + n, 2) robot start, then the humans'
    goals: np.ndarray  # (k, 1 + n, 2)
    radii: np.ndarray  # (k, 1 + n)
    v_prefs: np.ndarray  # (k, 1 + n)
    obstacles: list[list[np.ndarray]]  # each episode's map (generated episodes share the scenario's list)

    def __len__(self) -> int:
        return len(self.starts)

    @property
    def n_humans(self) -> int:
        return self.starts.shape[1] - 1

    def layout(self, i: int) -> Layout:
        return Layout(
            robot_start=self.starts[i, 0],
            robot_goal=self.goals[i, 0],
            robot_radius=float(self.radii[i, 0]),
            robot_v_pref=float(self.v_prefs[i, 0]),
            human_starts=self.starts[i, 1:],
            human_goals=self.goals[i, 1:],
            human_radii=self.radii[i, 1:],
            human_v_prefs=self.v_prefs[i, 1:],
            obstacles=self.obstacles[i],
        )

    @classmethod
    def stack(cls, layouts: Sequence[Layout]) -> LayoutBatch:
        """The batch of ``layouts``, which must hold as many humans each."""
        counts = {layout.n_humans for layout in layouts}
        if len(counts) != 1:
            raise ValueError(f"layouts of a batch must hold as many humans each, got {sorted(counts)}")
        return cls(
            starts=np.array(
                [np.vstack([lay.robot_start, lay.human_starts]) for lay in layouts], dtype=np.float64
            ),
            goals=np.array(
                [np.vstack([lay.robot_goal, lay.human_goals]) for lay in layouts], dtype=np.float64
            ),
            radii=np.array(
                [np.hstack([lay.robot_radius, lay.human_radii]) for lay in layouts], dtype=np.float64
            ),
            v_prefs=np.array(
                [np.hstack([lay.robot_v_pref, lay.human_v_prefs]) for lay in layouts], dtype=np.float64
            ),
            obstacles=[lay.obstacles for lay in layouts],
        )


class Scenario:
    """Base class: subclasses implement :meth:`_place_human`; the robot and map come from attributes.

    :param name: short identifier used in ids and tables.
    """

    name = "scenario"
    #: extent of the drawing area, (xmin, xmax, ymin, ymax)
    view = (-6.0, 6.0, -6.0, 6.0)

    def __init__(self, robot_distance: float = 4.0) -> None:
        # CrowdNav: robot at (0, -circle_radius) heading for (0, +circle_radius), whatever the scenario.
        self.robot_distance = float(robot_distance)

    def obstacles(self) -> list[np.ndarray]:
        """Static polygons of the map (counter-clockwise vertices; two vertices = a segment)."""
        return []

    def generate(
        self,
        rng: np.random.RandomState,
        n_humans: int,
        robot: AgentSpec,
        human: AgentSpec,
        randomize_attributes: bool = False,
        *,
        draw_ahead: bool = False,
    ) -> Layout:
        """The layout drawn from ``rng`` (CrowdNav's call order).

        :param draw_ahead: allow drawing more values from ``rng`` than the layout uses, for a generator that
            is reseeded before every layout (the simulator's own); the built-in scenarios then place their
            humans in a compiled kernel, with the same layout bit for bit. False leaves ``rng`` exactly where
            CrowdNav's one-call-per-draw placement leaves it.
        """
        robot_start = np.array([0.0, -self.robot_distance])
        robot_goal = np.array([0.0, self.robot_distance])
        place = self._humans_compiled if draw_ahead and self._compiled() else self._humans_python
        starts, goals, radii, v_prefs = place(
            rng, robot_start, robot_goal, n_humans, robot, human, randomize_attributes
        )
        return Layout(
            robot_start=robot_start,
            robot_goal=robot_goal,
            robot_radius=robot.radius,
            robot_v_pref=robot.v_pref,
            human_starts=starts,
            human_goals=goals,
            human_radii=radii,
            human_v_prefs=v_prefs,
            obstacles=self.obstacles(),
        )

    def generate_many(
        self,
        case_seeds: Sequence[int] | np.ndarray,
        n_humans: int,
        robot: AgentSpec,
        human: AgentSpec,
        randomize_attributes: bool = False,
        rng: np.random.RandomState | None = None,
    ) -> LayoutBatch:
        """The layouts of these cases: episode ``i`` is ``generate(RandomState(case_seeds[i]), ...)``'s, bit
        for bit (CrowdNav test case ``i`` has seed 1000 + i).

        The built-in scenarios draw every case's stream in one compiled call
        (:func:`crowdsim.placement.draw_streams`) and place all cases' humans in another; the few cases that use
        up their draws are drawn again, longer. A scenario with its own placement or ``generate`` and a seed
        ``RandomState`` refuses go through :meth:`generate`, one case at a time (which raises its errors).

        :param rng: a ``RandomState`` to reseed for those cases (saves building one per call).
        """
        seeds = np.asarray(case_seeds, dtype=np.int64).reshape(-1)
        drawn = not len(seeds) or (
            self._drawn_together() and 0 <= seeds.min() <= seeds.max() < placement.SEED_LIMIT
        )
        if not drawn:  # a scenario of its own, or a seed RandomState refuses: case by case
            rng = np.random.RandomState() if rng is None else rng
            layouts = []
            for seed in seeds.tolist():
                rng.seed(seed)
                layouts.append(
                    self.generate(rng, n_humans, robot, human, randomize_attributes, draw_ahead=True)
                )
            return LayoutBatch.stack(layouts)
        starts = np.empty((len(seeds), 1 + n_humans, 2))
        goals = np.empty_like(starts)
        radii = np.full((len(seeds), 1 + n_humans), float(human.radius))
        v_prefs = np.full((len(seeds), 1 + n_humans), float(human.v_pref))
        starts[:, 0], goals[:, 0] = (0.0, -self.robot_distance), (0.0, self.robot_distance)
        radii[:, 0], v_prefs[:, 0] = robot.radius, robot.v_pref
        if len(seeds):
            self._place_drawn(seeds, (starts, goals, radii, v_prefs), n_humans, randomize_attributes)
        return LayoutBatch(starts, goals, radii, v_prefs, [self.obstacles()] * len(seeds))  # one map for all

    def _place_drawn(self, seeds: np.ndarray, arrays: tuple, n_humans: int, randomize: bool) -> None:
        """Place every case's humans into ``arrays`` (starts, goals, radii, v_prefs) from its stream, drawn
        for all cases at once; cases that use up their draws get twice as many, as :meth:`_humans_compiled`
        extends its stream, until every case is placed."""
        count, pending = 8 * n_humans + 8, np.arange(len(seeds))
        while True:
            # the first pass writes into the arrays themselves, later ones into the pending rows' copies
            rows = arrays if len(pending) == len(seeds) else tuple(a[pending] for a in arrays)
            draws = placement.draw_streams(seeds[pending], count)
            used = self._place_rows(draws, *rows, n_humans, randomize)
            if rows is not arrays:
                for array, part in zip(arrays, rows, strict=True):
                    array[pending] = part
            if (used < placement.NEED_MORE).any():
                raise _impossible(self, placement.IMPOSSIBLE - int(used[used < placement.NEED_MORE][0]))
            pending = pending[used == placement.NEED_MORE]
            if not len(pending):
                return
            count *= 2

    def _humans_python(self, rng, robot_start, robot_goal, n_humans, robot, human, randomize):
        """Human starts, goals, radii and v_prefs, drawn one call at a time (CrowdNav's order)."""
        placed = _Placed(robot_start, robot_goal, robot.radius, n_humans)
        radii, v_prefs = [], []
        for k in range(n_humans):
            radius, v_pref = human.radius, human.v_pref
            if randomize:
                # CrowdNav's Agent.sample_random_attributes, drawn before the position (same order)
                v_pref = rng.uniform(0.5, 1.5)
                radius = rng.uniform(0.3, 0.5)
            start, goal = self._place_human(rng, placed, radius, v_pref, k)
            placed.add(start, goal, radius)
            radii.append(radius)
            v_prefs.append(v_pref)
        return (
            placed.starts[1:].copy(),
            placed.goals[1:].copy(),
            np.asarray(radii, dtype=np.float64),
            np.asarray(v_prefs, dtype=np.float64),
        )

    def _place_human(
        self, rng: np.random.RandomState, placed: _Placed, radius: float, v_pref: float, index: int
    ) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    # -- compiled placement (built-in scenarios; a subclass with its own _place_human uses the Python one) --
    def _drawn_together(self) -> bool:
        # generate_many replays generate(): a subclass with a generate() of its own keeps it
        return type(self).generate is Scenario.generate and self._compiled()

    def _compiled(self) -> bool:
        # the kernel replays _place_human only where both are defined by the same class
        return "_place_compiled" in vars(_owner(type(self), "_place_human"))

    def _place_compiled(self, draws, starts, goals, radii, v_prefs, n_humans, randomize) -> int:
        """Run the compiled placement on ``draws``: draws used, or a ``crowdsim.placement`` code."""
        raise NotImplementedError

    def _place_rows(self, draws, starts, goals, radii, v_prefs, n_humans, randomize) -> np.ndarray:
        """:meth:`_place_compiled` on every row of (k, ...) arrays: (k,) answers. The class that defines
        ``_place_compiled`` does all rows in one compiled call when it also says how (:meth:`_rows_kernel`);
        otherwise (a subclass with a placement of its own) this loops over the rows."""
        owner = _owner(type(self), "_place_compiled")
        if "_rows_kernel" not in vars(owner):
            return np.array(
                [
                    self._place_compiled(
                        draws[i], starts[i], goals[i], radii[i], v_prefs[i], n_humans, randomize
                    )
                    for i in range(len(draws))
                ],
                dtype=np.int64,
            )
        kernel, leading, settings = owner._rows_kernel(self, draws, randomize)
        used = np.empty(len(draws), dtype=np.int64)
        kernel(
            draws, *leading, starts, goals, radii, v_prefs, used, n_humans, randomize, *settings, DISCOMFORT_DIST,
            MAX_PLACEMENT_TRIES,
        )  # fmt: skip
        return used

    def _rows_kernel(self, draws: np.ndarray, randomize: bool) -> tuple:
        """``(kernel, arrays after the draws, settings before the discomfort distance)`` of the
        ``crowdsim.placement`` ``*_rows`` kernel that replays :meth:`_place_compiled` on all rows."""
        raise NotImplementedError

    def _humans_compiled(self, rng, robot_start, robot_goal, n_humans, robot, human, randomize):
        """:meth:`_humans_python`'s arrays from the compiled placement on values drawn ahead from ``rng``."""
        starts, goals = np.empty((1 + n_humans, 2)), np.empty((1 + n_humans, 2))
        starts[0], goals[0] = robot_start, robot_goal
        radii, v_prefs = (
            np.full(1 + n_humans, float(human.radius)),
            np.full(1 + n_humans, float(human.v_pref)),
        )
        radii[0], v_prefs[0] = robot.radius, robot.v_pref
        draws = rng.random_sample(8 * n_humans + 8)  # a few rejections' worth; extended on demand
        while (used := self._place_compiled(draws, starts, goals, radii, v_prefs, n_humans, randomize)) < 0:
            if used != placement.NEED_MORE:
                raise _impossible(self, placement.IMPOSSIBLE - used)
            draws = np.concatenate([draws, rng.random_sample(len(draws))])  # the same stream, continued
        return starts[1:], goals[1:], radii[1:], v_prefs[1:]

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={v!r}" for k, v in vars(self).items())
        return f"{type(self).__name__}({fields})"


class _Placed:
    """Starts/goals/radii of the agents placed so far (robot first), for CrowdNav's rejection tests."""

    def __init__(
        self, robot_start: np.ndarray, robot_goal: np.ndarray, robot_radius: float, capacity: int
    ) -> None:
        self._starts = np.empty((1 + capacity, 2))
        self._goals = np.empty((1 + capacity, 2))
        self._radii = np.empty(1 + capacity)
        self._count = 0
        self.add(robot_start, robot_goal, robot_radius)

    @property
    def starts(self) -> np.ndarray:
        return self._starts[: self._count]

    @property
    def goals(self) -> np.ndarray:
        return self._goals[: self._count]

    def add(self, start: np.ndarray, goal: np.ndarray, radius: float) -> None:
        k = self._count
        self._starts[k], self._goals[k], self._radii[k] = start, goal, radius
        self._count = k + 1

    def too_close(self, point: np.ndarray, to: np.ndarray, radius: float) -> bool:
        # CrowdNav compares with `<` against r_i + r_j + discomfort_dist
        gaps = np.hypot(point[0] - to[:, 0], point[1] - to[:, 1])
        return bool((gaps < radius + self._radii[: self._count] + DISCOMFORT_DIST).any())


def _owner(cls: type, name: str) -> type:
    """The class of ``cls``'s MRO that defines ``name``."""
    return next(base for base in cls.__mro__ if name in vars(base))


def _impossible(scenario: Scenario, index: int) -> ValueError:
    return ValueError(
        f"{type(scenario).__name__}: could not place human {index} after {MAX_PLACEMENT_TRIES} draws; "
        "the requested number of humans does not fit this scenario (reduce human_num or enlarge it)"
    )


class CircleCrossing(Scenario):
    """CrowdNav circle crossing: humans start near a circle and head for the antipodal point.

    :param circle_radius: radius of the circle (CrowdNav: 4 m).
    """

    name = "circle_crossing"

    def __init__(self, circle_radius: float = 4.0) -> None:
        super().__init__(robot_distance=circle_radius)
        self.circle_radius = float(circle_radius)
        half = self.circle_radius + 2.0
        self.view = (-half, half, -half, half)

    def _place_human(self, rng, placed, radius, v_pref, index):
        for _ in range(MAX_PLACEMENT_TRIES):
            # call order matters for seed-exact test cases: angle, x noise, y noise
            angle = rng.random_sample() * np.pi * 2
            px_noise = (rng.random_sample() - 0.5) * v_pref
            py_noise = (rng.random_sample() - 0.5) * v_pref
            start = np.array(
                [self.circle_radius * np.cos(angle) + px_noise, self.circle_radius * np.sin(angle) + py_noise]
            )
            # CrowdNav checks the candidate start against every agent's position *and* goal
            if not (
                placed.too_close(start, placed.starts, radius)
                or placed.too_close(start, placed.goals, radius)
            ):
                return start, -start
        raise _impossible(self, index)

    def _place_compiled(self, draws, starts, goals, radii, v_prefs, n_humans, randomize) -> int:
        angles = draws * np.pi * 2  # every draw read as an angle; numpy's cos/sin as in _place_human
        return placement.place_circle(
            draws, np.cos(angles), np.sin(angles), starts, goals, radii, v_prefs, n_humans, randomize,
            self.circle_radius, DISCOMFORT_DIST, MAX_PLACEMENT_TRIES,
        )  # fmt: skip

    def _rows_kernel(self, draws, randomize):
        # numpy's cos/sin, elementwise: the same values as row by row. Without random attributes every try
        # takes three draws, angle first, so only every third draw is read as an angle
        every = 1 if randomize else 3
        angles = draws[:, ::every] * np.pi * 2
        cos, sin = np.empty_like(draws), np.empty_like(draws)
        cos[:, ::every], sin[:, ::every] = np.cos(angles), np.sin(angles)
        return placement.place_circle_rows, (cos, sin), (self.circle_radius,)


class SquareCrossing(Scenario):
    """CrowdNav square crossing: humans cross from one side of the y axis to the other.

    :param square_width: side of the square (the paper and RGL: 20 m; CrowdNav's default: 10 m).
    :param robot_distance: the robot goes from (0, -d) to (0, d) (CrowdNav uses circle_radius = 4).
    """

    name = "square_crossing"

    def __init__(self, square_width: float = 20.0, robot_distance: float = 4.0) -> None:
        super().__init__(robot_distance=robot_distance)
        self.square_width = float(square_width)
        half = self.square_width / 2 + 1.0
        self.view = (-half, half, -half, half)

    def _place_human(self, rng, placed, radius, v_pref, index):
        width = self.square_width
        sign = -1.0 if rng.random_sample() > 0.5 else 1.0
        start = goal = None
        for _ in range(MAX_PLACEMENT_TRIES):
            start = np.array([rng.random_sample() * width * 0.5 * sign, (rng.random_sample() - 0.5) * width])
            if not placed.too_close(start, placed.starts, radius):
                break
        else:
            raise _impossible(self, index)
        for _ in range(MAX_PLACEMENT_TRIES):
            goal = np.array([rng.random_sample() * width * 0.5 * -sign, (rng.random_sample() - 0.5) * width])
            if not placed.too_close(goal, placed.goals, radius):
                break
        else:
            raise _impossible(self, index)
        return start, goal

    def _place_compiled(self, draws, starts, goals, radii, v_prefs, n_humans, randomize) -> int:
        return placement.place_square(
            draws, starts, goals, radii, v_prefs, n_humans, randomize,
            self.square_width, DISCOMFORT_DIST, MAX_PLACEMENT_TRIES,
        )  # fmt: skip

    def _rows_kernel(self, draws, randomize):
        return placement.place_square_rows, (), (self.square_width,)


def regular_polygon(center: tuple[float, float], radius: float, sides: int) -> np.ndarray:
    """Counter-clockwise regular polygon circumscribed about a circle of ``radius`` (so it covers it)."""
    outer = radius / np.cos(np.pi / sides)
    angles = 2 * np.pi * (np.arange(sides) + 0.5) / sides
    return np.stack([center[0] + outer * np.cos(angles), center[1] + outer * np.sin(angles)], axis=1)


class PillarCrossing(CircleCrossing):
    """Circle crossing around a central pillar: everybody's straight path is blocked.

    Human starts come from circle crossing (same random stream); the pillar is an ORCA obstacle for the
    humans, a pymunk static polygon in the world, and the robot must go round it.

    The pillar sits slightly off the centre by default: every circle-crossing path passes through the
    centre, and ORCA -- a local planner -- stops dead in front of an obstacle approached exactly head-on
    (its preferred velocity projects to zero), whereas an oblique approach slides round it.

    :param circle_radius: radius of the crossing circle.
    :param pillar_radius: radius of the circle the pillar polygon covers.
    :param pillar_center: centre of the pillar.
    :param pillar_sides: number of polygon sides.
    """

    name = "pillar_crossing"

    def __init__(
        self,
        circle_radius: float = 4.0,
        pillar_radius: float = 0.8,
        pillar_center: tuple[float, float] = (0.4, 0.3),
        pillar_sides: int = 12,
    ) -> None:
        super().__init__(circle_radius=circle_radius)
        if not 0 < pillar_radius + np.hypot(*pillar_center) < circle_radius - 1.0:
            raise ValueError(
                f"the pillar (radius {pillar_radius} at {pillar_center}) must lie within circle_radius - 1"
            )
        self.pillar_radius = float(pillar_radius)
        self.pillar_center = (float(pillar_center[0]), float(pillar_center[1]))
        self.pillar_sides = int(pillar_sides)

    def obstacles(self) -> list[np.ndarray]:
        return [regular_polygon(self.pillar_center, self.pillar_radius, self.pillar_sides)]


class Corridor(Scenario):
    """A straight corridor along y with two-way pedestrian traffic; the robot walks up the middle.

    Humans alternate direction (even index upwards, odd downwards), start in the lower/upper part of the
    corridor at a random lateral offset and head for the opposite end, so the robot meets oncoming and
    same-direction walkers between two walls.

    :param width: distance between the walls (m).
    :param length: length of the walls (m); the robot travels ``2 * robot_distance`` of it.
    :param robot_distance: the robot goes from (0, -d) to (0, d).
    """

    name = "corridor"

    def __init__(self, width: float = 3.0, length: float = 14.0, robot_distance: float = 4.0) -> None:
        super().__init__(robot_distance=robot_distance)
        if width < 1.2:
            raise ValueError(f"corridor width must be >= 1.2 m so two agents can pass, got {width}")
        if length < 2 * robot_distance + 2:
            raise ValueError("corridor length must exceed the robot's path by 2 m")
        self.width = float(width)
        self.length = float(length)
        self.view = (-self.length / 2, self.length / 2, -self.length / 2, self.length / 2)

    def obstacles(self) -> list[np.ndarray]:
        half_w, half_l = self.width / 2, self.length / 2
        # segments are obstacles on both sides in ORCA and thin walls in pymunk
        return [
            np.array([[-half_w, -half_l], [-half_w, half_l]]),
            np.array([[half_w, half_l], [half_w, -half_l]]),
        ]

    def _place_human(self, rng, placed, radius, v_pref, index):
        lateral = self.width / 2 - radius - 0.05
        half_l = self.length / 2 - 0.5
        direction = 1.0 if index % 2 == 0 else -1.0
        for _ in range(MAX_PLACEMENT_TRIES):
            x0 = (rng.random_sample() * 2 - 1) * lateral
            y0 = -direction * rng.random_sample() * half_l
            x1 = (rng.random_sample() * 2 - 1) * lateral
            y1 = direction * (half_l - rng.random_sample() * 3.0)  # goals spread over the far 3 m
            start, goal = np.array([x0, y0]), np.array([x1, y1])
            if not (
                placed.too_close(start, placed.starts, radius) or placed.too_close(goal, placed.goals, radius)
            ):
                return start, goal
        raise _impossible(self, index)

    def _place_compiled(self, draws, starts, goals, radii, v_prefs, n_humans, randomize) -> int:
        return placement.place_corridor(
            draws, starts, goals, radii, v_prefs, n_humans, randomize,
            self.width, self.length, DISCOMFORT_DIST, MAX_PLACEMENT_TRIES,
        )  # fmt: skip

    def _rows_kernel(self, draws, randomize):
        return placement.place_corridor_rows, (), (self.width, self.length)


SCENARIOS: dict[str, type[Scenario]] = {
    cls.name: cls for cls in (CircleCrossing, SquareCrossing, PillarCrossing, Corridor)
}


def make_scenario(name: str | Scenario, **kwargs) -> Scenario:
    """Build a scenario from its name (``circle_crossing``, ``square_crossing``, ...) or pass one through."""
    if isinstance(name, Scenario):
        if kwargs:
            raise ValueError("scenario options cannot be combined with a Scenario instance")
        return name
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; known: {sorted(SCENARIOS)}")
    try:
        return SCENARIOS[name](**kwargs)
    except TypeError as err:
        raise ValueError(f"bad option for scenario {name!r}: {err}") from None
