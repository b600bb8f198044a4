"""The paper's random-switching baseline, as an administrator."""

from __future__ import annotations

from typing import Any

import numpy as np


class RandomSwitch:
    """
    The paper's random-switching baseline as a drop-in administrator: each step the fallback is chosen with
    probability ``rate`` (score 1 with probability ``rate``, else 0; threshold 0.5; memoryless).

    :param rate: probability of using the fallback at each step (the paper matches its method's 60.4 %).
    :param seed: seed of the draws (the paper averages over 100 seeds).
    """

    threshold = 0.5
    exit_threshold = 0.5
    min_dwell = 1

    def __init__(self, rate: float, seed: int | None = None) -> None:
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"rate must be in [0, 1], got {rate}")
        self.rate = float(rate)
        self.reseed(seed)

    @property
    def constant(self) -> bool:
        """Whether every draw gives the same decision whatever the seed: rate 1 always switches and rate 0
        never does (the draws lie in [0, 1)), so all seeds drive the same episodes."""
        return self.rate in (0.0, 1.0)

    def reseed(self, seed: int | None = None) -> None:
        """Restart the random stream."""
        self._rng = np.random.default_rng(seed)
        self._width, self._rows = 0, None  # see keep_rows

    def start(self, case_seeds: Any) -> None:
        """A new batch of episodes (``SwitchingPolicy.start``): one draw per case, the stream goes on."""
        self._width, self._rows = len(case_seeds), None

    def keep_rows(self, rows: np.ndarray) -> None:
        """The batch narrows to ``rows`` (indices into the current rows): later calls still draw one number
        per row of the batch before it narrowed and use the kept rows' ones, so that every row sees the same
        draws as in the whole batch."""
        current = np.arange(self._width) if self._rows is None else self._rows
        self._rows = current[np.asarray(rows, dtype=np.int64)]

    def score(self, observation: Any):
        """1.0 (switch) with probability ``rate`` per observation, else 0.0; a scalar for one observation."""
        # only the number of rows matters: a draw needs no more of the observation than its humans' shape
        humans = np.asarray(observation["humans"])
        single = humans.ndim == 2
        rows = 1 if single else len(humans)
        if self._rows is not None and rows != len(self._rows):  # another batch: the narrowing is over
            self._rows = None
        if self._rows is None:
            self._width = rows
            draws = self._rng.random(rows)
        else:
            draws = self._rng.random(self._width)[self._rows]
        draws = (draws < self.rate).astype(np.float64)
        return np.float64(draws[0]) if single else draws

    def __repr__(self) -> str:
        return f"RandomSwitch(rate={self.rate})"
