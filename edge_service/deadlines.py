"""Slot deadlines of every pair behind one event-loop timer.

Every pair slot gets a deadline ``delay_s`` after its first frame, and nearly every slot is
answered long before it (both frames arrive within milliseconds). One ``call_later`` per slot,
cancelled a few milliseconds later, costs a timer-heap push and a cancelled handle for each of
thousands of slots a second. All deadlines here have the same delay, so arrival order is due
order: a FIFO holds them, entries whose slot was answered meanwhile are dropped from its head
as new ones arrive, and a single timer waits for the oldest live one.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")
log = logging.getLogger(__name__)

# asyncio runs a timer up to its clock resolution early; an entry that close to due is due
_EARLY_S = time.get_clock_info("monotonic").resolution + 1e-6


class DeadlineQueue(Generic[T]):
    """``add(item)``: ``on_due(item)`` runs ``delay_s`` later unless ``is_live(item)`` is false
    by then. Runs on the event loop that calls ``add``."""

    def __init__(
        self, delay_s: float, *, is_live: Callable[[T], bool], on_due: Callable[[T], None]
    ) -> None:
        self.delay_s = float(delay_s)
        self._is_live = is_live
        self._on_due = on_due
        self._q: deque[tuple[float, T]] = deque()
        self._timer: asyncio.TimerHandle | None = None

    def __len__(self) -> int:
        return len(self._q)

    def live(self) -> int:
        """Deadlines still to come (entries not yet dropped may be stale)."""
        return sum(1 for _, item in self._q if self._is_live(item))

    def add(self, item: T) -> None:
        q = self._q
        while q and not self._is_live(q[0][1]):
            q.popleft()
        loop = asyncio.get_running_loop()
        q.append((loop.time() + self.delay_s, item))
        if self._timer is None:
            self._timer = loop.call_at(q[0][0], self._fire)

    def _fire(self) -> None:
        self._timer = None
        loop = asyncio.get_running_loop()
        q = self._q
        while q:
            due, item = q[0]
            if not self._is_live(item):
                q.popleft()
                continue
            if due > loop.time() + _EARLY_S:
                break
            q.popleft()
            try:
                self._on_due(item)
            except Exception:  # one slot's failure must not stop every later deadline
                log.exception("slot deadline handler failed")
        if q and self._timer is None:
            self._timer = loop.call_at(q[0][0], self._fire)

    def cancel(self) -> None:
        """Forget every deadline (shutdown)."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self._q.clear()
