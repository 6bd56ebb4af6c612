"""Fuzz the edge's Control stream with generated and mutated stream bindings and UplinkFrames
(hypothesis).

Every stream opens with a (sometimes damaged) binding in its metadata, and every frame goes as
raw bytes over it to a real edge server. An independent reference model of the documented
checks (docs/EDGE.md, "Frame checks") says what each stream open and frame must get: a downlink
(valid), nothing (a duplicate slot), or one exact gRPC status; the server must answer exactly
that, with a non-empty message, and never crash. Meanwhile two valid pairs run on the same
server from another thread: every one of their slots must be answered with the very command
their own latents give (computed offline), never a stop or a late path.

`test_fuzz_frames_quick` (200 examples) runs in the quick suite; `test_fuzz_frames_10k` sends
10,000 fuzzed examples (slow).
"""

from __future__ import annotations

import logging
import math
import string
import threading
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import grpc
import httpx
import numpy as np
import pytest
from google.protobuf.message import DecodeError
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from ugvedge.frames import (
    MD_CODEC,
    MD_CODEC_VERSION,
    MD_DTYPE,
    MD_PAIR,
    MD_ROLE,
    MD_TOKEN,
    build_uplink_frame,
)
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
    """What the edge must answer, from docs/EDGE.md's check table (first failing check): the
    stream's binding when it opens, then each frame against that binding."""

    sessions: dict[str, RefSession]
    codec: dict[str, tuple[str, str]]  # role -> (codec_id, version)
    stream_session: RefSession | None = None
    stream_dtype: str = "float32"
    tally: Counter = field(default_factory=Counter)

    def judge_binding(self, md: dict[str, str]) -> str | SC:
        """ "ok" (and the stream is bound) or the status the stream open must get."""
        token = md.get(MD_TOKEN, "")
        if not token:
            return SC.UNAUTHENTICATED
        if not md.get(MD_PAIR):
            return SC.INVALID_ARGUMENT
        role = md.get(MD_ROLE, "")
        if role not in ("front", "rear") or md.get(MD_DTYPE, "") not in ("float32", "float16"):
            return SC.INVALID_ARGUMENT
        sess = self.sessions.get(token)
        if sess is None:
            return SC.UNAUTHENTICATED
        if md[MD_PAIR] != sess.pair_id or role != sess.role:
            return SC.PERMISSION_DENIED
        if (md.get(MD_CODEC, ""), md.get(MD_CODEC_VERSION, "")) != self.codec[role]:
            return SC.FAILED_PRECONDITION
        self.stream_session, self.stream_dtype = sess, md[MD_DTYPE]
        return "ok"

    def judge(self, data: bytes) -> str | SC:
        """ "ok", "duplicate", or the status code the frame must be refused with."""
        try:
            f = edge_pb2.UplinkFrame.FromString(data)
        except DecodeError:
            return SC.INVALID_ARGUMENT
        sess = self.stream_session
        assert sess is not None and sess.role == "front"
        slot, last = int(f.slot), sess.last_slot
        if last is not None and slot == last:
            return "duplicate"
        if last is not None and slot < last and slot != 0:
            return SC.FAILED_PRECONDITION
        if not 1 <= f.k <= 127:
            return SC.INVALID_ARGUMENT
        wire = np.dtype("<f4") if self.stream_dtype == "float32" else np.dtype("<f2")
        if len(f.payload) != f.k * wire.itemsize:
            return SC.INVALID_ARGUMENT
        if not np.isfinite(np.frombuffer(f.payload, dtype=wire)).all():
            return SC.INVALID_ARGUMENT
        if len(f.goal) != 3 or not all(math.isfinite(v) for v in f.goal):
            return SC.INVALID_ARGUMENT  # the fuzzed stream is the front's: goal required
        if f.HasField("channel"):
            c = f.channel
            vals = (c.gain_db, c.rate_bps, c.t_up_s)
            if not all(math.isfinite(v) for v in vals) or c.t_up_s < 0 or c.rate_bps < 0:
                return SC.INVALID_ARGUMENT
        return "ok"  # emulation bookkeeping is the proxy's, never checked by the edge


# -- generated and mutated bindings and frames --------------------------------------------------
FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -1.0, 1e300, float("nan"), float("inf"), -float("inf")]),
)
MD_TEXT = st.text(alphabet=string.ascii_letters + string.digits + "-_.", max_size=40)
UINT32 = st.integers(0, 2**32 - 1)
UINT64 = st.integers(0, 2**64 - 1)
MD_KEYS = (MD_TOKEN, MD_PAIR, MD_ROLE, MD_CODEC, MD_CODEC_VERSION, MD_DTYPE)


@st.composite
def fuzz_binding(draw: Any, h: FuzzHarness) -> dict[str, str]:
    """The fuzz front's binding; a quarter of new streams get 1..3 of its fields damaged."""
    md = dict(h.fz["front"].binding.metadata())
    if draw(st.integers(0, 3)) == 0:
        candidates = {
            MD_TOKEN: h.tokens,
            MD_PAIR: ["fz", "other", ""],
            MD_ROLE: ["front", "rear", "side", ""],
            MD_CODEC: ["lsa", "prefix"],
            MD_CODEC_VERSION: [h.codec["front"][1], "0" * 16],
            MD_DTYPE: ["float32", "float16", "int8", ""],
        }
        for _ in range(draw(st.integers(1, 3))):
            key = draw(st.sampled_from(MD_KEYS))
            if draw(st.booleans()):
                md.pop(key, None)
            else:
                value = draw(st.one_of(MD_TEXT, st.sampled_from(candidates[key])))
                md[key] = value.replace("ok-", "xx-")  # never a valid pair's own binding
    return md


@st.composite
def fuzz_frame(draw: Any, h: FuzzHarness) -> bytes:
    """A valid next frame of the fuzz pair's front UGV, then 0..4 field mutations, or raw
    byte-level damage of it, or a frame generated from scratch."""
    kind = draw(st.sampled_from(["mutate"] * 6 + ["bytes", "scratch"]))
    front = h.sessions["fz-front"]
    last = front.last_slot if front.last_slot is not None else -1
    if kind == "scratch":
        f = edge_pb2.UplinkFrame(
            slot=draw(st.integers(0, 2**40)),
            k=draw(UINT32),
            payload=draw(st.binary(max_size=600)),
            goal=draw(st.lists(FLOATS, max_size=5)),
        )
        if draw(st.booleans()):
            f.emulation.episode_seed = draw(UINT64)
        return f.SerializeToString()
    k = draw(st.integers(1, 127))
    z = np.asarray(draw(st.lists(st.floats(-5, 5, width=32), min_size=k, max_size=k)), "<f4")
    dtype = h.ref.stream_dtype if draw(st.integers(0, 4)) else "float16"
    f = build_uplink_frame(
        role="front", slot=last + 1, latent_z=z, dtype=dtype, goal=GOAL,
        episode_seed=draw(UINT64), position_xy=(draw(st.floats(-50, 50)), 0.0),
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
        field_(f, draw, h, last, dtype)
    return f.SerializeToString()


def _m_slot(f, draw, h, last, dtype):
    f.slot = draw(st.sampled_from([0, max(0, last), max(0, last - 1), last + 2, last + 1000]))


def _m_k(f, draw, h, last, dtype):
    f.k = draw(st.one_of(UINT32, st.sampled_from([0, 1, 127, 128, 2**32 - 1])))


def _m_payload(f, draw, h, last, dtype):
    choice = draw(st.sampled_from(["random", "trim", "nonfinite"]))
    if choice == "random":
        f.payload = draw(st.binary(max_size=600))
    elif choice == "trim" and f.payload:
        f.payload = f.payload[: draw(st.integers(0, len(f.payload) - 1))]
    else:
        wire = "<f2" if dtype == "float16" else "<f4"
        whole = len(f.payload) // np.dtype(wire).itemsize * np.dtype(wire).itemsize
        v = np.frombuffer(f.payload[:whole], wire).copy()
        if v.size:
            v[draw(st.integers(0, v.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        f.payload = v.tobytes()


def _m_goal(f, draw, h, last, dtype):
    choice = draw(st.sampled_from(["clear", "count", "value"]))
    if choice == "clear":
        del f.goal[:]
    elif choice == "count":
        del f.goal[:]
        f.goal.extend(draw(st.lists(st.floats(-5, 5, width=32), max_size=6)))
    elif len(f.goal):
        f.goal[draw(st.integers(0, len(f.goal) - 1))] = draw(FLOATS)


def _m_stamp(f, draw, h, last, dtype):
    f.channel.gain_db, f.channel.rate_bps, f.channel.t_up_s = (
        draw(FLOATS),
        draw(FLOATS),
        draw(FLOATS),
    )


def _m_emulation(f, draw, h, last, dtype):
    f.emulation.episode_seed = draw(UINT64)
    f.emulation.position.x_m, f.emulation.position.y_m = draw(FLOATS), draw(FLOATS)


MUTATIONS = [_m_slot, _m_k, _m_payload, _m_goal, _m_stamp, _m_emulation]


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
        self.stream: Any = None  # opened by the next example, with the binding it draws
        self.frames = 0
        self.examples = 0
        self.outcomes: Counter = Counter()

    def check(self, md: dict[str, str], data: bytes) -> None:
        self.examples += 1
        if self.stream is None:  # a fresh stream: bound by this example's binding
            self.stream = self.raw_stream(self.channel, list(md.items()))
            verdict = self.ref.judge_binding(md)
            if verdict != "ok":
                self._expect_refusal(verdict, md)
                return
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
        self._expect_refusal(expected, data)

    def _expect_refusal(self, expected: SC, what: Any) -> None:
        if isinstance(what, dict):  # the binding was refused (frames count their own verdicts)
            self.outcomes[f"binding {expected.name}"] += 1
        got = self.stream.next()
        assert isinstance(got, grpc.RpcError), (expected, got, what)
        assert got.code() == expected, (expected, got.code(), got.details(), what)
        assert got.details(), (expected, what)
        self.stream.close()
        self.stream = None  # a refused stream or frame ends its stream only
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
              # the model's state moves with every example: no shrinking replays
              phases=(Phase.explicit, Phase.reuse, Phase.generate, Phase.target),
              suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(st.data())
    def fuzz(data: st.DataObject) -> None:
        h.check(data.draw(fuzz_binding(h)), data.draw(fuzz_frame(h)))

    try:
        fuzz()
    finally:
        valid.stop.set()
        valid.join(30)
    assert h.examples >= n and h.frames > n // 2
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
    assert o["ok"] > 0 and len(o) >= 5 and any(k.startswith("binding") for k in o), o
    crashes = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert not crashes, [r.getMessage() for r in crashes][:5]  # no handler failed, none logged
    print(f"fuzz: {h.frames} frames, verdicts {dict(o)}, valid-pair slots {valid.slots}")


def test_fuzz_frames_quick(start_edge, connect, expected, raw_stream, caplog) -> None:
    _run_fuzz(start_edge, connect, expected, raw_stream, caplog, 200)


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_fuzz_frames_10k(start_edge, connect, expected, raw_stream, caplog) -> None:
    _run_fuzz(start_edge, connect, expected, raw_stream, caplog, 10_000)
