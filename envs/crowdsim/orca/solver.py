"""The entry point: :func:`solve` checks its inputs once and runs the compiled kernel over the batch."""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from crowdsim.orca.agent import new_velocities, orca_lines_of, threads_for
from crowdsim.orca.geometry import kernel
from crowdsim.orca.lines import LINE_DTYPE
from crowdsim.orca.obstacles import Obstacles

__all__ = ["OrcaLines", "kernel_settings", "obstacle_arrays", "orca_lines", "solve"]

FloatArray = NDArray[np.float64]

_NO_OBSTACLES = (
    np.zeros((0, 2)),
    np.zeros(0, np.int64),
    np.zeros(0, np.int64),
    np.zeros((0, 2)),
    np.zeros(0, np.bool_),
    np.zeros(0, np.int64),
    np.zeros(0, np.int64),
    -1,
)
# in the order _check_present reports them
_CHECKED = ("positions", "velocities", "pref_velocities", "radii", "max_speeds")


class _Problem(NamedTuple):
    """Checked inputs of one call, batched (B, N, ...)."""

    pos: FloatArray
    vel: FloatArray
    pref: FloatArray
    rad: FloatArray
    vmax: FloatArray
    present: NDArray[np.bool_]
    seen: NDArray[np.bool_]
    update: NDArray[np.bool_]
    obstacles: tuple
    params: tuple[float, float, float, float]
    k_max: int
    unbatched: bool


@kernel
def _check_present(pos, vel, pref, rad, vmax, present) -> int:
    """0 when every present agent's inputs are finite (radii and max speeds also >= 0), else 1 + the index
    (in ``_CHECKED``) of the first bad input."""
    bad = 6
    for b in range(pos.shape[0]):
        for i in range(pos.shape[1]):
            if not present[b, i]:
                continue
            for k, x in enumerate((pos[b, i, 0], pos[b, i, 1], vel[b, i, 0], vel[b, i, 1], pref[b, i, 0])):
                if not math.isfinite(x):
                    bad = min(bad, 1 + k // 2)
            if not math.isfinite(pref[b, i, 1]):
                bad = min(bad, 3)
            if not (math.isfinite(rad[b, i]) and rad[b, i] >= 0.0):
                bad = min(bad, 4)
            if not (math.isfinite(vmax[b, i]) and vmax[b, i] >= 0.0):
                bad = min(bad, 5)
    return 0 if bad == 6 else bad


def _positive_scalar(name: str, value: Any, allow_zero: bool = False, allow_inf: bool = False) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}") from None
    if not (x > 0.0 or (allow_zero and x == 0.0)) or (x == math.inf and not allow_inf):
        raise ValueError(f"{name} must be {'>= 0' if allow_zero else '> 0'} and finite, got {value!r}")
    return x


def _per_agent(name: str, value: ArrayLike | None, shape: tuple[int, int], default: Any, dtype: Any) -> Any:
    """A (B, N) C-contiguous array of ``value`` (a scalar, or anything broadcastable to ``shape``)."""
    if value is None:
        return np.full(shape, default, dtype=dtype)
    if isinstance(value, np.ndarray) and value.shape == shape and value.dtype == dtype:
        return np.ascontiguousarray(value)
    arr = np.asarray(value, dtype=dtype)
    if arr.ndim == 0:
        return np.full(shape, arr, dtype=dtype)
    try:
        return np.ascontiguousarray(np.broadcast_to(arr, shape))
    except ValueError:
        raise ValueError(f"{name} must broadcast to (B, N) = {shape}, got shape {arr.shape}") from None


@functools.lru_cache(maxsize=64)
def _all_present(shape: tuple[int, int]) -> NDArray[np.bool_]:
    """A read-only all-True (B, N) mask, shared by the calls of that shape."""
    arr = np.ones(shape, dtype=np.bool_)
    arr.setflags(write=False)
    return arr


@functools.lru_cache(maxsize=256)
def kernel_settings(
    dt: Any, time_horizon: Any, neighbor_dist: Any, max_neighbors: Any, time_horizon_obst: Any
) -> tuple[tuple[float, float, float, float], int]:
    """Checked scalar settings as the kernels take them: ``(1 / tau, 1 / dt, tau_obst, neighbor_dist**2)``
    and ``max_neighbors`` (cached: callers repeat the same settings every step). With
    :func:`obstacle_arrays`, what a caller whose arrays are valid by construction (the simulator's own state)
    passes to :func:`crowdsim.orca.agent.new_velocities` directly."""
    dt_ = _positive_scalar("dt", dt)
    tau = _positive_scalar("time_horizon", time_horizon)
    tau_o = tau if time_horizon_obst is None else _positive_scalar("time_horizon_obst", time_horizon_obst)
    nd = _positive_scalar("neighbor_dist", neighbor_dist, allow_zero=True, allow_inf=True)
    return (1.0 / tau, 1.0 / dt_, tau_o, nd**2), _max_neighbors(max_neighbors)


def _max_neighbors(value: Any) -> int:
    try:
        mn = int(value)
        bad = isinstance(value, bool) or mn != value or mn < 0
    except (TypeError, ValueError, OverflowError):
        bad = True
    if bad:
        raise ValueError(f"max_neighbors must be a non-negative integer, got {value!r}")
    return mn


def obstacle_arrays(obstacles: Obstacles | None) -> tuple:
    """The kernels' view of ``obstacles`` (RVO2's vertex ring and tree arrays, root id; empty for None)."""
    if obstacles is None:
        return _NO_OBSTACLES
    if not isinstance(obstacles, Obstacles):
        raise TypeError(f"obstacles must be None or an Obstacles instance, got {type(obstacles).__name__}")
    if obstacles.num_vertices == 0:
        return _NO_OBSTACLES
    o = obstacles
    return (
        o.vertices, o.next_vertex, o.prev_vertex, o.unit_dirs, o.is_convex, o.tree_left, o.tree_right,
        o.tree_root,
    )  # fmt: skip


def _prepare(
    positions: ArrayLike,
    velocities: ArrayLike,
    radii: ArrayLike,
    pref_velocities: ArrayLike,
    max_speeds: ArrayLike,
    dt: float,
    time_horizon: float,
    neighbor_dist: float,
    max_neighbors: int,
    mask: ArrayLike | None,
    obstacles: Obstacles | None,
    time_horizon_obst: float | None,
    visible: ArrayLike | None,
    update: ArrayLike | None,
) -> _Problem:
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim not in (2, 3) or pos.shape[-1] != 2:
        raise ValueError(f"positions must have shape (B, N, 2) or (N, 2), got {pos.shape}")
    unbatched = pos.ndim == 2
    vel = np.asarray(velocities, dtype=np.float64)
    pref = np.asarray(pref_velocities, dtype=np.float64)
    for name, arr in (("velocities", vel), ("pref_velocities", pref)):
        if arr.shape != pos.shape:
            raise ValueError(f"{name} must have the shape of positions {pos.shape}, got {arr.shape}")
    if unbatched:
        pos, vel, pref = pos[None], vel[None], pref[None]

        def lift(x: Any) -> Any:
            return None if x is None else (np.asarray(x)[None] if np.ndim(x) >= 1 else x)

        radii, max_speeds, mask, visible, update = map(lift, (radii, max_speeds, mask, visible, update))
    shape = pos.shape[:2]
    rad = _per_agent("radii", radii, shape, 0.0, np.float64)
    vmax = _per_agent("max_speeds", max_speeds, shape, 0.0, np.float64)
    present = _all_present(shape) if mask is None else _per_agent("mask", mask, shape, True, np.bool_)
    seen = present if visible is None else _per_agent("visible", visible, shape, True, np.bool_) & present
    upd = present if update is None else _per_agent("update", update, shape, True, np.bool_) & present

    settings = (dt, time_horizon, neighbor_dist, max_neighbors, time_horizon_obst)
    try:
        params, mn = kernel_settings(*settings)
    except TypeError:  # unhashable settings (e.g. lists): same checks without the cache
        params, mn = kernel_settings.__wrapped__(*settings)
    obst = obstacle_arrays(obstacles)

    pos, vel, pref = np.ascontiguousarray(pos), np.ascontiguousarray(vel), np.ascontiguousarray(pref)
    code = _check_present(pos, vel, pref, rad, vmax, present)
    if code:
        name = _CHECKED[code - 1]
        what = "finite and non-negative" if code > 3 else "finite"
        raise ValueError(f"{name} must be {what} for present agents")
    k_max = max(0, min(mn, shape[1] - 1))
    return _Problem(pos, vel, pref, rad, vmax, present, seen, upd, obst, params, k_max, unbatched)


def solve(
    positions: ArrayLike,
    velocities: ArrayLike,
    radii: ArrayLike,
    pref_velocities: ArrayLike,
    max_speeds: ArrayLike,
    *,
    dt: float,
    time_horizon: float,
    neighbor_dist: float,
    max_neighbors: int,
    mask: ArrayLike | None = None,
    obstacles: Obstacles | None = None,
    time_horizon_obst: float | None = None,
    visible: ArrayLike | None = None,
    update: ArrayLike | None = None,
) -> FloatArray:
    """New ORCA velocities of a batch of crowds: one RVO2 ``doStep`` velocity computation per agent.

    :param positions: ``(B, N, 2)`` (or unbatched ``(N, 2)``), world frame; also ``velocities`` and
        ``pref_velocities``.
    :param radii: ``(B, N)`` (or ``(N,)``), anything broadcastable to it (e.g. a scalar); non-negative. Also
        ``max_speeds``.
    :param dt: simulator time step (RVO2 ``timeStep``): the separation time of already-overlapping agents.
    :param time_horizon: ORCA time horizon for agents.
    :param time_horizon_obst: ORCA time horizon for obstacles (default ``time_horizon``); it also sets the
        obstacle query range ``time_horizon_obst * max_speed + radius``.
    :param neighbor_dist: agents at squared distance ``< neighbor_dist**2`` are neighbours ...
    :param max_neighbors: ... the nearest ``max_neighbors`` of them.
    :param mask: ``(B, N)`` bool, True = agent present (default all). Absent agents are nobody's neighbour,
        are not updated, get velocity 0, and their inputs may be anything (NaN included).
    :param obstacles: :class:`Obstacles` shared by every environment, or None.
    :param visible: ``(B, N)`` bool (default all True). An invisible agent is not a neighbour of the other
        agents but still sees and avoids them (CrowdNav's invisible robot).
    :param update: ``(B, N)`` bool, which agents' velocities to compute (default: ``mask``). Present agents
        that are not updated return their input velocity.
    :returns: ``(B, N, 2)`` (or ``(N, 2)``) float64 new velocities. Each agent's velocity is independent of
        the other environments of the batch (bit-identical to a call with its environment alone).
    :raises ValueError: for wrong shapes, non-finite values of present agents, negative radii or speeds, or
        bad scalar settings; :class:`TypeError` for ``obstacles`` of another type.
    """
    p = _prepare(
        positions, velocities, radii, pref_velocities, max_speeds, dt, time_horizon, neighbor_dist,
        max_neighbors, mask, obstacles, time_horizon_obst, visible, update,
    )  # fmt: skip
    out = np.empty_like(p.pos)
    new_velocities(p.pos, p.vel, p.pref, p.rad, p.vmax, p.present, p.seen, p.update, p.obstacles, p.params,
                   p.k_max, out, threads_for(out.shape[0] * out.shape[1]))  # fmt: skip
    return out[0] if p.unbatched else out


class OrcaLines(NamedTuple):
    """Diagnostics of :func:`orca_lines`: what :func:`solve` computes for each updated agent.

    ``rows``: flat indices ``b * N + i`` of the updated agents; ``directions`` and ``points`` ``(R, L, 2)``:
    their ORCA lines, obstacle slots ``[0, n_obst)`` first, then agent slots; ``valid`` ``(R, L)``: which
    slots hold a line; ``velocities`` ``(R, 2)``: the solution; ``lp2_fail`` ``(R,)``: the slot of LP2's
    failing line (``L`` if LP2 was feasible).
    """

    rows: NDArray[np.intp]
    directions: FloatArray
    points: FloatArray
    valid: NDArray[np.bool_]
    n_obst: int
    velocities: FloatArray
    lp2_fail: NDArray[np.intp]


def orca_lines(
    positions: ArrayLike,
    velocities: ArrayLike,
    radii: ArrayLike,
    pref_velocities: ArrayLike,
    max_speeds: ArrayLike,
    **kwargs: Any,
) -> OrcaLines:
    """Testing and diagnostics: the ORCA lines and LP outcome of every updated agent (same arguments as
    :func:`solve`)."""
    names = ("dt", "time_horizon", "neighbor_dist", "max_neighbors", "mask", "obstacles",
             "time_horizon_obst", "visible", "update")  # fmt: skip
    unknown = set(kwargs) - set(names)
    if unknown:
        raise TypeError(f"unknown argument(s) {sorted(unknown)}")
    kw = {name: kwargs.get(name) for name in names}
    p = _prepare(positions, velocities, radii, pref_velocities, max_speeds, *kw.values())
    rows = np.flatnonzero(p.update.ravel())
    n_lines = p.obstacles[0].shape[0] + p.k_max
    lines = np.zeros((rows.size, max(n_lines, 1)), LINE_DTYPE)
    counts = np.zeros((rows.size, 3), np.int64)
    vel = np.zeros((rows.size, 2))
    orca_lines_of(rows, p.pos, p.vel, p.pref, p.rad, p.vmax, p.seen, p.obstacles, p.params, p.k_max, lines,
                  counts, vel)  # fmt: skip
    n, n_obst, fail = counts.T
    slots_o = int(n_obst.max()) if rows.size else 0
    slots = slots_o + (int((n - n_obst).max()) if rows.size else 0)
    directions = np.zeros((rows.size, slots, 2))
    points = np.zeros((rows.size, slots, 2))
    directions[..., 0] = 1.0
    valid = np.zeros((rows.size, slots), bool)
    lp2_fail = np.full(rows.size, slots, np.intp)
    for r in range(rows.size):
        # obstacle lines in slots [0, n_obst), agent lines from slot slots_o on
        slot = np.r_[np.arange(n_obst[r]), slots_o + np.arange(n[r] - n_obst[r])]
        rec = lines[r, : n[r]]
        directions[r, slot] = np.stack([rec["direction_x"], rec["direction_y"]], -1)
        points[r, slot] = np.stack([rec["point_x"], rec["point_y"]], -1)
        valid[r, slot] = True
        if fail[r] < n[r]:
            lp2_fail[r] = slot[fail[r]]
    return OrcaLines(rows, directions, points, valid, slots_o, vel, lp2_fail)
