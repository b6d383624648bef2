"""What keeps a control thread on time: real-time scheduling (Linux SCHED_FIFO) where the OS permits it,
and a heap the garbage collector does not scan in full while the arm runs."""

from __future__ import annotations

import gc
import os
import threading


def request_fifo(priority: int, native_id: int = 0) -> str:
    """SCHED_FIFO `priority` (1..99) for the thread `native_id` (0: the calling thread; threads it starts
    inherit it). Returns what the OS gave: "SCHED_FIFO <priority>", or "refused: <reason>" where it does not
    permit it (no CAP_SYS_NICE or rtprio limit) or has no such policy. Never raises for a refusal."""
    try:
        os.sched_setscheduler(native_id, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        return f"refused: {exc}"
    return f"SCHED_FIFO {priority}"


_holders = 0  # connections that hold the heap frozen
_holders_lock = threading.Lock()


def freeze_heap() -> int:
    """Move every object the garbage collector tracks into its permanent generation (`gc.freeze`, a constant-time
    list splice: no pause); returns how many objects are frozen. Pair each call with `thaw_heap()`.

    A full collection stops every thread of the process while it scans all tracked objects: with torch,
    pybullet and the CAN stack loaded (~180k objects) that is 90-190 ms (AMD EPYC, 2 cores), which a
    250 Hz control thread meets as a stall of 20-45 periods, and which stalls in-process heartbeat and
    feedback threads past their supervision times. While frozen, a full collection scans only what was made
    since (well under 1 ms). Nothing frozen is collected until the last thaw, garbage included, so no
    collection runs here either (it would be the very pause this avoids). A backend freezes at connect and
    thaws at close. Never raises.
    """
    global _holders
    with _holders_lock:
        _holders += 1
        gc.freeze()
        return gc.get_freeze_count()


def thaw_heap() -> None:
    """End one `freeze_heap()`; the last one returns the frozen objects to the collector (`gc.unfreeze`), so
    they are collected again (and freed at exit). Never raises."""
    global _holders
    with _holders_lock:
        _holders = max(_holders - 1, 0)
        if _holders == 0:
            gc.unfreeze()
