"""Real-time scheduling of a thread (Linux SCHED_FIFO), where the OS permits it."""

from __future__ import annotations

import os


def request_fifo(priority: int, native_id: int = 0) -> str:
    """SCHED_FIFO `priority` (1..99) for the thread `native_id` (0: the calling thread; threads it starts
    inherit it). Returns what the OS gave: "SCHED_FIFO <priority>", or "refused: <reason>" where it does not
    permit it (no CAP_SYS_NICE or rtprio limit) or has no such policy. Never raises for a refusal."""
    try:
        os.sched_setscheduler(native_id, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        return f"refused: {exc}"
    return f"SCHED_FIFO {priority}"
