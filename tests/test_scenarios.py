import numpy as np
import pytest

from crowdsim import placement
from crowdsim.scenarios import (
    AgentSpec,
    CircleCrossing,
    Corridor,
    Layout,
    LayoutBatch,
    PillarCrossing,
    SquareCrossing,
    make_scenario,
    regular_polygon,
)

ROBOT, HUMAN = AgentSpec(), AgentSpec()


def _layout(scenario, seed, n=5, randomize=False):
    return scenario.generate(np.random.RandomState(seed), n, ROBOT, HUMAN, randomize)


def _pairwise_min(points):
    diff = points[:, None] - points[None]
    dist = np.hypot(diff[..., 0], diff[..., 1])
    return dist[np.triu_indices(len(points), 1)].min()


@pytest.mark.parametrize("seed", [1000, 1001, 1234, 1499])
def test_circle_crossing_follows_crowdnav_rules(seed):
    layout = _layout(CircleCrossing(), seed)
    np.testing.assert_array_equal(layout.robot_start, [0, -4])
    np.testing.assert_array_equal(layout.robot_goal, [0, 4])
    np.testing.assert_array_equal(layout.human_goals, -layout.human_starts)
    # starts are at radius 4 +- the (U - 0.5) * v_pref noise in each coordinate
    radius = np.hypot(*layout.human_starts.T)
    assert np.all(np.abs(radius - 4) <= np.sqrt(0.5))
    starts = np.vstack([layout.robot_start, layout.human_starts])
    goals = np.vstack([layout.robot_goal, layout.human_goals])
    # every human start is >= 0.8 m from every earlier agent's position and goal
    for k in range(1, len(starts)):
        gaps = np.hypot(*(starts[k] - np.vstack([starts[:k], goals[:k]])).T)
        assert gaps.min() >= 0.8


def test_circle_crossing_first_draws_are_crowdnavs():
    # CrowdNav draws angle, x noise, y noise per human from the global numpy stream seeded 1000 + i;
    # without rejections the first human is fully determined by the first three draws.
    rng = np.random.RandomState(1000)
    angle, nx, ny = rng.random_sample() * 2 * np.pi, rng.random_sample() - 0.5, rng.random_sample() - 0.5
    layout = _layout(CircleCrossing(), 1000)
    np.testing.assert_allclose(layout.human_starts[0], [4 * np.cos(angle) + nx, 4 * np.sin(angle) + ny])


@pytest.mark.parametrize("seed", range(2000, 2010))
def test_square_crossing_humans_cross_the_y_axis(seed):
    layout = _layout(SquareCrossing(square_width=20), seed)
    starts, goals = layout.human_starts, layout.human_goals
    assert np.all(np.sign(starts[:, 0]) == -np.sign(goals[:, 0]))
    assert np.all(np.abs(starts) <= 10) and np.all(np.abs(goals) <= 10)
    assert _pairwise_min(np.vstack([layout.robot_start, starts])) >= 0.8
    assert _pairwise_min(np.vstack([layout.robot_goal, goals])) >= 0.8


def test_same_seed_same_layout_and_different_seeds_differ():
    a, b, c = (_layout(SquareCrossing(), s) for s in (7, 7, 8))
    np.testing.assert_array_equal(a.human_starts, b.human_starts)
    assert not np.array_equal(a.human_starts, c.human_starts)


def test_randomized_attributes_in_crowdnav_ranges():
    layout = _layout(SquareCrossing(), 3, n=20, randomize=True)
    assert np.all((layout.human_v_prefs >= 0.5) & (layout.human_v_prefs <= 1.5))
    assert np.all((layout.human_radii >= 0.3) & (layout.human_radii <= 0.5))
    assert len(np.unique(layout.human_radii)) == 20


def test_too_many_humans_is_a_clear_error():
    with pytest.raises(ValueError, match="does not fit"):
        _layout(CircleCrossing(circle_radius=1.0), 0, n=40)


def test_pillar_polygon_covers_the_circle_and_is_ccw():
    poly = regular_polygon((0, 0), 0.8, 12)
    edge_mid = (poly + np.roll(poly, -1, axis=0)) / 2
    assert np.allclose(np.hypot(*edge_mid.T), 0.8)
    x, y = poly.T
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0  # positive area = counter-clockwise
    assert len(PillarCrossing().obstacles()) == 1


def test_corridor_humans_walk_both_ways_inside_the_walls():
    layout = _layout(Corridor(), 11, n=6)
    up = layout.human_goals[:, 1] > layout.human_starts[:, 1]
    assert up.any() and (~up).any()
    assert np.all(np.abs(layout.human_starts[:, 0]) < 1.5 - 0.3)


def test_make_scenario_errors_name_the_problem():
    with pytest.raises(ValueError, match="unknown scenario"):
        make_scenario("spiral")
    with pytest.raises(ValueError, match="bad option"):
        make_scenario("circle_crossing", width=3)
    with pytest.raises(ValueError, match="pillar"):
        PillarCrossing(pillar_radius=5)


def _drawn(scenario, seed, n, randomize, draw_ahead):
    """The layout's arrays, or the error message where the humans do not fit."""
    try:
        layout = scenario.generate(
            np.random.RandomState(seed), n, ROBOT, HUMAN, randomize, draw_ahead=draw_ahead
        )
    except ValueError as err:
        return str(err)
    return np.concatenate([layout.human_starts.ravel(), layout.human_goals.ravel(), layout.human_radii,
                           layout.human_v_prefs])  # fmt: skip


class _OwnPlacement(CircleCrossing):
    """A user scenario with its own placement: it must not run the built-in kernel."""

    def _place_human(self, rng, placed, radius, v_pref, index):
        start = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3)])
        return start, -start


@pytest.mark.parametrize(
    "scenario",
    [CircleCrossing(), SquareCrossing(), PillarCrossing(), Corridor(), CircleCrossing(3.0)],
    ids=repr,
)
@pytest.mark.parametrize("n, randomize", [(5, False), (5, True), (10, True), (12, False)])
def test_compiled_placement_equals_the_python_one(scenario, n, randomize):
    # draw_ahead runs the numba kernel on drawn-ahead values; it must replay CrowdNav's call-by-call draws
    for seed in range(1000, 1150):
        python, compiled = (_drawn(scenario, seed, n, randomize, ahead) for ahead in (False, True))
        np.testing.assert_array_equal(python, compiled)


def test_compiled_placement_reports_an_impossible_layout_like_python():
    with pytest.raises(ValueError, match="could not place human"):
        CircleCrossing(circle_radius=1.0).generate(
            np.random.RandomState(0), 40, ROBOT, HUMAN, draw_ahead=True
        )


def test_a_subclass_with_its_own_placement_keeps_it():
    scenario = _OwnPlacement()
    a = scenario.generate(np.random.RandomState(3), 5, ROBOT, HUMAN)
    b = scenario.generate(np.random.RandomState(3), 5, ROBOT, HUMAN, draw_ahead=True)
    np.testing.assert_array_equal(a.human_starts, b.human_starts)
    assert not scenario._compiled() and CircleCrossing()._compiled() and PillarCrossing()._compiled()


def test_draw_streams_are_randomstate_streams():
    seeds = np.array([0, 1, 1000, 2**31 - 2, 2**32 - 1, 123456789])
    draws = placement.draw_streams(seeds, 300)
    for seed, row in zip(seeds, draws, strict=True):
        np.testing.assert_array_equal(row, np.random.RandomState(int(seed)).random_sample(300))


class _OwnGenerate(CircleCrossing):
    """A user scenario whose generate() is its own: generate_many must call it."""

    def generate(self, rng, n_humans, robot, human, randomize_attributes=False, *, draw_ahead=False):
        layout = super().generate(rng, n_humans, robot, human, randomize_attributes)
        layout.human_starts = layout.human_starts + 0.25
        layout.obstacles = [np.array([[0.0, 0.0], [1.0, 0.0]])]
        return layout


def _case_by_case(scenario, seeds, n, randomize):
    layouts = [scenario.generate(np.random.RandomState(s), n, ROBOT, HUMAN, randomize) for s in seeds]
    return LayoutBatch.stack(layouts)


@pytest.mark.parametrize(
    "scenario",
    [CircleCrossing(), SquareCrossing(), PillarCrossing(), Corridor(), CircleCrossing(3.0), _OwnPlacement(),
     _OwnGenerate()],
    ids=repr,
)  # fmt: skip
@pytest.mark.parametrize("n, randomize", [(5, False), (5, True), (10, True)])
def test_generate_many_equals_generate_case_by_case(scenario, n, randomize, monkeypatch):
    # many cases drawn together (one compiled draw and one placement call) give each case's layout bit for bit
    seeds = np.array(
        [s for s in range(1000, 1150) if not isinstance(_drawn(scenario, s, n, randomize, False), str)]
    )
    assert len(seeds) > 50  # crowds that fit (a batch with one that does not raises, as generate() does)
    one_case, draw_streams = [], placement.draw_streams
    monkeypatch.setattr(
        scenario,
        "generate",
        lambda *a, generate=scenario.generate, **k: one_case.append(1) or generate(*a, **k),
    )
    monkeypatch.setattr(
        placement, "draw_streams", lambda seeds, count: draws.append(len(seeds)) or draw_streams(seeds, count)
    )
    draws: list[int] = []
    together = scenario.generate_many(seeds, n, ROBOT, HUMAN, randomize)
    monkeypatch.undo()
    expected = _case_by_case(scenario, seeds, n, randomize)
    for name in ("starts", "goals", "radii", "v_prefs"):
        np.testing.assert_array_equal(getattr(together, name), getattr(expected, name), err_msg=name)
    for got, want in zip(together.obstacles, expected.obstacles, strict=True):
        assert len(got) == len(want) and all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))
    layout = together.layout(7)
    assert isinstance(layout, Layout) and layout.n_humans == n
    np.testing.assert_array_equal(layout.human_starts, expected.starts[7, 1:])
    if isinstance(scenario, (_OwnPlacement, _OwnGenerate)):
        assert len(one_case) == len(seeds) and not draws  # their own placement or generate, case by case
    else:
        assert not one_case and draws[0] == len(seeds)  # all cases drawn together
        if isinstance(scenario, CircleCrossing) and scenario.circle_radius == 3.0 and n == 10:
            assert len(draws) > 1 and draws[-1] < len(seeds)  # crowded: cases drawn again, longer


def test_generate_many_refuses_what_randomstate_refuses():
    with pytest.raises(ValueError):
        CircleCrossing().generate_many([1000, -1], 5, ROBOT, HUMAN)
    with pytest.raises(ValueError, match="could not place human"):
        CircleCrossing(circle_radius=1.0).generate_many([0, 1], 40, ROBOT, HUMAN)
    with pytest.raises(ValueError, match="as many humans"):
        LayoutBatch.stack([_layout(CircleCrossing(), 0, n=3), _layout(CircleCrossing(), 0, n=4)])
