"""Fuzz the edge's Control stream with generated and mutated UplinkFrames (hypothesis).

Every frame goes as raw bytes over a real stream to a real edge server. An independent
reference model of the documented frame checks (docs/EDGE.md, "Frame checks") says what each
frame must get: a downlink (valid), nothing (a duplicate slot), or one exact gRPC status; the
server must answer exactly that, with a non-empty message, and never crash. Meanwhile two valid
pairs run on the same server from another thread: every one of their slots must be answered
with the very command their own latents give (computed offline), never a stop or a late path.

`test_fuzz_frames_quick` (200 frames) runs in the quick suite; `test_fuzz_frames_10k` sends
10,000 fuzzed frames (slow).
"""

from __future__ import annotations

import logging
import math
import threading
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import grpc
import httpx
import numpy as np
import pytest
from google.protobuf.message import DecodeError
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ugvedge.frames import build_uplink_frame
from ugvedge.v1 import edge_pb2

SC = grpc.StatusCode
GOAL = (4.0, 0.3, -0.2)
VALID_PAIRS = ("ok-0", "ok-1")


# -- the reference model ---------------------------------------------------------------------
@dataclass
class RefSession:
    pair_id: str
    role: str
    last_slot: int | None = None


@dataclass
class Reference:
    """What the edge must answer, from docs/EDGE.md's check table (first failing check)."""

    sessions: dict[str, RefSession]
    codec: dict[str, tuple[str, str]]  # role -> (codec_id, version)
    stream_session: RefSession | None = None
    tally: Counter = field(default_factory=Counter)

    def judge(self, data: bytes) -> str | SC:
        """ "ok", "duplicate", or the status code the frame must be refused with."""
        try:
            f = edge_pb2.UplinkFrame.FromString(data)
        except DecodeError:
            return SC.INVALID_ARGUMENT
        sess = self.sessions.get(f.session_token)
        if sess is None:
            return SC.UNAUTHENTICATED
        role = {1: "front", 2: "rear"}.get(int(f.role))
        if role is None:
            return SC.INVALID_ARGUMENT
        if f.pair_id != sess.pair_id or role != sess.role:
            return SC.PERMISSION_DENIED
        if self.stream_session is not None and self.stream_session is not sess:
            return SC.PERMISSION_DENIED
        self.stream_session = sess
        slot, last = int(f.slot), sess.last_slot
        if last is not None and slot == last:
            return "duplicate"
        if last is not None and slot < last and slot != 0:
            return SC.FAILED_PRECONDITION
        if (f.codec_id, f.codec_version) != self.codec[role]:
            return SC.FAILED_PRECONDITION
        if not 1 <= f.k <= 127:
            return SC.INVALID_ARGUMENT
        size = {edge_pb2.DTYPE_FLOAT32: 4, edge_pb2.DTYPE_FLOAT16: 2}.get(int(f.dtype))
        if size is None or len(f.payload) != f.k * size:
            return SC.INVALID_ARGUMENT
        wire = np.dtype("<f4") if size == 4 else np.dtype("<f2")
        if not np.isfinite(np.frombuffer(f.payload, dtype=wire)).all():
            return SC.INVALID_ARGUMENT
        if role == "front":
            g = f.goal
            goal = (g.distance_m, g.bearing_rad, g.heading_error_rad)
            if not f.HasField("goal") or not all(math.isfinite(v) for v in goal):
                return SC.INVALID_ARGUMENT
        elif f.HasField("goal"):
            return SC.INVALID_ARGUMENT
        if f.HasField("channel"):
            c = f.channel
            vals = (c.gain_db, c.rate_bps, c.t_up_s)
            if not all(math.isfinite(v) for v in vals) or c.t_up_s < 0 or c.rate_bps < 0:
                return SC.INVALID_ARGUMENT
        if not math.isfinite(f.scan_time_s):
            return SC.INVALID_ARGUMENT
        return "ok"


# -- generated and mutated frames -------------------------------------------------------------
FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -1.0, 1e300, float("nan"), float("inf"), -float("inf")]),
)
TEXT = st.text(max_size=40)
UINT32 = st.integers(0, 2**32 - 1)
UINT64 = st.integers(0, 2**64 - 1)


@st.composite
def fuzz_frame(draw: Any, h: FuzzHarness) -> bytes:
    """A valid next frame of the fuzz pair's front UGV, then 0..4 field mutations, or raw
    byte-level damage of it, or a frame generated from scratch."""
    kind = draw(st.sampled_from(["mutate"] * 6 + ["bytes", "scratch"]))
    front = h.sessions["fz-front"]
    last = front.last_slot if front.last_slot is not None else -1
    if kind == "scratch":
        f = edge_pb2.UplinkFrame(
            session_token=draw(st.one_of(TEXT, st.sampled_from(h.tokens))),
            pair_id=draw(st.one_of(TEXT, st.just("fz"))).replace("ok-", "xx-"),
            role=draw(st.integers(0, 5)),
            slot=draw(st.integers(0, 2**40)),
            k=draw(UINT32),
            payload=draw(st.binary(max_size=600)),
            dtype=draw(st.integers(0, 4)),
            codec_id=draw(st.one_of(TEXT, st.just(h.codec["front"][0]))),
            codec_version=draw(st.one_of(TEXT, st.just(h.codec["front"][1]))),
            scan_time_s=draw(FLOATS),
            episode_seed=draw(UINT64),
        )
        if draw(st.booleans()):
            f.goal.distance_m, f.goal.bearing_rad = draw(FLOATS), draw(FLOATS)
        return f.SerializeToString()
    k = draw(st.integers(1, 127))
    z = np.asarray(draw(st.lists(st.floats(-5, 5, width=32), min_size=k, max_size=k)), "<f4")
    f = build_uplink_frame(
        token=front.token, pair_id="fz", role="front", slot=last + 1, latent_z=z, k=k,
        codec=h.codecs["front"], dtype=draw(st.sampled_from(["float32", "float16"])),
        goal=GOAL, scan_time_s=0.1 * (last + 1), episode_seed=draw(UINT64),
    )  # fmt: skip
    if draw(st.booleans()):
        f.channel.gain_db, f.channel.rate_bps = draw(st.floats(-40, 40)), 1e5
        f.channel.t_up_s, f.channel.bits_on_air = draw(st.floats(0, 0.5)), 8 * f.ByteSize()
    if kind == "bytes":
        data = bytearray(f.SerializeToString())
        for _ in range(draw(st.integers(1, 4))):
            op = draw(st.sampled_from(["flip", "cut", "insert"]))
            i = draw(st.integers(0, max(0, len(data) - 1)))
            if op == "flip" and data:
                data[i] ^= 1 << draw(st.integers(0, 7))
            elif op == "cut":
                del data[i:]
            else:
                data[i:i] = draw(st.binary(min_size=1, max_size=8))
        return bytes(data)
    for _ in range(draw(st.integers(0, 4))):
        field_ = draw(st.sampled_from(MUTATIONS))
        field_(f, draw, h, last)
    return f.SerializeToString()


def _m_token(f, draw, h, last):
    f.session_token = draw(st.one_of(st.text(max_size=40), st.sampled_from(h.tokens)))


def _m_token_char(f, draw, h, last):
    t = list(f.session_token or "x" * 32)
    i = draw(st.integers(0, len(t) - 1))
    t[i] = draw(st.sampled_from("abcXYZ019-_"))
    f.session_token = "".join(t)


def _m_pair(f, draw, h, last):
    f.pair_id = draw(st.one_of(TEXT, st.sampled_from(["fz", "other", ""]))).replace("ok-", "xx-")


def _m_role(f, draw, h, last):
    f.role = draw(st.integers(0, 7))


def _m_slot(f, draw, h, last):
    f.slot = draw(st.sampled_from([0, max(0, last), max(0, last - 1), last + 2, last + 1000]))


def _m_k(f, draw, h, last):
    f.k = draw(st.one_of(UINT32, st.sampled_from([0, 1, 127, 128, 2**32 - 1])))


def _m_payload(f, draw, h, last):
    choice = draw(st.sampled_from(["random", "trim", "nonfinite"]))
    if choice == "random":
        f.payload = draw(st.binary(max_size=600))
    elif choice == "trim" and f.payload:
        f.payload = f.payload[: draw(st.integers(0, len(f.payload) - 1))]
    else:
        wire = "<f2" if f.dtype == edge_pb2.DTYPE_FLOAT16 else "<f4"
        whole = len(f.payload) // np.dtype(wire).itemsize * np.dtype(wire).itemsize
        v = np.frombuffer(f.payload[:whole], wire).copy()
        if v.size:
            v[draw(st.integers(0, v.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        f.payload = v.tobytes()


def _m_dtype(f, draw, h, last):
    f.dtype = draw(st.integers(0, 9))


def _m_codec(f, draw, h, last):
    if draw(st.booleans()):
        f.codec_id = draw(st.one_of(TEXT, st.sampled_from(["lsa", "prefix"])))
    else:
        f.codec_version = draw(TEXT)


def _m_goal(f, draw, h, last):
    if draw(st.booleans()):
        f.ClearField("goal")
    else:
        f.goal.heading_error_rad = draw(FLOATS)


def _m_stamp(f, draw, h, last):
    f.channel.gain_db, f.channel.rate_bps, f.channel.t_up_s = (
        draw(FLOATS),
        draw(FLOATS),
        draw(FLOATS),
    )


def _m_scan_time(f, draw, h, last):
    f.scan_time_s = draw(FLOATS)


MUTATIONS = [_m_token, _m_token_char, _m_pair, _m_role, _m_slot, _m_k, _m_payload, _m_dtype,
             _m_codec, _m_goal, _m_stamp, _m_scan_time]  # fmt: skip


# -- the harness ------------------------------------------------------------------------------
@dataclass
class FuzzSession(RefSession):
    token: str = ""


class FuzzHarness:
    """The fuzz pair (front fuzzed, rear a well-behaved companion), valid pairs beside it."""

    def __init__(self, edge: Any, connect: Any, raw_stream: Any) -> None:
        self.edge = edge
        self.raw_stream = raw_stream
        self.codecs = edge.service.codecs
        self.channel = grpc.insecure_channel(edge.grpc_target)
        self.fz = connect(edge, "fz")
        self.valid = {p: connect(edge, p) for p in VALID_PAIRS}
        self.sessions: dict[str, FuzzSession] = {
            "fz-front": FuzzSession("fz", "front", token=self.fz["front"].token),
            "fz-rear": FuzzSession("fz", "rear", token=self.fz["rear"].token),
        }
        for p, pair in self.valid.items():
            for r in ("front", "rear"):
                self.sessions[f"{p}-{r}"] = FuzzSession(p, r, token=pair[r].token)
        # never the companion's token: the fuzzed stream must not take its session over
        self.tokens = [s.token for s in self.sessions.values()
                       if s.role == "front" or s.pair_id != "fz"]  # fmt: skip
        self.codec = {r: (c.codec_id, c.version) for r, c in self.codecs.items()}
        self.ref = Reference(
            sessions={s.token: s for s in self.sessions.values()}, codec=self.codec
        )
        self.stream = self.raw_stream(self.channel)
        self.frames = 0
        self.outcomes: Counter = Counter()

    def check(self, data: bytes) -> None:
        expected = self.ref.judge(data)
        self.stream.send(data)
        self.frames += 1
        self.outcomes[expected if isinstance(expected, str) else expected.name] += 1
        if expected == "duplicate":
            return  # dropped silently; the stream goes on (a wrong error shows on the next frame)
        if expected == "ok":
            f = edge_pb2.UplinkFrame.FromString(data)
            slot = int(f.slot)
            self.ref.stream_session.last_slot = slot  # type: ignore[union-attr]
            rear = self.sessions["fz-rear"]
            self.fz["rear"].send(slot)
            rear.last_slot = slot
            for got in (self.stream.next(), self.fz["rear"].stream.recv(timeout=10)):
                assert isinstance(got, edge_pb2.Downlink), (f, got)
                assert got.slot == slot and not got.stop, (f, got)
            return
        got = self.stream.next()
        assert isinstance(got, grpc.RpcError), (expected, got, edge_pb2.UplinkFrame.FromString(
            data) if _parses(data) else data)  # fmt: skip
        assert got.code() == expected, (expected, got.code(), got.details(), data)
        assert got.details(), (expected, data)
        self.stream.close()
        self.stream = self.raw_stream(self.channel)  # a refused frame ends its stream only
        self.ref.stream_session = None


def _parses(data: bytes) -> bool:
    try:
        edge_pb2.UplinkFrame.FromString(data)
    except DecodeError:
        return False
    return True


class ValidPairs(threading.Thread):
    """Valid pairs driving slot after slot; every answer checked against the offline command."""

    def __init__(self, harness: FuzzHarness, expected: Any) -> None:
        super().__init__(daemon=True)
        self.h = harness
        self.expected = expected
        self.stop = threading.Event()
        self.slots = 0
        self.errors: list[str] = []

    def run(self) -> None:
        rng = np.random.default_rng(0)
        slot = 1  # slot 0 was sent by the fixture
        while not self.stop.is_set():
            for _name, pair in self.h.valid.items():
                zf = rng.normal(size=8).astype(np.float32)
                zr = rng.normal(size=8).astype(np.float32)
                pair["front"].send(slot, z=zf), pair["rear"].send(slot, z=zr)
                want = self.expected(self.h.edge, zf, 8, zr, 8, slot=slot)
                for role, cmd in (("front", want[0]), ("rear", want[1])):
                    try:
                        dl = pair[role].stream.recv(timeout=10)
                    except Exception as exc:  # noqa: BLE001 - reported by the test
                        self.errors.append(f"{role} slot {slot}: {exc!r}")
                        return
                    if dl.slot != slot or dl.stop:
                        self.errors.append(f"{role} slot {slot}: {dl}")
                    got = (dl.command.linear_mps, dl.command.angular_radps)
                    if got != pytest.approx(cmd, abs=1e-5):
                        self.errors.append(f"{role} slot {slot}: command {got} != {cmd}")
            self.slots += 1
            slot += 1


def _run_fuzz(start_edge, connect, expected, raw_stream, caplog, n: int) -> None:
    caplog.set_level(logging.WARNING)
    edge = start_edge(default_strategy="fixed:8", slot_deadline_s=5.0)
    h = FuzzHarness(edge, connect, raw_stream)
    for pair in (h.fz, *h.valid.values()):  # every pair mid-episode first
        pair["front"].send(0), pair["rear"].send(0)
        assert pair["front"].stream.recv().slot == pair["rear"].stream.recv().slot == 0
    for s in h.sessions.values():
        s.last_slot = 0
    valid = ValidPairs(h, expected)
    valid.start()

    @settings(max_examples=n, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(st.data())
    def fuzz(data: st.DataObject) -> None:
        h.check(data.draw(fuzz_frame(h)))

    try:
        fuzz()
    finally:
        valid.stop.set()
        valid.join(30)
    assert h.frames >= n
    assert not valid.errors, valid.errors[:5]
    assert valid.slots >= 1
    # the server is alive and its counters agree with the reference model's verdicts
    stats = httpx.get(f"{edge.admin_url}/v1/stats").json()["frames"]
    o = h.outcomes
    refused = sum(v for k, v in o.items() if k not in ("ok", "duplicate"))
    assert stats["out_of_order"] + stats["invalid"] == refused, (stats, o)
    assert stats["duplicate"] == o["duplicate"], (stats, o)
    assert stats["late"] == 0 and stats["dropped_late"] == 0, stats
    metrics = httpx.get(f"{edge.admin_url}/metrics").text
    assert 'frames_rejected_total{code="INTERNAL"}' not in metrics
    assert 'frames_rejected_total{code="UNKNOWN"}' not in metrics
    # several kinds of verdicts were exercised, valid frames among them
    assert o["ok"] > 0 and len(o) >= 5, o
    crashes = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert not crashes, [r.getMessage() for r in crashes][:5]  # no handler failed, none logged
    print(f"fuzz: {h.frames} frames, verdicts {dict(o)}, valid-pair slots {valid.slots}")


def test_fuzz_frames_quick(start_edge, connect, expected, raw_stream, caplog) -> None:
    _run_fuzz(start_edge, connect, expected, raw_stream, caplog, 200)


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_fuzz_frames_10k(start_edge, connect, expected, raw_stream, caplog) -> None:
    _run_fuzz(start_edge, connect, expected, raw_stream, caplog, 10_000)
