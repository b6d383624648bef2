"""`BusDriver`: what the CAN backends' drivers (MIT and CiA 402) share behind the hal.Arm front.

Feedback is stamped with the bus's clock (`time.time()`), the control thread keeps absolute deadlines one
period apart (missed ones skipped, counted in `stats.overruns`), and the receive path hands faults to the
control thread through one pending-fault slot (the first one wins).
"""

from __future__ import annotations

import collections
import math
import threading
import time
from typing import Protocol

import numpy as np

from hal.can.counters import Counters
from hal.realtime import freeze_heap, thaw_heap
from hal.types import ArmState


class _Stamped(Protocol):
    bus_ts: np.ndarray  # bus timestamp of each joint's last feedback [s, time.time()]


class BusDriver:
    """Mixin of a threaded CAN driver; the class sets the attributes declared here before its threads start."""

    _state_lock: threading.Lock
    _measured: _Stamped
    _period_s: float  # control period [s]
    _fault_lock: threading.Lock
    _pending_fault: str | None
    stats: Counters  # with an `overruns` counter
    tick_times_s: collections.deque[float]  # when each control period started [s, time.perf_counter()]

    _heap_frozen: bool = False  # this connection holds a hal.realtime.freeze_heap()

    def _hold_frozen_heap(self) -> None:
        """Freeze the heap for this connection (once, however often it is called before `_release_heap`)."""
        if not self._heap_frozen:
            freeze_heap()
            self._heap_frozen = True

    def _release_heap(self) -> None:
        """End this connection's freeze, if it holds one (the last holder's thaw unfreezes the heap)."""
        if self._heap_frozen:
            thaw_heap()
            self._heap_frozen = False

    def _monitor_now_s(self) -> float:
        return time.time()  # the clock of the bus timestamps

    def _driver_sample_times_s(self, state: ArmState) -> np.ndarray:
        with self._state_lock:
            return self._measured.bus_ts.copy()

    def _advance(self) -> None:
        time.sleep(self._period_s)

    def _next_deadline(self, deadline: float) -> float:
        """The control thread's deadline one period after `deadline` [s, time.perf_counter()].

        A deadline already past is moved on by whole periods, counted in `stats.overruns`.
        """
        deadline += self._period_s
        now = time.perf_counter()
        if now > deadline:
            self.stats.count("overruns")
            deadline += math.ceil((now - deadline) / self._period_s) * self._period_s
        return deadline

    def _request_fault(self, reason: str) -> None:
        """Leave `reason` for the control thread, unless a fault is already pending."""
        with self._fault_lock:
            if self._pending_fault is None:
                self._pending_fault = reason

    def _take_pending_fault(self) -> str | None:
        """The pending fault's reason (None: none), clearing it."""
        with self._fault_lock:
            reason, self._pending_fault = self._pending_fault, None
        return reason
