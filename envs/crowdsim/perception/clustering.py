"""A laser scan's returns grouped into people: runs of close returns of person-like width (a
DR-SPAAM-like classifier reduced to its geometry), so pillar corners and broken-up wall pieces give the
false positives."""

from __future__ import annotations

import math

import numpy as np

from crowdsim.compiled import compiled


@compiled
def _people(
    ranges, hits, cos, sin, x0, y0, full_circle, gap, min_points, min_width, max_width, person_radius
):
    """Person detections of a scan: runs of consecutive returns closer than ``gap`` (a full circle's last
    run joined to its first when they touch), those of ``min_points`` and a width (first to last return)
    within [min_width, max_width]; each at its centroid pushed one ``person_radius`` away from the sensor
    (the returns lie on the body's near side), its source the agent behind most of its returns when they
    are more than half (else -1; the lowest agent index among equals).  Centroids are sequential sums in
    scan order."""
    n_rays = ranges.shape[0]
    index = np.empty(n_rays, dtype=np.int64)
    px, py = np.empty(n_rays), np.empty(n_rays)
    m = 0
    n_agents = 1  # the votes' size: one past the highest agent hit, read in the same pass
    for k in range(n_rays):
        n_agents = max(n_agents, hits[k] + 1)
        if math.isfinite(ranges[k]):
            index[m], px[m], py[m] = k, x0 + ranges[k] * cos[k], y0 + ranges[k] * sin[k]
            m += 1
    # runs as [start, end) of the returns
    bounds = np.empty(m + 1, dtype=np.int64)
    n_runs = 0
    near, far = _square_bounds(gap)
    for j in range(m):
        if (
            j == 0
            or index[j] - index[j - 1] > 1
            or _farther(px[j] - px[j - 1], py[j] - py[j - 1], gap, near, far)
        ):
            bounds[n_runs] = j
            n_runs += 1
    bounds[n_runs] = m
    # clusters as up to two pieces of returns: (lo1, hi1, lo2, hi2); a joined run is the last then the first
    clusters = np.empty((max(n_runs, 1), 4), dtype=np.int64)
    count = 0
    first_run = 0
    last_run = n_runs
    if (
        full_circle
        and n_runs > 1
        and index[0] == 0
        and index[m - 1] == n_rays - 1
        and math.hypot(px[0] - px[m - 1], py[0] - py[m - 1]) <= gap
    ):
        clusters[0] = (bounds[n_runs - 1], m, 0, bounds[1])
        count, first_run, last_run = 1, 1, n_runs - 1
    for run in range(first_run, last_run):
        clusters[count] = (bounds[run], bounds[run + 1], 0, 0)
        count += 1
    votes = np.zeros(n_agents, dtype=np.int64)
    positions = np.empty((count, 2))
    sources = np.empty(count, dtype=np.int64)
    found = 0
    for c in range(count):
        lo1, hi1, lo2, hi2 = clusters[c, 0], clusters[c, 1], clusters[c, 2], clusters[c, 3]
        size = hi1 - lo1 + hi2 - lo2
        last = hi2 - 1 if hi2 > lo2 else hi1 - 1
        width = math.hypot(px[last] - px[lo1], py[last] - py[lo1])
        if size < min_points or not min_width <= width <= max_width:
            continue
        cx, cy = px[lo1], py[lo1]
        for j in range(lo1 + 1, hi1):
            cx += px[j]
            cy += py[j]
        for j in range(lo2, hi2):
            cx += px[j]
            cy += py[j]
        cx, cy = cx / size, cy / size
        ax, ay = cx - x0, cy - y0
        norm = max(math.hypot(ax, ay), 1e-9)
        positions[found, 0] = cx + ax / norm * person_radius
        positions[found, 1] = cy + ay / norm * person_radius
        people, best, best_agent = 0, 0, -1
        for piece in range(2):
            lo, hi = (lo1, hi1) if piece == 0 else (lo2, hi2)
            for j in range(lo, hi):
                agent = hits[index[j]]
                if agent > 0:
                    votes[agent] += 1
                    people += 1
                    if votes[agent] > best or (votes[agent] == best and agent < best_agent):
                        best, best_agent = votes[agent], agent
        for piece in range(2):
            lo, hi = (lo1, hi1) if piece == 0 else (lo2, hi2)
            for j in range(lo, hi):
                votes[hits[index[j]] if hits[index[j]] > 0 else 0] = 0
        sources[found] = best_agent - 1 if people * 2 > size else -1
        found += 1
    return positions[:found], sources[:found]


#: relative margin of :func:`_square_bounds`, far above the rounding of a squared distance and of hypot
_SQUARE_MARGIN = 1e-9


@compiled
def _square_bounds(gap):
    """Squared distances below ``near`` are surely within ``gap`` and above ``far`` surely beyond it, as
    ``math.hypot`` would judge them (NaN bounds, deciding nothing, for a gap whose square could underflow
    or overflow)."""
    if not 1e-100 < gap < 1e100:
        return np.nan, np.nan
    square = gap * gap
    return square * (1.0 - _SQUARE_MARGIN), square * (1.0 + _SQUARE_MARGIN)


@compiled
def _farther(dx, dy, gap, near, far) -> bool:
    """``math.hypot(dx, dy) > gap`` (the bounds of :func:`_square_bounds`): decided from the squared
    distance where that is clear by far (hypot and the sum of squares both err by a few units in the
    last place; a square that underflows belongs to a distance far below the gap, one that overflows to
    a distance far beyond it), by hypot itself near the gap or for NaN."""
    square = dx * dx + dy * dy
    if square < near:
        return False
    if square > far:
        return True
    return math.hypot(dx, dy) > gap
