"""`Counters`: the base of the CAN backends' stats dataclasses (integer counters that only grow)."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field, fields


@dataclass
class Counters:
    """Integer counters, the subclass's fields, counted from several threads under one lock."""

    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False, kw_only=True)

    def count(self, name: str, n: int = 1) -> None:
        """Add `n` to counter `name` (thread-safe). Raises AttributeError for an unknown counter."""
        with self._lock:
            setattr(self, name, getattr(self, name) + n)

    def snapshot(self) -> dict[str, int]:
        """Every counter's value now, as a plain dict (it pickles, e.g. across processes)."""
        with self._lock:
            return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "_lock"}
