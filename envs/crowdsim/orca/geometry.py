"""RVO2's scalar geometry (``Definitions.h``, ``Vector2.h``): the tolerance and the small vector helpers."""

from __future__ import annotations

import functools
import math

from crowdsim.compiled import compiled

RVO_EPSILON = 1e-5

#: how every ORCA function is compiled: cached on disk; IEEE division (inf / nan, no ZeroDivisionError checks,
#: as numpy) -- never fastmath, which would reorder arithmetic and break the agreement with RVO2 and numpy
kernel = functools.partial(compiled, error_model="numpy")


@kernel(inline="always")
def det(ax: float, ay: float, bx: float, by: float) -> float:
    """The 2-D cross product ``det(a, b) = a.x * b.y - a.y * b.x``."""
    return ax * by - ay * bx


@kernel(inline="always")
def left_of(ax: float, ay: float, bx: float, by: float, cx: float, cy: float) -> float:
    """RVO2 ``leftOf(a, b, c) = det(a - c, b - a)``: > 0 when c is left of the line a -> b."""
    return (ax - cx) * (by - ay) - (ay - cy) * (bx - ax)


@kernel(inline="always")
def unit(x: float, y: float) -> tuple[float, float]:
    """Normalised (x, y); (1, y) for the zero vector, only reached where RVO2 would divide by zero."""
    n = math.sqrt(x * x + y * y)
    if n > 0.0:
        return x / n, y / n
    return 1.0, y


@kernel(inline="always")
def maximum(a: float, b: float) -> float:
    """``np.maximum`` for scalars: a where ``a >= b`` or a is NaN, else b (keeps the sign of zero alike)."""
    return a if (a >= b or a != a) else b


@kernel(inline="always")
def minimum(a: float, b: float) -> float:
    """``np.minimum`` for scalars: a where ``a <= b`` or a is NaN, else b."""
    return a if (a <= b or a != a) else b
