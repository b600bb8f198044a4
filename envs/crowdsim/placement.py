"""Compiled rejection sampling of the built-in scenarios' human starts and goals.

The kernels replay :mod:`crowdsim.scenarios`' Python placement on an array of the random stream's draws
(``RandomState.random_sample`` values, in call order), with the same arithmetic in the same order, so a
layout is the same bit for bit.  A kernel reports how many draws it used, or :data:`NEED_MORE` when the
array ran out; the caller then draws more from the same stream and runs it again (the stream is a pure
prefix, so a longer array gives the same layout).  Trigonometry is not done here: the caller passes numpy's
``cos``/``sin`` of every draw read as an angle, so the results are numpy's on every platform.
"""

from __future__ import annotations

import numpy as np

from crowdsim.compiled import compiled

#: a kernel's answer when its array of draws ran out
NEED_MORE = -1
#: a kernel's answer when a human could not be placed within the allowed number of draws
IMPOSSIBLE = -2
# CrowdNav's Agent.sample_random_attributes: v_pref ~ U(0.5, 1.5), radius ~ U(0.3, 0.5), v_pref first
_V_LOW, _V_RANGE = 0.5, 1.5 - 0.5
_R_LOW, _R_RANGE = 0.3, 0.5 - 0.3


@compiled
def _too_close(x, y, points, radii, count, radius, discomfort):
    # CrowdNav compares with `<` against r_i + r_j + discomfort_dist
    for j in range(count):
        if np.hypot(x - points[j, 0], y - points[j, 1]) < radius + radii[j] + discomfort:
            return True
    return False


@compiled
def _put(points, radii, k, discomfort, x, y) -> bool:
    """Write (x, y) to row ``k + 1`` of ``points`` when it is clear of rows 0..k; whether it was."""
    if _too_close(x, y, points, radii, k + 1, radii[k + 1], discomfort):
        return False
    points[k + 1, 0], points[k + 1, 1] = x, y
    return True


@compiled
def _exhausted(attempt, tries, k, cursor, need, n_draws) -> int:
    """Why try ``attempt`` of human ``k`` cannot be made: ``IMPOSSIBLE - k`` after ``tries`` tries,
    NEED_MORE when fewer than ``need`` draws are left; 0 when it can."""
    if attempt == tries:
        return IMPOSSIBLE - k
    if cursor + need > n_draws:
        return NEED_MORE
    return 0


@compiled
def _attributes(draws, cursor, k, radii, v_prefs, randomize):
    """Radius and v_pref of human ``k`` (row ``k + 1``); the cursor after its draws, or NEED_MORE."""
    if randomize:
        if cursor + 2 > len(draws):
            return NEED_MORE
        v_prefs[k + 1] = _V_LOW + _V_RANGE * draws[cursor]
        radii[k + 1] = _R_LOW + _R_RANGE * draws[cursor + 1]
        return cursor + 2
    return cursor


@compiled
def place_circle(
    draws, cos_draws, sin_draws, starts, goals, radii, v_prefs, n, randomize, circle, discomfort, tries
):
    """Circle crossing: angle, x noise, y noise per try; start checked against every start and goal."""
    cursor = 0
    for k in range(n):
        cursor = _attributes(draws, cursor, k, radii, v_prefs, randomize)
        if cursor < 0:
            return NEED_MORE
        radius, v_pref = radii[k + 1], v_prefs[k + 1]
        for attempt in range(tries + 1):
            status = _exhausted(attempt, tries, k, cursor, 3, len(draws))
            if status:
                return status
            x = circle * cos_draws[cursor] + (draws[cursor + 1] - 0.5) * v_pref
            y = circle * sin_draws[cursor] + (draws[cursor + 2] - 0.5) * v_pref
            cursor += 3
            # the start is checked against the goals too; its goal is its mirror image
            if not _too_close(x, y, goals, radii, k + 1, radius, discomfort) and _put(
                starts, radii, k, discomfort, x, y
            ):
                goals[k + 1, 0], goals[k + 1, 1] = -x, -y
                break
    return cursor


@compiled
def place_square(draws, starts, goals, radii, v_prefs, n, randomize, width, discomfort, tries):
    """Square crossing: a side, then a start (checked against starts), then a goal (against goals)."""
    cursor = 0
    for k in range(n):
        cursor = _attributes(draws, cursor, k, radii, v_prefs, randomize)
        if cursor < 0 or cursor + 1 > len(draws):
            return NEED_MORE
        sign = -1.0 if draws[cursor] > 0.5 else 1.0
        cursor += 1
        for side, points in ((sign, starts), (-sign, goals)):
            for attempt in range(tries + 1):
                status = _exhausted(attempt, tries, k, cursor, 2, len(draws))
                if status:
                    return status
                x = draws[cursor] * width * 0.5 * side
                y = (draws[cursor + 1] - 0.5) * width
                cursor += 2
                if _put(points, radii, k, discomfort, x, y):
                    break
    return cursor


@compiled
def place_corridor(draws, starts, goals, radii, v_prefs, n, randomize, width, length, discomfort, tries):
    """Corridor: alternating directions; start and goal drawn together, checked against starts / goals."""
    cursor = 0
    half_l = length / 2 - 0.5
    for k in range(n):
        cursor = _attributes(draws, cursor, k, radii, v_prefs, randomize)
        if cursor < 0:
            return NEED_MORE
        radius = radii[k + 1]
        lateral = width / 2 - radius - 0.05
        direction = 1.0 if k % 2 == 0 else -1.0
        for attempt in range(tries + 1):
            status = _exhausted(attempt, tries, k, cursor, 4, len(draws))
            if status:
                return status
            x0 = (draws[cursor] * 2 - 1) * lateral
            y0 = -direction * draws[cursor + 1] * half_l
            x1 = (draws[cursor + 2] * 2 - 1) * lateral
            y1 = direction * (half_l - draws[cursor + 3] * 3.0)
            cursor += 4
            if not _too_close(x1, y1, goals, radii, k + 1, radius, discomfort) and _put(
                starts, radii, k, discomfort, x0, y0
            ):
                goals[k + 1, 0], goals[k + 1, 1] = x1, y1
                break
    return cursor


@compiled
def place_circle_rows(
    draws, cos_draws, sin_draws, starts, goals, radii, v_prefs, used, n, randomize, circle, discomfort, tries
):
    """:func:`place_circle` on every row of the (k, m) ``draws`` and (k, 1 + n, ...) arrays; ``used[i]`` is
    row i's answer. One call for many cases (the per-case call costs more than the placement)."""
    for i in range(len(draws)):
        used[i] = place_circle(
            draws[i], cos_draws[i], sin_draws[i], starts[i], goals[i], radii[i], v_prefs[i], n, randomize,
            circle, discomfort, tries,
        )  # fmt: skip


@compiled
def place_square_rows(draws, starts, goals, radii, v_prefs, used, n, randomize, width, discomfort, tries):
    """:func:`place_square` on every row (see :func:`place_circle_rows`)."""
    for i in range(len(draws)):
        used[i] = place_square(
            draws[i], starts[i], goals[i], radii[i], v_prefs[i], n, randomize, width, discomfort, tries
        )


@compiled
def place_corridor_rows(
    draws, starts, goals, radii, v_prefs, used, n, randomize, width, length, discomfort, tries
):
    """:func:`place_corridor` on every row (see :func:`place_circle_rows`)."""
    for i in range(len(draws)):
        used[i] = place_corridor(
            draws[i],
            starts[i],
            goals[i],
            radii[i],
            v_prefs[i],
            n,
            randomize,
            width,
            length,
            discomfort,
            tries,
        )


#: case seeds numpy's ``RandomState(seed)`` accepts, and so :func:`draw_streams`
SEED_LIMIT = 2**32


@compiled
def draw_streams(seeds, count):
    """(k, count) array: row i holds the first ``count`` values of ``RandomState(seeds[i]).random_sample()``.

    numba's ``np.random`` is numpy's legacy MT19937, seeded and drawn as ``RandomState`` does (a test holds
    the two equal), so the layouts of many cases are drawn in one call instead of one reseed and one draw
    call each. It reseeds numba's own generator of the calling thread; nothing else in crowdsim draws from it.
    Seeds must lie in ``[0, SEED_LIMIT)``, as ``RandomState`` requires (the caller checks).
    """
    out = np.empty((len(seeds), count))
    for i in range(len(seeds)):
        np.random.seed(seeds[i])  # noqa: NPY002 (numba's legacy generator is the point)
        for j in range(count):
            out[i, j] = np.random.random()  # noqa: NPY002
    return out
