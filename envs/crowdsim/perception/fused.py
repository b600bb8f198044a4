"""A perceived step in one kernel call: a single-world batch's arrays detected (parametric frame or
LiDAR scan), tracked and turned into the observation's crowd rows, the Hungarian solver called back from
the kernel when detections compete; :class:`~crowdsim.perception.wrapper.PerceivedCrowd` runs its steps
through :func:`_detect_and_track` and :func:`_scan_and_track`."""

from __future__ import annotations

import math

import numpy as np
from numba import objmode
from scipy.optimize import linear_sum_assignment

from crowdsim.compiled import compiled
from crowdsim.observation import fill_crowd_rows
from crowdsim.perception.info import _track_counts
from crowdsim.perception.lidar import lidar_frame
from crowdsim.perception.parametric import parametric_frame
from crowdsim.perception.tracker import _COMPETING, _gated_pairs, _predict_and_gate, _update_and_select

#: the fused kernel's status when the tracker needs room for the frame's detections first
_RESERVE = -3
_NO_PAIRS = np.zeros(0, dtype=np.int64)
_NO_MOTION = np.zeros((0, 4))


@compiled
def _crowd(positions, velocities, goals, radii, track_radius, rows, mask):
    """The crowd rows' arguments of :func:`_update_and_rows` from a single-world batch's arrays: the robot
    (agent 0), its goal direction (libm's atan2; the sensor's heading too: the robot faces its goal), the
    tracks' radius, the pedestrians' count and the rows to fill."""
    robot, goal = positions[0, 0], goals[0, 0]
    angle = math.atan2(goal[1] - robot[1], goal[0] - robot[0])
    n_humans = positions.shape[1] - 1
    return robot, velocities[0, 0], radii[0, 0], goal, angle, track_radius, n_humans, rows, mask


@compiled
def _detect_and_track(episode, table, n, next_id, rows, mask, uniform):
    """A parametric frame (:func:`parametric_frame`) of a single-world batch, then the tracker's whole
    step with the crowd rows: see :func:`_track_unless_competing`.

    :param episode: what stays for the episode: the batch's arrays (positions, velocities, goals, radii),
        the tracks' radius, the detector's ``params`` and its clutter ``sites``.
    :param table: the tracker's arrays (state, books, constants, costs, pairs); ``n`` its tracks and
        ``next_id`` its next id.
    :param rows: the crowd rows to fill (zeros), ``mask`` their mask.
    :param uniform: the frame's draws (:func:`parametric_draws`).
    """
    world, track_radius, params, sites = episode
    crowd = _crowd(*world, track_radius, rows, mask)
    robot, heading = crowd[0], crowd[4]
    z, labels = parametric_frame(world[0][0, 1:], robot[0], robot[1], heading, params, sites, uniform)
    return _track_unless_competing(z, labels, table, n, next_id, crowd)


@compiled
def _scan_and_track(episode, table, n, next_id, rows, mask, frame):
    """A LiDAR scan (:func:`lidar_frame`), then as :func:`_detect_and_track`.

    :param episode: the batch's arrays, the tracks' radius, the scene (the world's radii, its obstacles'
        four arrays, the rays' start distance, first angle and spacing, their unit vectors), the
        detector's ``params`` and the scans' draws: a block of frames (range noise then misses, as
        :func:`~crowdsim.perception.lidar.lidar_draws` draws them) that the caller refills, the noise's
        count and a frame's.
    :param frame: the block's frame of this scan.
    """
    world, track_radius, scene, params, draws = episode
    block, n_noise, width = draws
    start = frame * width
    noise, uniform = block[start : start + n_noise], block[start + n_noise : start + width]
    radii, segments, vertices, normals, polygons, layout, unit = scene
    crowd = _crowd(*world, track_radius, rows, mask)
    robot, heading = crowd[0], crowd[4]
    rays = (layout[0], heading, unit, layout[1], layout[2])
    obstacles = (segments, vertices, normals, polygons)
    z, labels = lidar_frame(world[0][0], radii, *obstacles, robot[0], robot[1], *rays, params, noise, uniform)
    return _track_unless_competing(z, labels, table, n, next_id, crowd)


@compiled
def _track_unless_competing(z, labels, table, n, next_id, crowd):
    """(status, then :func:`_update_and_rows`'s results): the frame tracked and the rows written, the
    Hungarian solver called from the kernel when detections compete (status ``_COMPETING``); status
    ``_RESERVE`` (tracker untouched; the detections and their sources packed as :func:`_pack` packs them,
    zero counts; the rows untouched) when the tracker needs room first, for the caller to finish."""
    state, books, constants, costs, pairs = table
    status = _gate_frame(z, state, books, n, constants, costs, pairs)
    if status == _RESERVE:
        return status, n, next_id, _pack(z, labels, _NO_MOTION, _NO_PAIRS, _NO_PAIRS), z.shape[0], 0, 0
    count = _hungarian_pairs(costs, n, z.shape[0], pairs) if status == _COMPETING else status
    done = _update_and_rows(state, books, n, z, labels, pairs, count, constants, next_id, *crowd)
    return (status,) + done


@compiled
def _hungarian_pairs(costs, n, k, pairs) -> int:
    """The assigned pairs within the gate of ``linear_sum_assignment`` on the gated (n, k) costs, in
    ``pairs``; returns how many.  The solver is scipy's, called back from the kernel: one round trip to
    Python instead of returning to it between the gate and the update."""
    gated = costs[:n, :k]
    with objmode(rows="int64[:]", cols="int64[:]"):
        rows, cols = linear_sum_assignment(gated)
    return _gated_pairs(costs, rows, cols, pairs)


@compiled
def _gate_frame(z, state, books, n, constants, costs, pairs) -> int:
    """The gate's count for detections ``z``, or ``_RESERVE`` (tracker untouched) when there is no room."""
    k = z.shape[0]
    if n + k > state.shape[0] or n > costs.shape[0] or k > costs.shape[1]:
        return _RESERVE
    return _predict_and_gate(state, books, n, z, constants, costs, pairs)


@compiled
def _assigned_update_and_rows(
    status, rows, cols, costs, state, books, n, z, labels, pairs, constants, next_id, *crowd
):
    """:func:`_update_and_rows` after the gate (``status``: its pair count, or ``_COMPETING`` with the
    Hungarian assignment ``rows``, ``cols`` on the gated costs, whose pairs beyond the gate are dropped)."""
    count = _gated_pairs(costs, rows, cols, pairs) if status == _COMPETING else status
    return _update_and_rows(state, books, n, z, labels, pairs, count, constants, next_id, *crowd)


@compiled
def _update_and_rows(
    state,
    books,
    n,
    z,
    labels,
    pairs,
    count,
    constants,
    next_id,
    robot,
    robot_velocity,
    robot_radius,
    goal,
    angle,
    track_radius,
    n_humans,
    rows,
    mask,
):
    """The tracker's update (see :func:`_update_and_select`), the confirmed tracks' crowd rows (radius
    ``track_radius``) written to ``rows`` and ``mask`` (zeros on entry), and :class:`PerceptionInfo`'s
    arrays packed with its counts."""
    kept, next_id, motion, books_out = _update_and_select(
        state, books, n, z, labels, pairs, count, constants, next_id
    )
    radii = np.full(motion.shape[0], track_radius)
    _crowd_rows(
        robot, robot_velocity, robot_radius, goal, angle, motion[:, :2], motion[:, 2:], radii, rows, mask
    )
    missed, false_tracks = _track_counts(books_out[2], n_humans)
    packed = _pack(z, labels, motion, books_out[0], books_out[2])
    return kept, next_id, packed, z.shape[0], missed, false_tracks


@compiled
def _pack(z, labels, motion, ids, sources):
    """:class:`PerceptionInfo`'s arrays packed into one int64 array (see ``PerceptionInfo._packed``): the K
    detections then the C confirmed tracks' [px, py, vx, vy] as float64 bits, then the detections' sources,
    the tracks' ids and their sources: one boxed array costs more than the copies that split it when it is
    read."""
    k, c = z.shape[0], motion.shape[0]
    packed = np.empty(3 * k + 6 * c, dtype=np.int64)
    floats = packed[: 2 * k + 4 * c].view(np.float64)
    floats[: 2 * k] = z.reshape(-1)
    floats[2 * k :] = motion.reshape(-1)
    ints = packed[2 * k + 4 * c :]
    ints[:k], ints[k : k + c], ints[k + c :] = labels, ids, sources
    return packed


@compiled
def _crowd_rows(robot, robot_velocity, robot_radius, goal, angle, positions, velocities, radii, humans, mask):
    """Fill ``humans`` and ``mask`` with the crowd's rows, the nearest ``len(humans)`` first if there are more
    (stable order by centre distance), through the env's own row builder."""
    rows = humans.shape[0]
    count = min(positions.shape[0], rows)
    # the agents' positions, velocities and radii side by side in one scratch array (robot first), and the
    # goal frame's cos, sin with the unused v_pref in another: two allocations where six would do
    agents = np.empty((1, 1 + count, 5))
    agents[0, 0, 0:2], agents[0, 0, 2:4], agents[0, 0, 4] = robot, robot_velocity, robot_radius
    if positions.shape[0] > rows:
        distance = np.empty(positions.shape[0])
        for i in range(positions.shape[0]):
            distance[i] = math.hypot(positions[i, 0] - robot[0], positions[i, 1] - robot[1])
        order = np.argsort(distance, kind="mergesort")[:rows]
        for row in range(count):
            agents[0, 1 + row, 0:2] = positions[order[row]]
            agents[0, 1 + row, 2:4] = velocities[order[row]]
            agents[0, 1 + row, 4] = radii[order[row]]
    else:
        for row in range(count):
            agents[0, 1 + row, 0:2] = positions[row]
            agents[0, 1 + row, 2:4] = velocities[row]
            agents[0, 1 + row, 4] = radii[row]
    frame = np.zeros(3)  # cos, sin, v_pref (0: the robot row is not kept)
    frame[0], frame[1] = math.cos(angle), math.sin(angle)
    robot_row = np.empty((1, 6), dtype=np.float32)  # the env's robot row stands: only the crowd is perceived
    fill_crowd_rows(
        agents[:, :, 0:2],
        agents[:, :, 2:4],
        agents[:, :, 4],
        goal.reshape(1, 2),
        frame[2:3],
        frame[0:1],
        frame[1:2],
        robot_row,
        humans.reshape(1, rows, humans.shape[1]),
        mask.reshape(1, rows),
    )
