"""The robot's action: validation and the norm limit, one owner for the envs and every wrapper.

An action is ``(vx, vy) / v_pref`` in the goal-aligned robot frame. The envs and the shield accept exactly the
same inputs through :func:`check_actions` (so a malformed action gets the same error whoever drives) and limit
it with :func:`limit_norm` (a vector longer than 1 is scaled back to norm 1, keeping its direction).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from crowdsim.compiled import compiled

__all__ = ["ACTION_SHAPE", "check_actions", "limit_norm", "limit_norm_xy"]

ACTION_SHAPE = (2,)

# integer and floating dtypes only: bools, strings and objects are refused, not coerced
_NUMERIC_KINDS = "iuf"


def check_actions(
    actions: ArrayLike, batch: int | None = None, ignore: NDArray[np.bool_] | None = None
) -> NDArray[np.float64]:
    """Validate one action ``(2,)`` (``batch=None``) or a batch ``(batch, 2)``; returns a float64 copy.

    :param actions: the action(s) a policy proposes.
    :param batch: the expected number of rows, or None for one action.
    :param ignore: rows (of a batch) whose values are not used, e.g. envs being reset; they become 0.
    :raises TypeError: for a non-numeric input (bool, string, object, None).
    :raises ValueError: for a wrong shape or non-finite entries.
    """
    arr = np.asarray(actions)
    if arr.dtype.kind not in _NUMERIC_KINDS:
        raise TypeError(f"action must be a numeric array, got dtype {arr.dtype}")
    shape = ACTION_SHAPE if batch is None else (batch, *ACTION_SHAPE)
    if arr.shape != shape:
        raise ValueError(f"action must have shape {shape}, got {arr.shape}")
    arr = arr.astype(np.float64)
    if ignore is not None:
        arr[ignore] = 0.0
    finite = np.isfinite(arr)
    if not finite.all():
        if batch is None:
            raise ValueError(f"action must be finite, got {arr.tolist()}")
        bad = np.flatnonzero(~finite.all(axis=1)).tolist()
        raise ValueError(f"actions must be finite; got non-finite actions for env(s) {bad}")
    return arr


def limit_norm(actions: NDArray[np.float64]) -> NDArray[np.float64]:
    """Scale every action (last axis) longer than 1 back to norm 1; shorter ones pass unchanged."""
    norms = np.hypot(actions[..., 0], actions[..., 1])
    scale = np.where(norms > 1.0, 1.0 / np.maximum(norms, 1e-12), 1.0)
    return actions * scale[..., None]


@compiled
def limit_norm_xy(x: float, y: float) -> tuple[float, float]:
    """:func:`limit_norm` of one action (x, y), for compiled callers."""
    norm = math.hypot(x, y)
    scale = 1.0 / max(norm, 1e-12) if norm > 1.0 else 1.0
    return x * scale, y * scale
