"""Fuzz the World gRPC service (and its health service) with generated messages and raw bytes.

A real world server (the real WarehouseWorld, tiny LiDAR) runs on loopback; hypothesis sends
Reset, Scan, Drive and Status requests, conforming and not, and raw bytes on every method. An
independent reference model of the documented rules (simulator/service.py's docstring,
docs/SIMULATOR.md "World service") tracks the world's episode, slot and pending Drives from the
replies and says what each call must get: OK, or one exact status with a message. UNKNOWN and
INTERNAL are never right. The slot deadline is long, so a slot closes only when both roles
drove it and the reference knows exactly when; ``Status`` is held to the server's cap
(``world_status_max_wait_s``) whatever it asks, and never to the caller's own deadline.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import grpc
import pytest
from google.protobuf.message import DecodeError, Message
from grpc_health.v1 import health_pb2
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from simulator.service import STATUS_REPLY_MARGIN_S, RunningWorldServer, start_world_server
from ugvedge.config import Settings, load_settings
from ugvedge.v1 import common_pb2, world_pb2

world_mod = pytest.importorskip("simulator.world")

SC = grpc.StatusCode
MAX_SLOTS = 8  # short episodes: Drives after the end and Resets get exercised too
CAP_S = 0.3  # service.world_status_max_wait_s
CLIENT_DEADLINE_S = 5.0  # every call's own deadline, far beyond the cap
SLACK_S = 3.0  # scheduling on a shared 2-core machine (a Reset settles physics)
ROLES = {common_pb2.ROLE_FRONT: "front", common_pb2.ROLE_REAR: "rear"}
REQUEST: dict[str, Any] = {
    "Reset": world_pb2.ResetRequest,
    "Scan": world_pb2.ScanRequest,
    "Drive": world_pb2.DriveRequest,
    "Status": world_pb2.StatusRequest,
}
REPLY: dict[str, Any] = {
    "Reset": world_pb2.WorldStatus,
    "Scan": world_pb2.ScanReply,
    "Drive": world_pb2.WorldStatus,
    "Status": world_pb2.WorldStatus,
}


def _settings() -> Settings:
    return load_settings(
        overrides={
            "sim": {"lidar_preset": "tiny", "max_slots": MAX_SLOTS},
            "service": {"world_slot_deadline_s": 600.0, "world_status_max_wait_s": CAP_S},
        }
    )


class WorldThread:
    """A world server on its own event loop in a background thread (the test is its client)."""

    def __init__(self, s: Settings) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        factory = lambda: world_mod.WarehouseWorld(s.sim, mode="direct")  # noqa: E731
        self.running: RunningWorldServer = self._call(
            start_world_server(s, factory, host="127.0.0.1", port=0)
        )
        self.target = f"127.0.0.1:{self.running.port}"

    def _call(self, coro: Any) -> Any:
        fut: Future[Any] = asyncio.run_coroutine_threadsafe(coro, self.loop)
        return fut.result(60)

    def stop(self) -> None:
        self._call(self.running.stop(0.2))
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)


@pytest.fixture(scope="module")
def world() -> Iterator[WorldThread]:
    srv = WorldThread(_settings())
    yield srv
    srv.stop()


# -- the reference model ---------------------------------------------------------------------
@dataclass
class Reference:
    """The world's state as its replies showed it, and the documented checks in their order."""

    v_max: float
    w_max: float
    episode: int = 0
    slot: int = 0
    done: bool = False
    pending: set[str] = field(default_factory=set)

    def judge(self, method: str, req: Any) -> grpc.StatusCode:
        """The status ``req`` must get (OK included); ``expected_wait_s`` says how long."""
        if method == "Reset":
            return SC.OK
        if method == "Scan":
            return self._slot_checks(req.role, int(req.slot), drive=False)
        if method == "Drive":
            if req.role not in ROLES or not req.HasField("command"):
                return SC.INVALID_ARGUMENT
            lin, ang, delay = req.command.linear_mps, req.command.angular_radps, req.apply_delay_s
            if not all(math.isfinite(v) for v in (lin, ang, delay)):
                return SC.INVALID_ARGUMENT
            if abs(lin) > self.v_max or abs(ang) > self.w_max or delay < 0:
                return SC.INVALID_ARGUMENT
            return self._slot_checks(req.role, int(req.slot), drive=True)
        t = req.timeout_s
        return SC.OK if math.isfinite(t) and t >= 0 else SC.INVALID_ARGUMENT

    def _slot_checks(self, role: int, slot: int, *, drive: bool) -> grpc.StatusCode:
        if role not in ROLES:
            return SC.INVALID_ARGUMENT
        if self.episode == 0 or (drive and self.done) or slot < self.slot:
            return SC.FAILED_PRECONDITION
        if slot > self.slot:
            return SC.OUT_OF_RANGE
        return SC.OK

    def expected_wait_s(self, req: world_pb2.StatusRequest) -> float:
        """How long an accepted Status blocks: nothing changes while it waits (one client, no
        slot deadline), so a wait that is not over at once runs to its timeout or the cap."""
        episode = req.episode if req.HasField("episode") else self.episode
        if req.wait_for_slot <= self.slot or episode != self.episode or self.done:
            return 0.0
        return min(req.timeout_s, CAP_S) if req.timeout_s > 0 else CAP_S

    def update(self, method: str, req: Any, reply: Any) -> None:
        """Take in an OK reply (checking what the reference can predict of it)."""
        if method == "Scan":
            assert reply.slot == self.slot and len(reply.points) == 12 * reply.num_points
            assert reply.HasField("goal") == (req.role == common_pb2.ROLE_FRONT)
            return
        if method == "Reset":
            assert reply.episode == self.episode + 1 and reply.slot == 0, reply
            self.pending = set()
        elif method == "Drive":
            self.pending.add(ROLES[req.role])
            if self.pending == {"front", "rear"}:  # the second Drive closes the slot
                assert reply.slot == self.slot + 1, (self.slot, reply)
                self.pending = set()
            else:
                assert reply.slot == self.slot, (self.slot, reply)
        else:
            assert (reply.episode, reply.slot, reply.done) == (self.episode, self.slot, self.done)
        self.episode, self.slot, self.done = int(reply.episode), int(reply.slot), reply.done


# -- generated requests -------------------------------------------------------------------------
FINE = st.floats(-1.5, 1.5)  # within the hardware limits (2 m/s, 2 rad/s)
HOSTILE = st.sampled_from([-0.0, 2.0, 2.0001, -50.0, 1e300, math.nan, math.inf, -math.inf])
VALUE = st.one_of(FINE, FINE, FINE, HOSTILE)
GOOD_ROLE = st.sampled_from([common_pb2.ROLE_FRONT, common_pb2.ROLE_REAR])
BAD_ROLE = st.sampled_from([common_pb2.ROLE_UNSPECIFIED, 3, 2**31 - 1, -1])
ROLE = st.one_of(GOOD_ROLE, GOOD_ROLE, GOOD_ROLE, BAD_ROLE)
UINT64 = st.integers(0, 2**64 - 1)


@st.composite
def slot_near(draw: Any, ref: Reference) -> int:
    """Mostly the current slot; sometimes the one before or after, or anything."""
    choice = draw(st.sampled_from(["now"] * 4 + ["before", "after", "any"]))
    if choice == "now":
        return ref.slot
    if choice == "before":
        return max(0, ref.slot - 1)
    if choice == "after":
        return ref.slot + draw(st.integers(1, 3))
    return draw(UINT64)


@st.composite
def message(draw: Any, method: str, ref: Reference) -> Message:
    """A request of ``method``: mostly well-formed and on time, some fields hostile."""
    if method == "Reset":
        return world_pb2.ResetRequest(seed=draw(st.integers(0, 1000) | UINT64))
    if method == "Scan":
        return world_pb2.ScanRequest(role=draw(ROLE), slot=draw(slot_near(ref)))
    if method == "Drive":
        if draw(st.booleans()):  # a well-formed Drive, on time, of a role still missing
            missing = [r for r, name in ROLES.items() if name not in ref.pending]
            pick = draw(st.integers(0, 1))  # the same draw whatever is missing (replayable)
            req = world_pb2.DriveRequest(role=missing[pick % len(missing)], slot=ref.slot)
            req.command.linear_mps, req.command.angular_radps = draw(FINE), draw(FINE)
            req.apply_delay_s = draw(st.floats(0, 0.3))
            return req
        req = world_pb2.DriveRequest(role=draw(ROLE), slot=draw(slot_near(ref)))
        if draw(st.integers(0, 5)):
            req.command.linear_mps, req.command.angular_radps = draw(VALUE), draw(VALUE)
        req.apply_delay_s = draw(st.one_of(st.floats(0, 0.3), st.floats(0, 0.3), HOSTILE))
        return req
    req = world_pb2.StatusRequest(
        wait_for_slot=draw(st.sampled_from([0, 0, ref.slot, ref.slot + 1]) | UINT64),
        timeout_s=draw(
            st.sampled_from([0.0, 0.0, 0.02, -0.0, -1.0, math.nan, math.inf, -math.inf, 1e300])
        ),
    )
    if draw(st.booleans()):
        req.episode = draw(st.sampled_from([ref.episode, max(0, ref.episode - 1)]) | UINT64)
    return req


@st.composite
def raw_bytes(draw: Any, method: str, ref: Reference) -> bytes:
    """Random bytes, or a generated message's bytes damaged (most of them no message)."""
    if draw(st.booleans()):
        return draw(st.binary(max_size=48))
    data = bytearray(draw(message(method, ref)).SerializeToString())
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, max(0, len(data))))
        op = draw(st.sampled_from(["cut", "insert", "flip"]))
        if op == "cut":
            del data[i:]
        elif op == "insert":
            data[i:i] = draw(st.sampled_from([b"\xff", b"\x0a\x7f", b"\x80", b"\x0b"]))
        elif data:
            data[min(i, len(data) - 1)] ^= 1 << draw(st.integers(0, 7))
    return bytes(data)


# -- the harness ------------------------------------------------------------------------------
class Harness:
    def __init__(self, target: str, s: Settings) -> None:
        self.channel = grpc.insecure_channel(target)
        self.ref = Reference(v_max=s.sim.hw_v_max_mps, w_max=s.sim.hw_w_max_radps)
        self.raw: dict[str, Callable[..., Any]] = {
            m: self.channel.unary_unary(
                f"/ugvedge.v1.World/{m}",
                request_serializer=lambda b: b,
                response_deserializer=REPLY[m].FromString,
            )
            for m in REQUEST
        }
        self.health = self.channel.unary_unary(
            "/grpc.health.v1.Health/Check",
            request_serializer=lambda b: b,
            response_deserializer=health_pb2.HealthCheckResponse.FromString,
        )
        self.outcomes: Counter[str] = Counter()
        self.slots_closed = 0
        self.waits: list[tuple[float, float]] = []  # (expected, measured) of blocking Status

    def sync(self) -> None:
        """Start the reference from the server's own state."""
        st_ = self.raw["Status"](b"", timeout=CLIENT_DEADLINE_S)
        self.ref.episode, self.ref.slot, self.ref.done = st_.episode, st_.slot, st_.done

    def call(self, method: str, data: bytes) -> None:
        try:
            req = REQUEST[method].FromString(data)
        except DecodeError:
            expected, req = SC.INVALID_ARGUMENT, None
        else:
            expected = self.ref.judge(method, req)
        wait = (
            self.ref.expected_wait_s(req)
            if method == "Status" and req is not None and expected == SC.OK
            else 0.0
        )
        t0 = time.perf_counter()
        try:
            reply, code = self.raw[method](data, timeout=CLIENT_DEADLINE_S), SC.OK
        except grpc.RpcError as exc:
            reply, code, details = None, exc.code(), exc.details()
            assert details, (method, req, code)  # every refusal says why
            if req is None:
                assert f"not a valid ugvedge.v1.{REQUEST[method].__name__}" in details, details
        elapsed = time.perf_counter() - t0
        self.outcomes[f"{method} {code.name}{' (bytes)' if req is None else ''}"] += 1
        assert code == expected, (method, req, data, code, expected, self.ref)
        assert elapsed < max(wait, 0.0) + SLACK_S, (method, req, elapsed, wait)
        if wait > 0:
            assert elapsed >= wait - 0.02, (req, elapsed, wait)  # it did wait, up to the cap
            self.waits.append((wait, elapsed))
        if code == SC.OK:
            before = self.ref.slot
            self.ref.update(method, req, reply)
            self.slots_closed += self.ref.slot > before and method == "Drive"

    def health_check(self, data: bytes) -> None:
        try:
            req = health_pb2.HealthCheckRequest.FromString(data)
        except DecodeError:
            expected = SC.INVALID_ARGUMENT
        else:
            known = req.service in ("", "ugvedge.v1.World")
            expected = SC.OK if known else SC.NOT_FOUND
        try:
            self.health(data, timeout=CLIENT_DEADLINE_S)
            code = SC.OK
        except grpc.RpcError as exc:
            code = exc.code()
        self.outcomes[f"Health.Check {code.name}"] += 1
        assert code == expected, (data, code, expected)


def test_world_fuzz(world: WorldThread, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING)
    h = Harness(world.target, _settings())
    h.sync()
    methods = ["Drive"] * 8 + ["Scan"] * 3 + ["Status"] * 5 + ["Reset"] * 2

    # no shrinking: the reference model's state moves with every call, so a replayed example
    # draws differently; a failure is reported as it happened
    @settings(max_examples=300, deadline=None, database=None, derandomize=True,
              phases=(Phase.explicit, Phase.reuse, Phase.generate, Phase.target),
              suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(st.data())
    def fuzz(data: st.DataObject) -> None:
        kind = data.draw(st.sampled_from(["message"] * 4 + ["bytes", "health"]))
        if kind == "health":
            health = health_pb2.HealthCheckRequest(
                service=data.draw(st.sampled_from(["", "ugvedge.v1.World", "nope"]))
            ).SerializeToString()
            h.health_check(data.draw(st.just(health) | st.binary(max_size=16)))
            return
        method = data.draw(st.sampled_from(methods))
        if kind == "bytes":
            h.call(method, data.draw(raw_bytes(method, h.ref)))
        else:
            h.call(method, data.draw(message(method, h.ref)).SerializeToString())

    try:
        fuzz()
    finally:
        h.channel.close()
    o = h.outcomes
    print(f"world fuzz: {sum(o.values())} calls, {h.slots_closed} slots closed, "
          f"{len(h.waits)} blocking Status calls, {dict(o)}")  # fmt: skip
    assert not any("UNKNOWN" in k or "INTERNAL" in k for k in o), o
    # each common verdict was exercised (which others come up depends on when slots close, so
    # on the machine's speed: the reference model checks whichever do, exactly)
    for code in ("OK", "INVALID_ARGUMENT", "FAILED_PRECONDITION"):
        assert any(k.endswith(code) for k in o), (code, o)
    assert o["Reset OK"] and o["Scan OK"] and h.slots_closed >= 5, (h.slots_closed, o)
    assert sum(v for k, v in o.items() if "(bytes)" in k) >= 20, o
    assert h.waits, "no Status call blocked"
    crashes = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert not crashes, [r.getMessage() for r in crashes][:5]  # no handler failed


def test_status_wait_ends_before_the_callers_deadline(world: WorldThread) -> None:
    """A wait longer than the caller's deadline (the cap is 0.3 s here, the deadline shorter:
    0.25 s) answers OK with the state just before that deadline, not DEADLINE_EXCEEDED."""
    with grpc.insecure_channel(world.target) as ch:
        status = ch.unary_unary(
            "/ugvedge.v1.World/Status",
            request_serializer=world_pb2.StatusRequest.SerializeToString,
            response_deserializer=world_pb2.WorldStatus.FromString,
        )
        reset = ch.unary_unary(
            "/ugvedge.v1.World/Reset",
            request_serializer=world_pb2.ResetRequest.SerializeToString,
            response_deserializer=world_pb2.WorldStatus.FromString,
        )
        now = reset(world_pb2.ResetRequest(seed=1), timeout=CLIENT_DEADLINE_S)  # not done
        far = world_pb2.StatusRequest(wait_for_slot=2**64 - 1, timeout_s=1e300)
        far.episode = now.episode
        t0 = time.perf_counter()
        reply = status(far, timeout=0.25)
        elapsed = time.perf_counter() - t0
        assert reply.episode == now.episode and reply.slot == now.slot
        assert 0.25 - STATUS_REPLY_MARGIN_S - 0.02 <= elapsed < 0.25, elapsed
        t0 = time.perf_counter()
        status(far, timeout=CLIENT_DEADLINE_S)  # the same wait, a generous deadline: the cap
        assert CAP_S - 0.02 <= time.perf_counter() - t0 < CAP_S + SLACK_S
