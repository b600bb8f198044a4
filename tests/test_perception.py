"""crowdsim.perception: the tracker's guarantees, the detectors, the wrapper's contract and its errors."""

from __future__ import annotations

import dataclasses
import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import crowdsim  # noqa: F401  (registers the environments)
from crowdsim import ORCAPolicy
from crowdsim.perception import (
    PRESETS,
    LidarDetector,
    MultiObjectTracker,
    ParametricDetector,
    PerceivedCrowd,
    PerceptionInfo,
    TrackerConfig,
    perceived_rollout,
)
from crowdsim.rollout import summarize

DT = 0.25


def _walkers(steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Three pedestrians at constant velocity: positions (steps, 3, 2) and their velocities (3, 2)."""
    start = np.array([[0.0, 0.0], [3.0, 1.0], [-2.0, 4.0]])
    velocity = np.array([[1.0, 0.0], [-0.5, 0.7], [0.2, -0.9]])
    return start + DT * np.arange(steps)[:, None, None] * velocity, velocity


def _matched(tracks, truth: np.ndarray) -> np.ndarray:
    """Track indices ordered like the true pedestrians (nearest track to each)."""
    distance = np.hypot(*(tracks.positions[:, None] - truth[None]).transpose(2, 0, 1))
    return distance.argmin(axis=0)


def test_tracker_recovers_positions_and_velocities_on_clean_input():
    positions, velocity = _walkers(20)
    tracker = MultiObjectTracker(dt=DT, measurement_std=0.05, birth_hits=3, death_misses=2)
    for frame in positions:
        tracks = tracker.step(frame)
    assert len(tracks.ids) == 3
    order = _matched(tracks, positions[-1])
    # stated tolerances after 20 clean frames: 1 cm in position, 5 cm/s in velocity
    np.testing.assert_allclose(tracks.positions[order], positions[-1], atol=0.01)
    np.testing.assert_allclose(tracks.velocities[order], velocity, atol=0.05)


def test_tracks_are_confirmed_after_k_hits_only():
    positions, _ = _walkers(5)
    tracker = MultiObjectTracker(dt=DT, birth_hits=3)
    counts = [len(tracker.step(frame).ids) for frame in positions]
    assert counts == [0, 0, 3, 3, 3]


def test_false_positives_shorter_than_k_frames_never_become_tracks():
    positions, _ = _walkers(30)
    rng = np.random.default_rng(0)
    k = 3
    tracker = MultiObjectTracker(dt=DT, birth_hits=k, death_misses=3)
    ghost = None
    for t, frame in enumerate(positions):
        # a ghost appears at a fresh place, stays k - 1 frames, then jumps elsewhere
        if t % (k - 1) == 0:
            ghost = rng.uniform(10.0, 20.0, 2) * rng.choice([-1, 1], 2)
        tracks = tracker.step(np.vstack([frame, ghost]), np.array([0, 1, 2, -1]))
        assert (tracks.sources >= 0).all(), f"a clutter detection became a track at frame {t}"
    assert len(tracks.ids) == 3


def test_missed_pedestrian_is_carried_by_prediction_for_m_frames():
    m = 4
    positions, velocity = _walkers(30)
    tracker = MultiObjectTracker(dt=DT, measurement_std=0.05, birth_hits=2, death_misses=m)
    for frame in positions[:15]:
        tracks = tracker.step(frame)
    lost_id = tracks.ids[_matched(tracks, positions[14])[0]]
    for t in range(15, 15 + m):
        tracks = tracker.step(positions[t, 1:])  # pedestrian 0 is not detected
        assert lost_id in tracks.ids, f"track dropped after {t - 14} misses (m = {m})"
        carried = tracks.positions[list(tracks.ids).index(lost_id)]
        np.testing.assert_allclose(carried, positions[t, 0], atol=0.05)  # predicted along its velocity
    tracks = tracker.step(positions[15 + m, 1:])
    assert lost_id not in tracks.ids


def test_parametric_detector_is_deterministic_per_seed():
    detector = PRESETS["harsh"].detector
    humans = _walkers(1)[0][0]

    def frames(seed):
        rng = np.random.default_rng(seed)
        sites = detector.start(rng, np.zeros(2), 0.0)
        return [detector.detect(rng, np.zeros(2), 0.0, humans, sites) for _ in range(5)]

    first, again, other = frames(3), frames(3), frames(4)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a.positions, b.positions)
    assert any(
        len(a.positions) != len(b.positions) or not np.allclose(a.positions, b.positions)
        for a, b in zip(first, other, strict=True)
    )


def test_parametric_detector_respects_range_and_field_of_view():
    detector = ParametricDetector(max_range=5.0, fov_deg=90.0)
    humans = np.array([[3.0, 0.0], [0.0, 3.0], [-3.0, 0.0], [6.0, 0.0], [2.0, 1.0]])
    found = detector.detect(np.random.default_rng(0), np.zeros(2), 0.0, humans, np.zeros((0, 2)))
    assert sorted(found.sources.tolist()) == [0, 4]


@pytest.mark.parametrize("level", ["none", "paper", "lidar"])
def test_wrapper_passes_check_env_and_keeps_the_space(level):
    base = gym.make("crowdsim/CircleCrossing-v0")
    env = PerceivedCrowd(base, level=level)
    assert env.observation_space == base.observation_space
    check_env(env.unwrapped)
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=1000)
    assert env.observation_space.contains(obs)
    assert info["perception"].n_tracks == obs["mask"].sum()


def test_none_level_is_the_true_observation():
    env = PerceivedCrowd(gym.make("crowdsim/CircleCrossing-v0"), level="none")
    obs, _ = env.reset(seed=1003)
    for _ in range(5):
        obs, *_ = env.step(np.array([0.7, 0.1]))
    truth = {k: v[0] for k, v in env.unwrapped.sim.observe().items()}
    for key in truth:
        np.testing.assert_array_equal(obs[key], truth[key])


def test_wrapper_is_deterministic_per_seed_and_differs_across_seeds():
    def run(seed):
        env = PerceivedCrowd(gym.make("crowdsim/CircleCrossing-v0"), level="harsh", seed=seed)
        obs, _ = env.reset(seed=1001)
        out = [obs["humans"].copy()]
        for _ in range(8):
            obs, *_ = env.step(np.array([0.8, 0.0]))
            out.append(obs["humans"].copy())
        return np.stack(out)

    np.testing.assert_array_equal(run(0), run(0))
    assert not np.array_equal(run(0), run(1))


def test_ideal_tracks_follow_the_true_crowd():
    env = PerceivedCrowd(gym.make("crowdsim/CircleCrossing-v0"), level="ideal")
    env.reset(seed=1002)
    for _ in range(12):
        _, _, terminated, truncated, info = env.step(np.array([0.5, 0.0]))
    state = env.unwrapped.state()
    perception = info["perception"]
    assert perception.missed == 0 and perception.false_tracks == 0
    order = perception.track_sources.argsort()
    np.testing.assert_allclose(perception.track_positions[order], state["human_positions"], atol=0.05)
    np.testing.assert_allclose(perception.track_velocities[order], state["human_velocities"], atol=0.25)


def test_lidar_sees_people_and_turns_a_pillar_into_clutter_or_nothing():
    env = PerceivedCrowd(gym.make("crowdsim/PillarCrossing-v0"), level="lidar")
    _, info = env.reset(seed=1000)
    detections = info["perception"]
    assert detections.n_detections > 0
    detector = env.config.detector
    ranges, hits, _ = detector.scan(env.unwrapped.world, np.random.default_rng(0), 0.0)
    assert (hits == -1).any() and (hits > 0).any()  # the pillar and pedestrians both reflect rays
    assert np.nanmin(ranges) > env.unwrapped.state()["robot_radius"]  # never the robot itself


def test_lidar_occlusion_hides_a_pedestrian_behind_another():
    from crowdsim.scenarios import Layout

    layout = Layout(
        robot_start=np.array([0.0, -4.0]),
        robot_goal=np.array([0.0, 4.0]),
        robot_radius=0.3,
        robot_v_pref=1.0,
        human_starts=np.array([[0.0, -2.0], [0.0, 0.0]]),
        human_goals=np.array([[0.0, -2.0], [0.0, 0.0]]),
        human_radii=np.array([0.3, 0.3]),
        human_v_prefs=np.array([1.0, 1.0]),
    )
    env = PerceivedCrowd(gym.make("crowdsim/CircleCrossing-v0", human_num=2), level="lidar", range_std=0.0)
    _, info = env.reset(options={"layout": layout})
    assert info["perception"].detection_sources.tolist() == [0]  # the far one is in the near one's shadow


def test_perceived_rollout_gives_episodes_with_tracks():
    episodes = perceived_rollout(
        ORCAPolicy(), [1000, 1001], env_kwargs={"scenario": "circle_crossing"}, level="paper"
    )
    assert [e.case_seed for e in episodes] == [1000, 1001]
    summary = summarize(episodes)
    assert summary["episodes"] == 2
    for episode in episodes:
        steps = len(episode.rewards)
        assert episode.robot.shape == (steps + 1, 2)
        assert episode.extras["tracks"].shape == (steps, 5, 2)
    none = perceived_rollout(ORCAPolicy(), [1000], env_kwargs={"scenario": "circle_crossing"}, level="none")
    from crowdsim.rollout import rollout

    clean = rollout(ORCAPolicy(), [1000], env_kwargs={"scenario": "circle_crossing"})
    np.testing.assert_allclose(none[0].robot, clean[0].robot)


@pytest.mark.parametrize(
    ("params", "message"),
    [
        ({"miss_prob": 1.5}, "miss_prob"),
        ({"miss_prob": -0.1}, "miss_prob"),
        ({"clutter_rate": -1.0}, "clutter_rate"),
        ({"position_std": -0.1}, "position_std"),
        ({"static_clutter_prob": 2.0}, "static_clutter_prob"),
        ({"fov_deg": 0.0}, "fov_deg"),
        ({"birth_hits": 0}, "birth_hits"),
        ({"death_misses": -1}, "death_misses"),
        ({"measurement_std": 0.0}, "measurement_std"),
        ({"warmup_frames": -1}, "warmup_frames"),
        ({"bogus": 1}, "bogus"),
    ],
)
def test_bad_parameters_are_clear_errors(params, message):
    with pytest.raises(ValueError, match=message):
        PerceivedCrowd(gym.make("crowdsim/CircleCrossing-v0"), level="paper", **params)


def test_bad_levels_and_detector_arguments():
    env = gym.make("crowdsim/CircleCrossing-v0")
    with pytest.raises(ValueError, match="unknown perception level"):
        PerceivedCrowd(env, level="foggy")
    with pytest.raises(ValueError, match="takes no parameters"):
        PerceivedCrowd(env, level="none", miss_prob=0.1)
    with pytest.raises(TypeError, match="crowdsim environment"):
        PerceivedCrowd(gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="max_width"):
        LidarDetector(min_width=1.0, max_width=0.5)
    with pytest.raises(ValueError, match="finite max_range"):
        ParametricDetector(clutter_rate=1.0)
    with pytest.raises(ValueError, match="finite"):
        MultiObjectTracker(TrackerConfig()).step(np.array([[np.nan, 0.0]]))


def test_perception_does_not_import_torch():
    import subprocess
    import sys

    code = (
        "import sys, crowdsim.perception, gymnasium as gym; "
        "crowdsim.perception.PerceivedCrowd(gym.make('crowdsim/PillarCrossing-v0'), 'lidar').reset(seed=1000); "
        "assert 'torch' not in sys.modules, 'torch imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_study_replays_dataset_episodes_through_the_wrapper(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    from sb3_crowdswitch.datasets import collect
    from sb3_crowdswitch.perception_study import perceived_dataset_states

    dataset = collect("crowdsim/SquareCrossing-v0", 2, dataset_id="test/perceived-v0")
    episodes, deviation = perceived_dataset_states(dataset, {"scenario": "square_crossing"}, "paper")
    assert deviation < 1e-4  # the replay is the recorded episode
    recorded = list(dataset.iterate_episodes())
    for replayed, original in zip(episodes.iterate_episodes(), recorded, strict=True):
        assert replayed.observations["humans"].shape == original.observations["humans"].shape
        assert not np.allclose(replayed.observations["humans"], original.observations["humans"])


def test_lidar_detections_follow_the_moving_crowd():
    env = PerceivedCrowd(gym.make("crowdsim/CircleCrossing-v0"), level="lidar", range_std=0.0)
    env.reset(seed=1000)
    for _ in range(16):
        _, _, _, _, info = env.step(np.array([0.5, 0.0]))
    detections, state = info["perception"], env.unwrapped.state()
    people = detections.detection_sources >= 0
    assert people.any()
    truth = state["human_positions"][detections.detection_sources[people]]
    # a cluster's centre estimate is within 10 cm of the body it came from
    assert np.hypot(*(detections.detections[people] - truth).T).max() < 0.1


def test_gate_shortcut_takes_the_assignment_the_hungarian_solver_takes():
    from scipy.optimize import linear_sum_assignment

    from crowdsim.perception.tracker import _INFEASIBLE, _predict_and_gate

    rng = np.random.default_rng(3)
    shortcuts = 0
    for _ in range(300):
        tracker = MultiObjectTracker(dt=DT, measurement_std=0.2, birth_hits=2)
        people = rng.uniform(-3, 3, (rng.integers(1, 7), 2))
        for _ in range(3):
            tracker.step(people + rng.normal(0, 0.1, people.shape))
        z = np.vstack([people, rng.uniform(-3, 3, (rng.integers(0, 3), 2))]) + rng.normal(0, 0.3, (1, 2))
        tracker._reserve(len(z))
        state, books = tracker._state.copy(), tracker._books.copy()
        count = _predict_and_gate(
            state, books, len(tracker), z, tracker._constants, tracker._costs, tracker._pairs
        )
        gated = tracker._costs[: len(tracker), : len(z)]
        rows, cols = linear_sum_assignment(gated)
        hungarian = {(r, c) for r, c in zip(rows, cols, strict=True) if gated[r, c] < _INFEASIBLE}
        if count >= 0:
            shortcuts += 1
            assert {tuple(pair) for pair in tracker._pairs[:count].tolist()} == hungarian
    assert 0 < shortcuts < 300  # both the shortcut and the solver were exercised


def test_fused_parametric_path_equals_the_parts():
    fused = PerceivedCrowd(gym.make("crowdsim/CircleCrossing-v0"), level="harsh", seed=2)
    parts = PerceivedCrowd(gym.make("crowdsim/CircleCrossing-v0"), level="harsh", seed=2)
    fused.reset(seed=1004)
    parts.reset(seed=1004)
    for _ in range(25):
        obs, _, terminated, truncated, info = fused.step(np.array([0.6, 0.1]))
        raw, *_ = parts.env.step(np.array([0.6, 0.1]))
        state = parts.unwrapped.state()
        detections, tracks = parts.perceive(state)
        expected = parts.crowd_observation(raw, state, tracks)
        for key in expected:
            np.testing.assert_array_equal(obs[key], expected[key])
        np.testing.assert_array_equal(info["perception"].detections, detections.positions)
        np.testing.assert_array_equal(info["perception"].track_ids, tracks.ids)
        np.testing.assert_array_equal(info["perception"].track_velocities, tracks.velocities)
        if terminated or truncated:
            break


@pytest.mark.parametrize(
    ("scenario", "level", "params"),
    [
        ("CircleCrossing-v0", "none", {}),
        ("CircleCrossing-v0", "lidar", {}),
        ("CircleCrossing-v0", "lidar", {"miss_prob": 0.3}),
        ("PillarCrossing-v0", "lidar", {"range_std": 0.0, "miss_prob": 0.2}),
        ("PillarCrossing-v0", "paper", {}),
    ],
)
def test_fast_paths_equal_the_parts(scenario, level, params):
    # the truth read from the batch's arrays and the fused LiDAR kernel (its uniforms drawn by one call)
    # give the observation and info["perception"] of perceive() + crowd_observation(), field by field
    from crowdsim.perception.wrapper import _info

    fused = PerceivedCrowd(gym.make(f"crowdsim/{scenario}"), level=level, seed=4, **params)
    parts = PerceivedCrowd(gym.make(f"crowdsim/{scenario}"), level=level, seed=4, **params)
    fused.reset(seed=1002)
    parts.reset(seed=1002)
    for _ in range(30):
        obs, _, terminated, truncated, info = fused.step(np.array([0.5, -0.2]))
        raw, *_ = parts.env.step(np.array([0.5, -0.2]))
        state = parts.unwrapped.state()
        detections, tracks = parts.perceive(state)
        expected = raw if level == "none" else parts.crowd_observation(raw, state, tracks)
        for key in expected:
            np.testing.assert_array_equal(obs[key], expected[key], strict=True)
        got, want = info["perception"], _info(detections, tracks, len(state["human_positions"]))
        for name in PerceptionInfo.__dataclass_fields__:
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), strict=True)
        if terminated or truncated:
            break


def test_packed_perception_info_reads_like_a_built_one():
    env = PerceivedCrowd(gym.make("crowdsim/CircleCrossing-v0"), level="harsh", seed=1)
    env.reset(seed=1001)
    for _ in range(8):
        *_, info = env.step(np.array([0.6, 0.0]))
    packed = info["perception"]
    built = PerceptionInfo(**{name: getattr(packed, name) for name in PerceptionInfo.__dataclass_fields__})
    assert packed == built and repr(packed) == repr(built)
    assert pickle.loads(pickle.dumps(packed)) == built
    assert dataclasses.replace(packed, missed=7).missed == 7
    assert packed.n_tracks == len(built.track_positions) and packed.track_positions.flags.c_contiguous
    assert packed.track_positions is not packed.track_velocities and packed.track_positions.base is None
    with pytest.raises(AttributeError, match="no attribute 'tracks'"):
        packed.tracks  # noqa: B018


def test_parametric_frame_is_the_model_on_numpys_draws():
    # one frame's numbers are one block of numpy uniforms: a miss draw per pedestrian, then a pair per
    # pedestrian for its noise (Box-Muller); the kernel must apply the model to them pedestrian by pedestrian
    detector = ParametricDetector(position_std=0.1, miss_prob=0.3)
    humans = np.random.default_rng(5).uniform(-5.0, 5.0, (40, 2))
    ours, theirs = np.random.default_rng(11), np.random.default_rng(11)
    for _ in range(10):
        found = detector.detect(ours, np.zeros(2), 0.0, humans, np.zeros((0, 2)))
        u = theirs.random(3 * len(humans))
        seen = np.flatnonzero(u[: len(humans)] >= 0.3)
        pairs = u[len(humans) :].reshape(-1, 2)
        radius, angle = np.sqrt(-2.0 * np.log1p(-pairs[:, 0])), 2.0 * np.pi * pairs[:, 1]
        noise = np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)
        np.testing.assert_array_equal(found.sources, seen)
        np.testing.assert_allclose(found.positions, humans[seen] + noise[seen] * 0.1, rtol=0, atol=1e-12)
    assert ours.random() == theirs.random()  # and the generator is left where numpy's own calls leave it


def test_clutter_and_sites_follow_their_draws():
    detector = ParametricDetector(clutter_rate=2.0, static_clutter=3, static_clutter_prob=0.5, max_range=6.0)
    rng = np.random.default_rng(2)
    sites = detector.start(rng, np.zeros(2), 0.0)
    counts = []
    for _ in range(400):
        frame = detector.detect(rng, np.zeros(2), 0.3, np.zeros((0, 2)), sites)
        assert (frame.sources == -1).all() and (np.hypot(*frame.positions.T) <= 6.0 + 1e-12).all()
        counts.append(len(frame.positions))
    # Poisson(2) clutter plus 3 sites firing with p 0.5: a mean of 3.5 per frame
    assert abs(np.mean(counts) - 3.5) < 0.25


def test_numpy_trig_is_libm_where_the_kernels_rely_on_it():
    # the kernels take libm's cos and sin (math.cos in numba) where the numpy code they replace took
    # np.cos / np.sin (clutter angles, the goal frame's rotation): bit-identical only while they agree
    import math

    from numba import njit

    @njit
    def trig(values):
        out = np.empty((2, values.shape[0]))
        for i in range(values.shape[0]):
            out[0, i], out[1, i] = math.cos(values[i]), math.sin(values[i])
        return out

    values = np.random.default_rng(0).uniform(-4.0, 4.0, 20000)
    ours = trig(values)
    np.testing.assert_array_equal(ours[0], np.cos(values))
    np.testing.assert_array_equal(ours[1], np.sin(values))


@pytest.mark.parametrize("scenario", ["CircleCrossing", "PillarCrossing"])
@pytest.mark.parametrize(("fov_deg", "n_rays"), [(270.0, 360), (360.0, 361)])
def test_lidar_scan_is_what_pymunk_reports_for_every_ray(scenario, fov_deg, n_rays):
    # rays are cast against the discs and the obstacles in a kernel, each shape only at the rays in its
    # angular shadow: the scan must be pymunk's segment_query_first ray by ray
    from dataclasses import replace

    from crowdsim.perception.detector import _RAY_START_MARGIN, _SENSOR_FILTER

    env = PerceivedCrowd(gym.make(f"crowdsim/{scenario}-v0"), level="lidar", fov_deg=fov_deg, n_rays=n_rays)
    env.reset(seed=1001)
    detector = env.config.detector
    clean = replace(detector, range_std=0.0)
    obstacle_returns = 0
    for step in range(12):
        env.step(np.array([0.6, 0.3 * np.sin(step)]))
        world, heading = env.unwrapped.world, 0.4 * step
        ranges, hits, _ = clean.scan(world, np.random.default_rng(step), heading)
        cos, sin = detector.ray_directions(heading)
        space, (x0, y0) = world.space, world.positions[0].tolist()
        start, far = world.radii[0] + _RAY_START_MARGIN, detector.max_range
        expected = np.full(n_rays, np.inf)
        labels = np.full(n_rays, -1)
        for k, (c, s) in enumerate(zip(cos.tolist(), sin.tolist(), strict=True)):
            info = space.segment_query_first(
                (x0 + start * c, y0 + start * s), (x0 + far * c, y0 + far * s), 0.0, _SENSOR_FILTER
            )
            if info is not None:
                expected[k] = start + info.alpha * (far - start)
                labels[k] = getattr(info.shape, "agent_index", -1)
        np.testing.assert_array_equal(hits, labels)
        np.testing.assert_array_equal(ranges, expected)
        hit = np.isfinite(expected)
        obstacle_returns += int((hit & (labels == -1)).sum())
        # range noise: Box-Muller on one uniform per ray (by pairs), drawn by numpy's random()
        noisy, _, _ = detector.scan(world, np.random.default_rng(step), heading)
        u = np.random.default_rng(step).random(n_rays + n_rays % 2)
        radius, angle = np.sqrt(-2.0 * np.log1p(-u[0::2])), 2.0 * np.pi * u[1::2]
        normal = np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1).ravel()[:n_rays]
        np.testing.assert_allclose(
            noisy[hit] - ranges[hit], detector.range_std * normal[hit], rtol=0, atol=1e-12
        )
        assert np.isinf(noisy[~hit]).all()
    assert (obstacle_returns > 0) == (scenario == "PillarCrossing")  # the pillar was in the rays' way


def test_a_copied_wrapper_draws_from_its_own_generator():
    import copy

    env = PerceivedCrowd(gym.make("crowdsim/CircleCrossing-v0"), level="harsh")
    env.reset(seed=1002)
    twin = copy.deepcopy(env)
    assert twin._rng is not env._rng
    for _ in range(6):
        ours, *_ = env.step(np.array([0.5, 0.1]))
        theirs, *_ = twin.step(np.array([0.5, 0.1]))
        np.testing.assert_array_equal(ours["humans"], theirs["humans"])


def _pymunk_alphas(space, origins, ends, sensor_filter):
    out = []
    for a, b in zip(origins.tolist(), ends.tolist(), strict=True):
        info = space.segment_query_first(tuple(a), tuple(b), 0.0, sensor_filter)
        out.append((np.inf, -2) if info is None else (info.alpha, getattr(info.shape, "agent_index", -1)))
    return np.array([a for a, _ in out]), np.array([h for _, h in out])


@pytest.mark.parametrize("scenario", ["PillarCrossing", "Corridor"])
def test_obstacle_kernel_is_pymunks_query_for_random_rays(scenario):
    # rays from everywhere (inside the pillar, along and across the walls, through the crowd) against the
    # world's static shapes and discs: the kernel's fraction and shape are pymunk's, bit for bit
    from crowdsim.perception.detector import _SENSOR_FILTER, _cast, obstacle_geometry

    env = gym.make(f"crowdsim/{scenario}-v0")
    env.reset(seed=1003)
    world = env.unwrapped.world
    space, geometry = world.space, obstacle_geometry(world.obstacle_shapes)
    rng = np.random.default_rng(1)
    centers, radii = world.positions, np.asarray(world.radii)
    for trial in range(6):
        # the first origin is the pillar's centre: rays that start inside a shape hit it at once
        x0, y0 = (0.4, 0.3) if trial == 0 else rng.uniform(-5.0, 5.0, 2)
        angles = rng.uniform(-np.pi, np.pi, 150)
        cos, sin = np.cos(angles), np.sin(angles)
        start, far = float(rng.uniform(0.0, 0.5)), float(rng.uniform(1.0, 12.0))
        ranges, hits = _cast(centers, radii, tuple(geometry), x0, y0, start, far, cos, sin, -1, (0.0, 0.0))
        origins = np.stack([x0 + start * cos, y0 + start * sin], axis=1)
        alphas, labels = _pymunk_alphas(
            space, origins, np.stack([x0 + far * cos, y0 + far * sin], 1), _SENSOR_FILTER
        )
        np.testing.assert_array_equal(np.where(labels == -2, -1, labels), hits)
        np.testing.assert_array_equal(
            np.where(np.isinf(alphas), np.inf, start + alphas * (far - start)), ranges
        )
    assert (hits == -1).any()


def test_obstacle_kernel_matches_pymunk_on_rounded_shapes():
    # segments with thickness and polygons with rounded corners take chipmunk's cap and bevel queries
    import pymunk

    from crowdsim.perception.detector import _cast, obstacle_geometry

    space = pymunk.Space()
    shapes = [
        pymunk.Segment(space.static_body, (-2.0, 1.0), (2.0, 1.5), 0.15),
        pymunk.Poly(space.static_body, [(1.0, -1.0), (2.5, -0.5), (2.0, -2.0), (1.2, -2.2)], radius=0.1),
        pymunk.Segment(space.static_body, (-3.0, -2.0), (-3.0, 2.0), 0.0),
    ]
    space.add(*shapes)
    geometry = obstacle_geometry(shapes)
    rng = np.random.default_rng(4)
    no_discs = (np.zeros((0, 2)), np.zeros(0))
    for _ in range(8):
        x0, y0 = rng.uniform(-3.5, 3.5, 2)
        angles = rng.uniform(-np.pi, np.pi, 200)
        cos, sin = np.cos(angles), np.sin(angles)
        ranges, hits = _cast(*no_discs, tuple(geometry), x0, y0, 0.0, 8.0, cos, sin, -1, (0.0, 0.0))
        ends = np.stack([x0 + 8.0 * cos, y0 + 8.0 * sin], axis=1)
        origins = np.tile([x0, y0], (len(angles), 1))
        alphas, _ = _pymunk_alphas(space, origins, ends, pymunk.ShapeFilter())
        np.testing.assert_array_equal(np.where(np.isinf(alphas), np.inf, alphas * 8.0), ranges)
        assert ((hits == -1) | np.isinf(ranges)).all()


def test_study_caches_each_evaluation_by_what_produced_it(tmp_path):
    from sb3_crowdswitch.perception_study import _cached
    from sb3_crowdswitch.reproduce import Cache

    seeds, options, calls = [1000, 1001], {"scenario": "circle_crossing"}, []

    def compute():
        calls.append(1)
        return perceived_rollout(ORCAPolicy(), seeds, env_kwargs=options, level="paper")

    cache = Cache(tmp_path)
    first, episode = _cached(cache, "paper", "ORCA", "orca", seeds, options, compute)
    again, stored = _cached(cache, "paper", "ORCA", "orca", seeds, options, compute)
    assert len(calls) == 1 and again == first and stored.case_seed == episode.case_seed == 1000
    np.testing.assert_array_equal(stored.extras["tracks"], episode.extras["tracks"])
    assert 0.0 <= first["success"] <= 1.0 and first["n_detections"] > 0
    _cached(cache, "paper", "ORCA", "another policy", seeds, options, compute)
    _cached(cache, "paper", "ORCA", "orca", seeds[:1], options, compute)
    assert len(calls) == 3


def test_study_evaluates_the_named_rules_on_the_tracked_crowd():
    from sb3_crowdswitch.perception_study import methods
    from sb3_crowdswitch.triggers import NeverSwitch

    chosen = methods({"train_env": "crowdsim/SquareCrossing-v0"}, ORCAPolicy(), "model", {}, {})
    policy, identity = chosen["proposed (clearance)"]
    assert isinstance(policy.administrator, NeverSwitch)
    assert policy.trigger_names and identity[0] == "model"
    assert {"ORCA", "learning"} <= set(chosen)


def test_the_gap_test_from_squares_is_hypots():
    from crowdsim.perception.clustering import _farther, _square_bounds

    rng = np.random.default_rng(3)
    angle = rng.random(4000) * 2 * np.pi
    for gap in (0.25, 1e-3, 3.0, 1e-101, 1e101, 5e-324):
        near, far = _square_bounds(gap)
        # distances within a few units in the last place of the gap, and spread far around it
        for radius in (gap * (1 + (rng.random(4000) - 0.5) * 1e-14), gap * 10 ** (rng.random(4000) * 8 - 4)):
            for dx, dy in zip(radius * np.cos(angle), radius * np.sin(angle), strict=True):
                assert _farther(dx, dy, gap, near, far) == (np.hypot(dx, dy) > gap)
        for dx, dy in ((0.0, 0.0), (np.inf, 0.0), (np.nan, 1.0), (5e-324, 0.0), (1e200, 1e200)):
            assert _farther(dx, dy, gap, near, far) == (np.hypot(dx, dy) > gap)


def _lidar_run(env, steps: int, perceive_every: int) -> list[np.ndarray]:
    """Crowd rows and tracks of ``steps`` steps, with a ``perceive`` call outside them every few steps."""
    seen = []
    env.reset(seed=1003)
    for t in range(steps):
        if t % perceive_every == 2:
            _, tracks = env.perceive(env.unwrapped.state())
            seen.append(tracks.positions)
        obs, *_, info = env.step(np.array([0.6, 0.1]))
        seen += [obs["humans"], info["perception"].detections, info["perception"].track_velocities]
    return seen


@pytest.mark.parametrize("params", [{}, {"miss_prob": 0.2, "n_rays": 181}])
def test_lidar_block_draws_equal_scan_by_scan_draws(monkeypatch, params):
    import crowdsim.perception.wrapper as wrapper

    blocked = PerceivedCrowd(gym.make("crowdsim/CircleCrossing-v0"), level="lidar", seed=2, **params)
    assert blocked._scan_frames > 1
    monkeypatch.setattr(wrapper, "_SCAN_BLOCK", 1)  # one scan per draw: the generator never runs ahead
    single = PerceivedCrowd(gym.make("crowdsim/CircleCrossing-v0"), level="lidar", seed=2, **params)
    assert single._scan_frames == 1
    # perceive() draws outside the fused steps, mid block: the generator is wound back first
    for ours, theirs in zip(_lidar_run(blocked, 14, 5), _lidar_run(single, 14, 5), strict=True):
        assert ours.tobytes() == theirs.tobytes()
    blocked._rewind_scan_draws()
    single._rewind_scan_draws()
    assert blocked._rng.bit_generator.state == single._rng.bit_generator.state


def test_a_copied_lidar_wrapper_goes_on_as_the_original():
    import copy

    env = PerceivedCrowd(gym.make("crowdsim/CircleCrossing-v0"), level="lidar")
    env.reset(seed=1004)
    for _ in range(3):  # mid block: the copy must read its own block
        env.step(np.array([0.5, 0.1]))
    twin = copy.deepcopy(env)
    for _ in range(8):
        ours, *_, info = env.step(np.array([0.5, 0.1]))
        theirs, *_, twin_info = twin.step(np.array([0.5, 0.1]))
        np.testing.assert_array_equal(ours["humans"], theirs["humans"])
        assert info["perception"] == twin_info["perception"]
