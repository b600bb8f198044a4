"""CrowdNav's robot-centric observation, as typed gymnasium spaces and a batched builder.

Frame: CrowdNav's ``rotate`` (``crowd_nav/policy/cadrl.py``): origin at the robot, x axis towards the goal.

* ``robot`` (6,): ``[dg, v_pref, theta, radius, vx, vy]`` -- distance to goal, preferred speed, heading
  (0 for a holonomic robot, as CrowdNav), radius, velocity in the goal frame.
* ``humans`` (max_humans, 7): ``[px, py, vx, vy, radius, dist, radius_sum]`` per human -- position and
  velocity in the goal frame, radius, centre distance to the robot, robot radius + human radius.
* ``mask`` (max_humans,): 1 for a real human, 0 for a padded row (padded rows are all zero).
* ``obstacles`` (max_segments, 4) and ``obstacle_mask`` (max_segments,), only in scenarios with static
  obstacles: each obstacle edge as ``[x1, y1, x2, y2]`` in the goal frame.
"""

from __future__ import annotations

import math
from enum import IntEnum

import numba
import numpy as np
from gymnasium import spaces

from crowdsim.compiled import compiled
from crowdsim.orca.agent import PARALLEL_MIN_AGENTS, threads_for


class RobotColumn(IntEnum):
    """Columns of the ``robot`` row."""

    GOAL_DISTANCE = 0
    V_PREF = 1
    THETA = 2
    RADIUS = 3
    VX = 4
    VY = 5


class HumanColumn(IntEnum):
    """Columns of a ``humans`` row."""

    PX = 0
    PY = 1
    VX = 2
    VY = 3
    RADIUS = 4
    DISTANCE = 5
    RADIUS_SUM = 6


ROBOT_DIM = len(RobotColumn)
HUMAN_DIM = len(HumanColumn)
SEGMENT_DIM = 4


def observation_space(max_humans: int, max_segments: int = 0) -> spaces.Dict:
    """The crowd observation space; obstacle keys are present only when ``max_segments > 0``."""
    entries: dict[str, spaces.Space] = {
        "robot": spaces.Box(-np.inf, np.inf, (ROBOT_DIM,), np.float32),
        "humans": spaces.Box(-np.inf, np.inf, (max_humans, HUMAN_DIM), np.float32),
        "mask": spaces.Box(0.0, 1.0, (max_humans,), np.float32),
    }
    if max_segments > 0:
        entries["obstacles"] = spaces.Box(-np.inf, np.inf, (max_segments, SEGMENT_DIM), np.float32)
        entries["obstacle_mask"] = spaces.Box(0.0, 1.0, (max_segments,), np.float32)
    return spaces.Dict(entries)


def goal_frame(robot_pos: np.ndarray, robot_goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin of the goal direction, (B,) each (CrowdNav's ``rot``)."""
    delta = robot_goal - robot_pos
    rot = np.arctan2(delta[:, 1], delta[:, 0])
    return np.cos(rot), np.sin(rot)


def to_goal_frame(vectors: np.ndarray, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
    """Rotate world vectors (B, ..., 2) into the goal frame (CrowdNav's formulas, broadcasting over ...)."""
    extra = (slice(None),) + (None,) * (vectors.ndim - 2)
    c, s = cos[extra], sin[extra]
    x, y = vectors[..., 0], vectors[..., 1]
    return np.stack([x * c + y * s, y * c - x * s], axis=-1)


def to_world_frame(vectors: np.ndarray, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_goal_frame` for (B, 2) vectors."""
    x, y = vectors[:, 0], vectors[:, 1]
    return np.stack([x * cos - y * sin, x * sin + y * cos], axis=-1)


def build_observation(
    positions: np.ndarray,
    velocities: np.ndarray,
    radii: np.ndarray,
    robot_goal: np.ndarray,
    robot_v_pref: np.ndarray,
    max_humans: int,
    segments: np.ndarray | None = None,
    max_segments: int = 0,
    frame: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """Batched observation from world state.

    :param positions: (B, 1 + n, 2) robot first, then humans.
    :param velocities: (B, 1 + n, 2).
    :param radii: (B, 1 + n).
    :param robot_goal: (B, 2).
    :param robot_v_pref: (B,).
    :param max_humans: padded number of human rows (>= n).
    :param segments: (E, 2, 2) world-frame obstacle edges, shared by the batch.
    :param max_segments: padded number of obstacle rows (>= E); 0 = no obstacle keys.
    :param frame: :func:`goal_frame` of these robots and goals, where the caller has it already.
    :return: dict of float32 arrays with a leading batch axis.
    """
    batch = positions.shape[0]
    cos, sin = goal_frame(positions[:, 0], robot_goal) if frame is None else frame
    robot = np.empty((batch, ROBOT_DIM), dtype=np.float32)
    humans = np.zeros((batch, max_humans, HUMAN_DIM), dtype=np.float32)
    mask = np.zeros((batch, max_humans), dtype=np.float32)
    if positions.shape[0] * positions.shape[1] >= PARALLEL_MIN_AGENTS:  # as the step's ORCA splits a batch
        threads = threads_for(positions.shape[0] * positions.shape[1])
        _threaded_crowd_rows(
            positions, velocities, radii, robot_goal, robot_v_pref, cos, sin, robot, humans, mask, threads
        )
    else:
        fill_crowd_rows(positions, velocities, radii, robot_goal, robot_v_pref, cos, sin, robot, humans, mask)
    obs = {"robot": robot, "humans": humans, "mask": mask}
    if max_segments > 0:
        obs["obstacles"], obs["obstacle_mask"] = _segments_in_goal_frame(
            segments, positions[:, 0], cos, sin, max_segments
        )
    return obs


@compiled(inline="always")
def _env_rows(
    b, positions, velocities, radii, robot_goal, robot_v_pref, cos, sin, robot, humans, mask
) -> None:
    """:func:`fill_crowd_rows` for environment ``b``."""
    R, H = RobotColumn, HumanColumn
    px, py, c, s = positions[b, 0, 0], positions[b, 0, 1], cos[b], sin[b]
    vx, vy = velocities[b, 0, 0], velocities[b, 0, 1]
    robot[b, R.GOAL_DISTANCE] = math.hypot(robot_goal[b, 0] - px, robot_goal[b, 1] - py)
    robot[b, R.V_PREF] = robot_v_pref[b]
    robot[b, R.THETA] = 0.0
    robot[b, R.RADIUS] = radii[b, 0]
    robot[b, R.VX] = vx * c + vy * s
    robot[b, R.VY] = vy * c - vx * s
    for j in range(1, positions.shape[1]):
        ox, oy = positions[b, j, 0] - px, positions[b, j, 1] - py
        hx, hy = velocities[b, j, 0], velocities[b, j, 1]
        humans[b, j - 1, H.PX] = ox * c + oy * s
        humans[b, j - 1, H.PY] = oy * c - ox * s
        humans[b, j - 1, H.VX] = hx * c + hy * s
        humans[b, j - 1, H.VY] = hy * c - hx * s
        humans[b, j - 1, H.RADIUS] = radii[b, j]
        humans[b, j - 1, H.DISTANCE] = math.hypot(ox, oy)
        humans[b, j - 1, H.RADIUS_SUM] = radii[b, j] + radii[b, 0]
        mask[b, j - 1] = 1.0


@compiled
def fill_crowd_rows(
    positions, velocities, radii, robot_goal, robot_v_pref, cos, sin, robot, humans, mask
) -> None:
    """Write the robot rows and the human rows (CrowdNav's rotation, in float64, stored as float32) of a batch
    from world-frame positions/velocities (B, 1 + n, 2), radii (B, 1 + n), goals (B, 2), v_prefs (B,) and the
    goal frame's ``cos``/``sin`` (B,) (:func:`goal_frame`), into ``robot`` (B, 6), ``humans`` (B, >= n, 7)
    and ``mask`` (B, >= n); rows beyond n are left as they are. The one writer of the observation's layout."""
    for b in range(positions.shape[0]):
        _env_rows(b, positions, velocities, radii, robot_goal, robot_v_pref, cos, sin, robot, humans, mask)


@compiled(parallel=True)
def _threaded_crowd_rows(
    positions, velocities, radii, robot_goal, robot_v_pref, cos, sin, robot, humans, mask, threads
) -> None:
    """:func:`fill_crowd_rows` with one contiguous block of environments per thread (large batches)."""
    n_envs = positions.shape[0]
    n_blocks = min(threads, n_envs)
    for block in numba.prange(n_blocks):
        for b in range(block * n_envs // n_blocks, (block + 1) * n_envs // n_blocks):
            _env_rows(
                b, positions, velocities, radii, robot_goal, robot_v_pref, cos, sin, robot, humans, mask
            )


def _segments_in_goal_frame(segments, robot_pos, cos, sin, max_segments):
    batch = len(robot_pos)
    out = np.zeros((batch, max_segments, SEGMENT_DIM), dtype=np.float32)
    mask = np.zeros((batch, max_segments), dtype=np.float32)
    if segments is not None and len(segments):
        ends = segments[None] - robot_pos[:, None, None]  # (B, E, 2, 2)
        local = to_goal_frame(ends.reshape(batch, -1, 2), cos, sin)
        count = len(segments)
        out[:, :count] = local.reshape(batch, count, SEGMENT_DIM)
        mask[:, :count] = 1.0
    return out, mask


def as_batch(observation: dict, dtype: np.dtype | type | None = None) -> tuple[dict[str, np.ndarray], bool]:
    """A crowd observation with a leading batch axis, and whether it was a single observation.

    The one check of the layout every consumer relies on: a dict with ``robot`` (B, 6) or (6,), ``humans``
    (B, n, 7) and ``mask`` (B, n) of the same batch (other keys, e.g. the obstacles, pass through).
    The arrays are views of the input where no cast is asked for.

    :param observation: one crowd observation or a batch of them.
    :param dtype: cast every array to this dtype (e.g. ``np.float64`` for the planners); None keeps each
        array's own dtype.
    :return: ``(batched observation, was_single)``.
    """
    if not isinstance(observation, dict):
        raise TypeError(
            f"expected a crowd observation dict (robot, humans, mask: before any observation flattening), "
            f"got {type(observation).__name__}"
        )
    missing = {"robot", "humans", "mask"} - set(observation)
    if missing:
        raise ValueError(f"crowd observation lacks key(s) {sorted(missing)}")
    batched = {key: np.asarray(value, dtype=dtype) for key, value in observation.items()}
    single = batched["robot"].ndim == 1
    if single:
        batched = {key: value[None] for key, value in batched.items()}
    robot, humans, mask = batched["robot"], batched["humans"], batched["mask"]
    if robot.ndim != 2 or robot.shape[1] != ROBOT_DIM:
        raise ValueError(
            f"observation['robot'] must have shape (B, {ROBOT_DIM}) or ({ROBOT_DIM},), got {robot.shape}"
        )
    if humans.ndim != 3 or humans.shape[2] != HUMAN_DIM or humans.shape[0] != robot.shape[0]:
        raise ValueError(f"observation['humans'] must have shape (B, n, {HUMAN_DIM}), got {humans.shape}")
    if mask.shape != humans.shape[:2]:
        raise ValueError(f"observation['mask'] must have shape {humans.shape[:2]}, got {mask.shape}")
    return batched, single


def finite_rows(obs: dict[str, np.ndarray]) -> np.ndarray:
    """(B,) rows whose real entries are all finite; padded human / obstacle rows (mask 0) are ignored."""
    batch = len(next(iter(obs.values())))
    ok = np.ones(batch, dtype=bool)
    if batch == 0:
        return ok
    if obs.keys() == _CROWD_KEYS and _same_float_arrays(obs.values()):
        # the common case (an env's observation without obstacles, or a planner's cast of it): the loop's
        # kernels on the arrays as they are, without its per-key casts and look-ups
        _and_finite_crowd(obs["robot"], obs["humans"].reshape(batch, -1), obs["mask"], ok)
        return ok
    masks = {"humans": "mask", "obstacles": "obstacle_mask"}
    for key, value in obs.items():
        value = np.asarray(value)
        if value.dtype.kind != "f":
            value = value.astype(np.float64)
        value = value.reshape(batch, -1)
        if key in masks and masks[key] in obs:
            row_mask = np.asarray(obs[masks[key]], dtype=np.float64).reshape(batch, -1)
            _and_finite_masked(value, row_mask, ok)
        else:
            _and_finite(value, ok)
    return ok


_CROWD_KEYS = {"robot", "humans", "mask"}


def _same_float_arrays(values) -> bool:
    """Whether ``values`` are numpy arrays of one float dtype (the kernels' specialisations take them as they are)."""
    dtypes = {value.dtype if isinstance(value, np.ndarray) else None for value in values}
    return len(dtypes) == 1 and next(iter(dtypes)) in (np.float32, np.float64)


@compiled
def _and_finite(values, ok) -> None:
    for b in range(values.shape[0]):
        for k in range(values.shape[1]):
            if not math.isfinite(values[b, k]):
                ok[b] = False
                break


@compiled
def _and_finite_masked(values, row_mask, ok) -> None:
    """Rows (B, slots * width) count as finite where every slot with mask > 0.5 is (a NaN mask counts)."""
    width = values.shape[1] // max(row_mask.shape[1], 1)
    for b in range(values.shape[0]):
        for slot in range(row_mask.shape[1]):
            if row_mask[b, slot] <= 0.5:  # padded slot (NaN masks fall through: not <= 0.5)
                continue
            for k in range(slot * width, (slot + 1) * width):
                if not math.isfinite(values[b, k]):
                    ok[b] = False


@compiled
def _and_finite_crowd(robot, humans, mask, ok) -> None:
    """The three checks of a crowd observation in one call (each call of a compiled function costs a few
    microseconds, which a shield pays on every step)."""
    _and_finite(robot, ok)
    _and_finite(mask, ok)
    _and_finite_masked(humans, mask, ok)


def stack_observations(observations) -> dict[str, np.ndarray]:
    """Stack a list of single observations (or pass a batched dict through) into a batched dict."""
    if isinstance(observations, dict):
        return observations
    return {key: np.stack([o[key] for o in observations]) for key in observations[0]}
