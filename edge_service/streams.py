"""The outbound side of one Control stream: a queue the handler coroutine writes from.

Downlinks for a stream are produced wherever its pair's slot gets processed (often while
handling the *partner's* frame, or on a deadline timer), so every stream has a queue drained by
its own handler coroutine; writes, an abort and the end of the stream are thereby serialized.
A client that stops reading is cut off (RESOURCE_EXHAUSTED) instead of growing the queue.
"""

from __future__ import annotations

import asyncio
import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import grpc

from edge_service.sessions import Session
from ugvedge.v1 import edge_pb2

_ids = itertools.count(1)


@dataclass(slots=True)
class Outbound:
    """One downlink and who to tell once it is written (slot latency)."""

    downlink: edge_pb2.Downlink
    on_written: Callable[[], None] | None = None


@dataclass(frozen=True)
class Abort:
    code: grpc.StatusCode
    message: str


class _Close:
    def __repr__(self) -> str:
        return "CLOSE"


CLOSE = _Close()


class StreamChannel:
    """State and outbound queue of one open Control RPC."""

    def __init__(self, max_pending: int, peer: str = "") -> None:
        self.id = next(_ids)
        self.peer = peer
        self.max_pending = max_pending
        self.queue: asyncio.Queue[Any] = asyncio.Queue()
        self.session: Session | None = None  # set with the first accepted frame (attach)
        self.bound: Session | None = None  # the session the stream's metadata binds it to
        self.dtype = "float32"  # the payload dtype of its binding
        self.last_frame_slot: int | None = None  # newest slot this client sent and we accepted
        self.last_answered_slot: int | None = None
        self.eof = False
        self.closed = False
        self.refused = False  # the edge ended it for a refused frame (the UGV is still there)

    @property
    def pair_id(self) -> str | None:
        return self.session.pair_id if self.session else None

    @property
    def role(self) -> str | None:
        return self.session.role if self.session else None

    def send(self, item: Outbound) -> bool:
        """Queue a downlink; False when the stream is closing or the client stopped reading."""
        if self.closed:
            return False
        if self.queue.qsize() >= self.max_pending:
            self.abort(
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"client is not reading downlinks ({self.max_pending} pending); stream dropped",
            )
            return False
        self.queue.put_nowait(item)
        slot = int(item.downlink.slot)
        if self.last_answered_slot is None or slot > self.last_answered_slot:
            self.last_answered_slot = slot
        if self.eof and not self.outstanding():
            self.close()
        return True

    def send_stop(self, reason: str) -> bool:
        """Tell the UGV to stop (graceful shutdown): its fail-safe zero command follows."""
        slot = self.last_answered_slot if self.last_answered_slot is not None else 0
        return self.send(Outbound(edge_pb2.Downlink(slot=slot, stop=True, stop_reason=reason)))

    def outstanding(self) -> bool:
        """Whether the client sent a frame that has not been answered yet."""
        if self.last_frame_slot is None:
            return False
        return self.last_answered_slot is None or self.last_answered_slot < self.last_frame_slot

    def on_eof(self) -> None:
        """The client half-closed: end once its last frame is answered."""
        self.eof = True
        if not self.outstanding():
            self.close()

    def abort(self, code: grpc.StatusCode, message: str) -> None:
        if self.closed:
            return
        self.closed = True
        self.queue.put_nowait(Abort(code, message))

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.queue.put_nowait(CLOSE)
