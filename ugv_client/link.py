"""The UGV's side of the EdgeOffload contract, through the proxy (the wireless uplink).

``EdgeLink`` joins the session, opens the Control stream bound to it (``StreamBinding`` as the
stream's metadata) and turns the downlink stream into
"the answer to my slot t": the edge sends every role a downlink for every processed slot, so the
answer is the first downlink whose slot is >= t (older ones are stale and skipped). Any way the
link can fail (Join refused or unreachable, stream ended or broken, no answer in time) surfaces as
``LinkDown`` so the client has exactly one fail-safe path.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from dataclasses import dataclass

import grpc

from ugv_client.onboard import OnboardStack
from ugvedge import __version__
from ugvedge.config import Settings
from ugvedge.frames import role_to_proto
from ugvedge.rpc_options import channel_options
from ugvedge.tls import aio_channel
from ugvedge.v1 import edge_pb2, edge_pb2_grpc

log = logging.getLogger(__name__)


class LinkDown(Exception):
    """The edge (or the uplink to it) cannot be used right now; reconnect."""


@dataclass(frozen=True)
class _StreamEnd:
    why: str


class EdgeLink:
    """One UGV's session with the edge: Join, the Control stream, ReportEpisode."""

    def __init__(
        self,
        target: str,
        settings: Settings,
        *,
        role: str,
        pair_id: str,
        stack: OnboardStack,
        join_timeout_s: float = 5.0,
    ) -> None:
        self.target = target
        self.settings = settings
        self.role = role
        self.pair_id = pair_id
        self.stack = stack
        self.join_timeout_s = join_timeout_s
        self._channel: grpc.aio.Channel | None = None
        self._stub: edge_pb2_grpc.EdgeOffloadStub | None = None
        self._call = None
        self._reader: asyncio.Task[None] | None = None
        self._inbox: asyncio.Queue[edge_pb2.Downlink | _StreamEnd] = asyncio.Queue()
        self.token = ""
        self.join_reply: edge_pb2.JoinReply | None = None

    @property
    def connected(self) -> bool:
        return self._call is not None

    async def connect(self) -> edge_pb2.JoinReply:
        """Join (new token) and open a fresh Control stream; LinkDown if the edge is not there.

        A codec mismatch is not a link problem: CodecMismatchError goes to the caller."""
        await self.disconnect()
        if self._channel is None:
            self._channel = aio_channel(
                self.target, self.settings, channel_options(self.settings, fast_reconnect=True)
            )
            self._stub = edge_pb2_grpc.EdgeOffloadStub(self._channel)
        assert self._stub is not None
        try:
            reply = await self._stub.Join(
                edge_pb2.JoinRequest(
                    pair_id=self.pair_id,
                    role=role_to_proto(self.role),  # type: ignore[arg-type]
                    client_version=__version__,
                    encoder_version=self.stack.encoder_version,
                ),
                timeout=self.join_timeout_s,
            )
        except grpc.aio.AioRpcError as exc:
            if exc.code() in (grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.PERMISSION_DENIED):
                raise ValueError(f"edge refused Join: {exc.details()}") from exc
            raise LinkDown(f"join: {exc.code().name}: {exc.details()}") from exc
        self.stack.check_codec(reply.codec_id, reply.codec_version)
        self.token = reply.session_token
        self.join_reply = reply
        self._inbox = asyncio.Queue()
        # the session is bound once, in the stream's metadata; frames carry only what changes
        self._call = self._stub.Control(
            metadata=self.stack.binding(self.token, self.pair_id).metadata()
        )
        self._reader = asyncio.create_task(self._read(self._call, self._inbox))
        log.info(
            "%s/%s joined via %s: codec %s@%s, k0=%d, strategy %s",
            self.pair_id,
            self.role,
            self.target,
            reply.codec_id,
            reply.codec_version,
            reply.initial_k,
            reply.strategy,
        )
        return reply

    async def send(self, frame: edge_pb2.UplinkFrame) -> None:
        if self._call is None:
            raise LinkDown("no Control stream")
        try:
            await self._call.write(frame)
        except (grpc.aio.AioRpcError, grpc.aio.UsageError, asyncio.InvalidStateError) as exc:
            raise LinkDown(f"uplink write failed: {exc!r}") from exc

    async def answer(self, slot: int, timeout_s: float) -> edge_pb2.Downlink:
        """The downlink answering ``slot`` (first with slot >= it); LinkDown on timeout/end."""
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout_s
        while True:
            left = end - loop.time()
            if left <= 0:
                raise LinkDown(f"no downlink for slot {slot} within {timeout_s:.2f} s")
            try:
                item = await asyncio.wait_for(self._inbox.get(), left)
            except TimeoutError:
                continue
            if isinstance(item, _StreamEnd):
                raise LinkDown(item.why)
            if item.slot >= slot:
                return item
            log.debug("%s: stale downlink for slot %d (waiting for %d)", self.role, item.slot, slot)

    async def report_episode(self, info, *, slots: int) -> int:
        """ReportEpisode with the world's ground truth; LinkDown if it cannot be delivered."""
        if self._stub is None or not self.token:
            raise LinkDown("not joined")
        req = edge_pb2.EpisodeReport(
            session_token=self.token,
            pair_id=self.pair_id,
            seed=info.seed,
            outcome=info.outcome,
            reason=info.reason or ("success" if info.outcome == "success" else "aborted"),
            slots=slots,
            sim_time_s=info.sim_time_s,
        )
        try:
            ack = await self._stub.ReportEpisode(req, timeout=self.join_timeout_s)
        except grpc.aio.AioRpcError as exc:
            if exc.code() == grpc.StatusCode.INVALID_ARGUMENT:
                raise ValueError(f"edge refused the episode report: {exc.details()}") from exc
            raise LinkDown(f"report: {exc.code().name}: {exc.details()}") from exc
        return int(ack.episode_id)

    async def disconnect(self) -> None:
        """End the Control stream (if any); the channel is kept for the next connect."""
        call, self._call = self._call, None
        reader, self._reader = self._reader, None
        if call is not None:
            call.cancel()
        if reader is not None:
            reader.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await reader

    async def close(self) -> None:
        await self.disconnect()
        if self._channel is not None:
            await self._channel.close()
            self._channel = None
            self._stub = None

    @staticmethod
    async def _read(call, inbox: asyncio.Queue) -> None:
        try:
            while True:
                dl = await call.read()
                if dl is grpc.aio.EOF:
                    inbox.put_nowait(_StreamEnd("edge ended the Control stream"))
                    return
                inbox.put_nowait(dl)
        except asyncio.CancelledError:
            raise
        except grpc.aio.AioRpcError as exc:
            inbox.put_nowait(_StreamEnd(f"Control stream: {exc.code().name}: {exc.details()}"))
        except Exception as exc:  # noqa: BLE001 - any stream failure is a link failure
            inbox.put_nowait(_StreamEnd(f"Control stream: {exc!r}"))
