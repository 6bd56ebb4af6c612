"""DeadlineQueue: one timer for every slot deadline; answered slots never fire."""

from __future__ import annotations

import asyncio

from edge_service.deadlines import DeadlineQueue


def test_fires_after_the_delay_in_order_and_skips_answered() -> None:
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

    fired, live_left, queued = asyncio.run(go())
    assert [x for x, _ in fired] == ["a", "c"]
    assert 0.05 <= fired[0][1] < 0.09 and 0.07 <= fired[1][1] < 0.12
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


def test_deadline_added_while_firing_gets_its_own_timer() -> None:
    async def go() -> list[str]:
        fired: list[str] = []
        q: DeadlineQueue[str] = DeadlineQueue(0.02, is_live=lambda _x: True, on_due=fired.append)

        def due(x: str) -> None:
            fired.append(x)
            if x == "first":
                q.add("second")

        q._on_due = due
        q.add("first")
        await asyncio.sleep(0.1)
        return fired

    assert asyncio.run(go()) == ["first", "second"]
