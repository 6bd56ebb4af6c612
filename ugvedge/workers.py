"""One worker-pool helper: a per-process state built once by an initializer, and a map over it,
in this process (``workers <= 1``) or in a ``ProcessPoolExecutor`` of ``workers`` processes.

The heavy objects of an episode runner (a PyBullet world, a pair with its encoders, policies)
cannot be pickled, so each worker builds its own from picklable arguments (settings JSON, paths)
and keeps it for every item it runs. ``init(*init_args)`` returns that state as a dict; ``fn``
reads it with ``worker_state()``; results come back in item order. ``init`` and ``fn`` must be
module-level functions (the pool pickles them by reference).

Core module: the standard library only.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

_STATE: dict[str, Any] = {}


def worker_state() -> dict[str, Any]:
    """The state this process's initializer built."""
    return _STATE


def _initialize(init: Callable[..., dict[str, Any]], init_args: tuple[Any, ...]) -> None:
    _STATE.clear()
    _STATE.update(init(*init_args))


def map_in_workers(
    init: Callable[..., dict[str, Any]],
    init_args: tuple[Any, ...],
    fn: Callable[[Any], Any],
    items: Iterable[Any],
    *,
    workers: int,
    close: Callable[[dict[str, Any]], None] | None = None,
    ordered: bool = True,
) -> Iterator[Any]:
    """``fn(item)`` for each item, as the results come: in item order, or (``ordered=False``) as
    each finishes, with at most 2 x ``workers`` items submitted at a time, so the pool keeps the
    items' order of work and an interrupt leaves no long queue to drain. With ``workers <= 1``
    the state is built here and ``close(state)`` releases it when the map ends (or fails); pool
    workers release theirs when they exit."""
    if workers <= 1:
        _initialize(init, init_args)
        try:
            for item in items:
                yield fn(item)
        finally:
            if close is not None:
                close(_STATE)
            _STATE.clear()
        return
    with ProcessPoolExecutor(workers, initializer=_initialize, initargs=(init, init_args)) as pool:
        if ordered:
            yield from pool.map(fn, list(items))
            return
        queue = deque(items)
        running: set[Future[Any]] = set()
        try:
            while queue or running:
                while queue and len(running) < 2 * workers:
                    running.add(pool.submit(fn, queue.popleft()))
                finished, running = wait(running, return_when=FIRST_COMPLETED)
                for fut in finished:
                    yield fut.result()
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
