"""The per-row switching state shared by the shield and the switching policy: eq. 9 with hysteresis and dwell."""

from __future__ import annotations

import numpy as np

from sb3_crowdswitch.shield.protocols import Administrator


class HysteresisSwitch:
    """
    Per-row switching state: enter the fallback when ``score > enter_threshold`` (eq. 9), leave it when
    ``score <= exit_threshold`` once it has driven at least ``min_dwell`` consecutive steps.

    ``exit_threshold == enter_threshold`` and ``min_dwell == 1`` is the paper's memoryless switch.  A NaN
    score or a forced row (fail safe) puts the row on the fallback and restarts its dwell count.

    :param enter_threshold: score above which the fallback takes over.
    :param exit_threshold: score at or below which control returns (<= ``enter_threshold``); default
        ``enter_threshold``.
    :param min_dwell: minimum consecutive steps on the fallback each time it takes over (>= 1).
    :param batch_size: number of rows (independent episodes).
    """

    def __init__(
        self,
        enter_threshold: float,
        exit_threshold: float | None = None,
        min_dwell: int = 1,
        batch_size: int = 1,
    ) -> None:
        exit_threshold = enter_threshold if exit_threshold is None else exit_threshold
        if np.isnan(enter_threshold) or np.isnan(exit_threshold):
            raise ValueError("switch thresholds must not be NaN (is the administrator fitted?)")
        if exit_threshold > enter_threshold:
            raise ValueError(
                f"exit_threshold ({exit_threshold}) must be <= enter_threshold ({enter_threshold})"
            )
        if int(min_dwell) < 1:
            raise ValueError(f"min_dwell must be >= 1, got {min_dwell}")
        self.enter_threshold = float(enter_threshold)
        self.exit_threshold = float(exit_threshold)
        self.min_dwell = int(min_dwell)
        self.resize(batch_size, force=True)

    @classmethod
    def from_administrator(
        cls,
        administrator: Administrator,
        threshold: float | None = None,
        exit_threshold: float | None = None,
        min_dwell: int | None = None,
        batch_size: int = 1,
    ) -> HysteresisSwitch:
        """Thresholds and dwell from the arguments, else from the administrator (``threshold``,
        ``exit_threshold``, ``min_dwell``). An explicit ``threshold`` without ``exit_threshold`` means no
        hysteresis (the administrator's exit threshold belongs to its own threshold)."""
        if threshold is None:
            threshold = float(administrator.threshold)
            if exit_threshold is None:
                exit_threshold = getattr(administrator, "exit_threshold", None)
        if min_dwell is None:
            min_dwell = getattr(administrator, "min_dwell", 1)
        return cls(threshold, exit_threshold, min_dwell, batch_size)

    @property
    def memoryless(self) -> bool:
        return self.exit_threshold == self.enter_threshold and self.min_dwell == 1

    def resize(self, batch_size: int, force: bool = False) -> None:
        """Set the number of rows; a new size resets every row."""
        if force or batch_size != len(self.active):
            self.active = np.zeros(batch_size, dtype=bool)
            self.held = np.zeros(batch_size, dtype=np.int64)  # consecutive steps on the fallback so far
            self.switches = np.zeros(batch_size, dtype=np.int64)  # mode changes since the row's reset
            self.fallback_steps = np.zeros(batch_size, dtype=np.int64)

    def keep(self, rows: np.ndarray) -> None:
        """Keep only ``rows`` (indices, in their new order), with their state: the batch narrows."""
        rows = np.asarray(rows, dtype=np.int64)
        self.active, self.held = self.active[rows], self.held[rows]
        self.switches, self.fallback_steps = self.switches[rows], self.fallback_steps[rows]

    def reset(self, rows: np.ndarray | None = None) -> None:
        """Back to the learned policy for ``rows`` (a bool mask; all rows when None)."""
        rows = slice(None) if rows is None else np.asarray(rows, dtype=bool)
        self.active[rows] = False
        self.held[rows] = 0
        self.switches[rows] = 0
        self.fallback_steps[rows] = 0

    def peek(self, scores: np.ndarray, force: np.ndarray | None = None) -> np.ndarray:
        """The ``active`` (B,) mask :meth:`update` would return for these scores, without changing any state."""
        return self.plan(scores, force)[0]

    def update(self, scores: np.ndarray, force: np.ndarray | None = None) -> np.ndarray:
        """Decide every row for this step; returns a copy of the new ``active`` (B,) mask.

        :param scores: (B,) administrator scores.
        :param force: (B,) bool, rows that must use the fallback whatever their score (fail safe).
        """
        return self.commit(self.plan(scores, force))

    def plan(self, scores: np.ndarray, force: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """What :meth:`update` would decide, without changing any state: ``(active, restarted)`` (B,) masks, the
        latter the rows whose dwell starts afresh; :meth:`commit` applies it (``update`` is the two at once)."""
        scores = np.asarray(scores, dtype=np.float64).reshape(len(self.active))
        forced = np.isnan(scores)
        if force is not None:
            forced |= np.asarray(force, dtype=bool)
        # a NaN score compares False both ways (no warning): it neither enters nor leaves, ``forced`` decides
        enter = ~self.active & (scores > self.enter_threshold)
        leave = self.active & (self.held >= self.min_dwell) & (scores <= self.exit_threshold)
        new_active = (self.active & ~leave) | enter | forced
        return new_active, enter | forced  # a forced row starts a fresh dwell

    def commit(self, plan: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """Apply a :meth:`plan` made on the current state; returns a copy of the new ``active`` (B,) mask."""
        new_active, restart = plan
        self.switches += new_active != self.active
        self.held = np.where(restart, 1, np.where(new_active, self.held + 1, 0))
        self.active = new_active
        self.fallback_steps += new_active
        return new_active.copy()

    def force(self, rows: np.ndarray) -> None:
        """Put ``rows`` on the fallback now (e.g. the agent proposed a non-finite action)."""
        rows = np.asarray(rows, dtype=bool)
        newly = rows & ~self.active
        self.switches += newly
        self.fallback_steps += newly  # the step was already counted as a learned one
        self.active = self.active | rows
        self.held = np.where(rows, 1, self.held)
