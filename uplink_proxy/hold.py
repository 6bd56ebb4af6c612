"""Hold a coroutine until a wall-clock deadline, to well under a millisecond when the CPU is free.

asyncio's epoll selector rounds every timeout *up* to a whole millisecond, so a plain
``asyncio.sleep`` wakes 0-1 ms late (measured here: p50 ~0.8 ms late). We sleep until
``spin_s`` before the deadline and then poll the loop with ``sleep(0)`` until it passes: other
tasks and streams keep running during the poll (it yields every iteration), and one loop pass
is tens of microseconds, so the hold ends within that of its deadline (measured p50 ~3 us).
The cost is up to ``spin_s`` of loop polling per frame; ``spin_s = 0`` turns it off.

All times are ``time.perf_counter()`` seconds (CLOCK_MONOTONIC on Linux).
"""

from __future__ import annotations

import asyncio
import time

now = time.perf_counter


async def hold_until(deadline: float, spin_s: float) -> float:
    """Return at ``deadline`` (or at once if it has passed); returns the time it returned."""
    t = now()
    remaining = deadline - t - spin_s
    if remaining > 0:
        await asyncio.sleep(remaining)
    t = now()
    while t < deadline:
        await asyncio.sleep(0)
        t = now()
    return t
