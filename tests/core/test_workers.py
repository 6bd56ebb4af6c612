"""The one worker-pool helper: per-process state from an initializer, ordered and unordered maps."""

from __future__ import annotations

import os
from typing import Any

import pytest

from ugvedge.workers import map_in_workers, worker_state


def _init(offset: int) -> dict[str, Any]:
    return {"offset": offset, "pid": os.getpid(), "seen": 0}


def _fn(x: int) -> tuple[int, int]:
    w = worker_state()
    w["seen"] += 1
    return x + w["offset"], w["pid"]


CLOSED: list[int] = []


def _close(state: dict[str, Any]) -> None:
    CLOSED.append(state["seen"])


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize("ordered", [True, False])
def test_every_item_once_with_the_workers_own_state(workers: int, ordered: bool) -> None:
    CLOSED.clear()
    out = list(
        map_in_workers(
            _init, (100,), _fn, range(12), workers=workers, close=_close, ordered=ordered
        )
    )
    values = [v for v, _pid in out]
    assert sorted(values) == list(range(100, 112))
    if ordered:
        assert values == list(range(100, 112))
    pids = {pid for _v, pid in out}
    if workers == 1:
        assert pids == {os.getpid()} and CLOSED == [12]  # built and released here
        assert worker_state() == {}
    else:
        assert os.getpid() not in pids and CLOSED == []  # pool workers release their own


def test_a_failing_item_stops_the_unordered_map() -> None:
    with pytest.raises(ZeroDivisionError):
        list(map_in_workers(_init, (0,), _div, [1, 0, 2, 3, 4, 5], workers=2, ordered=False))


def _div(x: int) -> float:
    return 1 / x
