"""The run clock: wall time of a run across its starts, and its training time outside evaluations [s]."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager


class RunClock:
    """Wall-clock accounting of one start of a run, in seconds.

    `wall_s()`: since the run first began (the earlier starts' `wall_before_s` included). `train_wall_s()`:
    the same less the time spent in evaluations (`evaluating()`). `epoch_steps_per_s(steps)`: env steps per
    second of training time since the previous call (or since the clock started).
    """

    def __init__(self, wall_before_s: float = 0.0, train_wall_before_s: float = 0.0) -> None:
        self._wall_before_s, self._train_wall_before_s = wall_before_s, train_wall_before_s
        self._start = time.perf_counter()
        self._eval_s = 0.0
        self._lap = self._train_elapsed()

    def wall_s(self) -> float:
        """Wall time of the run so far [s]."""
        return self._wall_before_s + time.perf_counter() - self._start

    def train_wall_s(self) -> float:
        """Wall time of the run so far outside evaluations [s]."""
        return self._train_wall_before_s + self._train_elapsed()

    @contextmanager
    def evaluating(self) -> Iterator[None]:
        """Count the enclosed time as evaluation, not training."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self._eval_s += time.perf_counter() - t0

    def epoch_steps_per_s(self, steps: int) -> float:
        """`steps` env steps over the training time since the previous call [steps/s] (NaN: no time passed)."""
        now = self._train_elapsed()
        elapsed, self._lap = now - self._lap, now
        return round(steps / elapsed, 1) if elapsed > 0 else float("nan")

    def _train_elapsed(self) -> float:
        return time.perf_counter() - self._start - self._eval_s
