"""DeadlineQueue: one timer for every slot deadline; answered slots never fire. The timing tests
run on a virtual clock (``virtual_time``): deadlines fire at exact instants, whatever the load."""

from __future__ import annotations

import asyncio

import pytest

from edge_service.deadlines import DeadlineQueue


def test_fires_after_the_delay_in_order_and_skips_answered(virtual_time) -> None:
    async def go() -> tuple[list[tuple[str, float]], int, int]:
        live = {"a", "b", "c"}
        fired: list[tuple[str, float]] = []
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        q: DeadlineQueue[str] = DeadlineQueue(
            0.05, is_live=live.__contains__, on_due=lambda x: fired.append((x, loop.time() - t0))
        )
        q.add("a")
        await asyncio.sleep(0.02)
        q.add("b")
        q.add("c")
        live.discard("b")  # answered before its deadline
        await asyncio.sleep(0.1)
        return fired, q.live(), len(q)

    fired, live_left, queued = virtual_time(go())
    assert [x for x, _ in fired] == ["a", "c"]
    # each at its own deadline: "a" 0.05 s after it was added, "c" 0.05 s after 0.02 s
    assert fired[0][1] == pytest.approx(0.05, abs=1e-6)
    assert fired[1][1] == pytest.approx(0.07, abs=1e-6)
    assert live_left == 0 and queued == 0


def test_stale_heads_are_dropped_as_new_deadlines_arrive() -> None:
    async def go() -> int:
        live: set[int] = set()
        q: DeadlineQueue[int] = DeadlineQueue(10.0, is_live=live.__contains__, on_due=print)
        for i in range(1000):  # each slot answered before the next one opens
            live.add(i)
            q.add(i)
            live.discard(i)
        n = len(q)
        q.cancel()
        return n

    assert asyncio.run(go()) == 1  # only the newest entry is kept, not a thousand


def test_deadline_added_while_firing_gets_its_own_timer(virtual_time) -> None:
    async def go() -> list[tuple[str, float]]:
        fired: list[tuple[str, float]] = []
        loop = asyncio.get_running_loop()
        q: DeadlineQueue[str] = DeadlineQueue(0.02, is_live=lambda _x: True, on_due=print)

        def due(x: str) -> None:
            fired.append((x, loop.time()))
            if x == "first":
                q.add("second")

        q._on_due = due
        t0 = loop.time()
        q.add("first")
        await asyncio.sleep(0.1)
        return [(x, t - t0) for x, t in fired]

    fired = virtual_time(go())
    assert [x for x, _ in fired] == ["first", "second"]
    assert [t for _, t in fired] == pytest.approx([0.02, 0.04], abs=1e-6)
