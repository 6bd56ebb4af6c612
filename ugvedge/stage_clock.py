"""Optional timing points of the slot pipeline, read by `ugvedge bench slot`.

The pipeline's own code (``training.pair_loop.InProcessPair``, ``ugv_client.onboard.OnboardStack``,
``ugv_client.encoder.OnboardEncoder``) marks its stages with ``with stage(clock, "name"):``.
Why marks in the pipeline rather than a timed copy of it in the benchmark: a copy drifts from
the code it claims to measure (a stage reordered, batched or added there is not seen here); the
marks time exactly the calls the pipeline makes, in its order. ``clock`` is None unless a
benchmark sets one; a mark then costs one comparison and a shared no-op context manager (about
a microsecond, measured on this 2-core machine under load, against a slot of tens of
milliseconds), and nothing else changes.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import Any

_NO_OP: AbstractContextManager[None] = contextlib.nullcontext()


@dataclass(frozen=True)
class SlotTimes:
    """One slot: wall time since the previous slot ended (or since ``restart``), the seconds
    spent in each marked stage, and what the pipeline said about the slot (``meta``)."""

    wall_s: float
    stages: dict[str, float]
    meta: dict[str, Any] = field(default_factory=dict)


class StageClock:
    """Accumulates seconds per stage name until ``take`` or ``end_slot``.

    A stage marked twice in one slot (e.g. the LSA encode on the UGV and the decode at the edge,
    both ``codec.<role>``) adds up. ``end_slot`` closes the slot's record and hands it to
    ``on_slot``; the pipeline calls it where its slot ends (after the physics step).
    Single-threaded use: one slot at a time, as the pipeline runs them."""

    def __init__(self, on_slot: Callable[[SlotTimes], None] | None = None) -> None:
        self.on_slot = on_slot
        self._stages: dict[str, float] = {}
        self._t_slot = time.perf_counter()

    def add(self, name: str, seconds: float) -> None:
        self._stages[name] = self._stages.get(name, 0.0) + seconds

    def take(self) -> dict[str, float]:
        """The stages accumulated so far, and start afresh (the slot timer keeps running)."""
        out, self._stages = self._stages, {}
        return out

    def restart(self) -> None:
        """Drop what was accumulated and restart the slot timer (e.g. before an episode)."""
        self._stages = {}
        self._t_slot = time.perf_counter()

    def end_slot(self, **meta: Any) -> SlotTimes:
        now = time.perf_counter()
        rec = SlotTimes(wall_s=now - self._t_slot, stages=self.take(), meta=meta)
        self._t_slot = now
        if self.on_slot is not None:
            self.on_slot(rec)
        return rec


class _Span:
    __slots__ = ("clock", "name", "t0")

    def __init__(self, clock: StageClock, name: str) -> None:
        self.clock = clock
        self.name = name
        self.t0 = 0.0

    def __enter__(self) -> None:
        self.t0 = time.perf_counter()

    def __exit__(self, *exc: object) -> None:
        self.clock.add(self.name, time.perf_counter() - self.t0)


def stage(clock: StageClock | None, name: str) -> AbstractContextManager[None]:
    """``with stage(clock, name):`` times its body into ``clock``; a no-op when clock is None."""
    return _NO_OP if clock is None else _Span(clock, name)
