"""Fixtures: a real edge server on loopback ports with stand-in models, and blocking UGV clients
that talk to it through real gRPC stubs."""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest

from edge_service.background import EdgeInThread
from edge_service.loading import load_models
from edge_service.stand_in import build_stand_in_models
from ugvedge.config import Settings, load_settings
from ugvedge.frames import StreamBinding, build_uplink_frame, role_to_proto
from ugvedge.observation import control_observation, front_command, k_observation, rear_command
from ugvedge.v1 import edge_pb2, edge_pb2_grpc

ADMIN_TOKEN = "test-admin-token-0123456789"
GOAL = (4.0, 0.3, -0.2)


@pytest.fixture(scope="session")
def models_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Tiny untrained PPO policies (net_arch [16]) and synthetic codec bases, built once."""
    d = tmp_path_factory.mktemp("edge-models")
    build_stand_in_models(d, load_settings(), seed=0, net_arch=[16])
    return d


def edge_settings(tmp_path: Path, models_dir: Path, **edge: Any) -> Settings:
    overrides: dict[str, Any] = {
        "paths": {"models_dir": str(models_dir), "db_path": str(tmp_path / "edge.sqlite3")},
        "service": {"edge_port": 0, "admin_port": 0, "host": "127.0.0.1"},
        "edge": {"admin_token": ADMIN_TOKEN, "store_flush_s": 0.05, **edge},
    }
    return load_settings(overrides=overrides)


@pytest.fixture
def start_edge(tmp_path: Path, models_dir: Path) -> Iterator[Callable[..., EdgeInThread]]:
    """``start_edge(**edge_settings)`` -> a running EdgeInThread, stopped at teardown."""
    running: list[EdgeInThread] = []

    def _start(settings: Settings | None = None, **edge: Any) -> EdgeInThread:
        s = settings or edge_settings(tmp_path, models_dir, **edge)
        codecs, policies = load_models(s)
        e = EdgeInThread(s, codecs=codecs, policies=policies).start()
        running.append(e)
        return e

    yield _start
    for e in running:
        e.stop()


class _ControlPump:
    """A Control stream call fed from a queue, its downlinks (then StopIteration or the
    RpcError it ended with) pumped into another by a daemon thread."""

    def __init__(self, control: Callable[[Iterator[Any]], Any]) -> None:
        self._out: queue.Queue[Any] = queue.Queue()
        self._in: queue.Queue[Any] = queue.Queue()
        self._call = control(iter(self._out.get, None))
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        try:
            for dl in self._call:
                self._in.put(dl)
            self._in.put(StopIteration())
        except grpc.RpcError as exc:
            self._in.put(exc)


class RawStream(_ControlPump):
    """A Control stream that sends raw bytes (so malformed messages reach the server), bound by
    ``metadata`` (a session's binding, or none)."""

    def __init__(self, channel: grpc.Channel, metadata: Any = None) -> None:
        call = channel.stream_stream(
            "/ugvedge.v1.EdgeOffload/Control",
            request_serializer=lambda b: b,
            response_deserializer=edge_pb2.Downlink.FromString,
        )
        super().__init__(lambda it: call(it, metadata=metadata))

    def send(self, data: bytes) -> None:
        self._out.put(data)

    def next(self, timeout: float = 10.0) -> Any:
        return self._in.get(timeout=timeout)

    def close(self) -> None:
        self._out.put(None)


@pytest.fixture
def raw_stream() -> type[RawStream]:
    """``raw_stream(channel)``: a raw-bytes Control stream (the fuzz tests)."""
    return RawStream


class UgvStream(_ControlPump):
    """One Control stream driven from blocking code: ``send`` frames, ``recv`` downlinks.
    ``metadata``: the stream's binding (``StreamBinding.metadata()``), or anything a test wants
    the edge to see at stream open."""

    def __init__(self, stub: edge_pb2_grpc.EdgeOffloadStub, metadata: Any = None) -> None:
        super().__init__(lambda it: stub.Control(it, metadata=metadata))

    def send(self, frame: edge_pb2.UplinkFrame) -> None:
        self._out.put(frame)

    def recv(self, timeout: float = 5.0) -> edge_pb2.Downlink:
        item = self._in.get(timeout=timeout)
        if isinstance(item, BaseException):
            raise item
        return item

    def expect_error(self, timeout: float = 5.0) -> grpc.RpcError:
        """The status the stream ended with (skipping downlinks before it)."""
        while True:
            item = self._in.get(timeout=timeout)
            if isinstance(item, grpc.RpcError):
                return item
            if isinstance(item, StopIteration):
                raise AssertionError("stream ended without an error status")

    def nothing_within(self, seconds: float) -> bool:
        try:
            self._in.get(timeout=seconds)
        except queue.Empty:
            return True
        return False

    def close(self) -> None:
        self._out.put(None)

    def cancel(self) -> None:
        """End the RPC abruptly, as a crashed client's connection does."""
        self._call.cancel()


class Ugv:
    """A UGV's session with the edge (real stub on a real channel)."""

    def __init__(self, channel: grpc.Channel, pair_id: str, role: str, codec: Any) -> None:
        self.stub = edge_pb2_grpc.EdgeOffloadStub(channel)
        self.pair_id = pair_id
        self.role = role
        self.codec = codec
        self.join_reply = self.stub.Join(
            edge_pb2.JoinRequest(pair_id=pair_id, role=role_to_proto(role), client_version="t")
        )
        self.token = self.join_reply.session_token
        self.binding = StreamBinding(
            token=self.token,
            pair_id=pair_id,
            role=role,
            codec_id=codec.codec_id,
            codec_version=codec.version,
            dtype="float32",
        )
        self.stream = UgvStream(self.stub, self.binding.metadata())

    def frame(
        self,
        slot: int,
        k: int = 8,
        *,
        z: np.ndarray | None = None,
        gain_db: float | None = None,
        t_up_s: float = 0.0,
    ) -> edge_pb2.UplinkFrame:
        if z is None:
            z = np.random.default_rng([slot, k, len(self.role)]).normal(size=k).astype(np.float32)
        f = build_uplink_frame(
            role=self.role,
            slot=slot,
            latent_z=z,
            dtype="float32",
            goal=GOAL if self.role == "front" else None,
        )
        if gain_db is not None:
            f.channel.gain_db = gain_db
            f.channel.rate_bps = 1e5
            f.channel.bits_on_air = 8 * f.ByteSize()
            f.channel.t_up_s = t_up_s
        return f

    def send(self, slot: int, k: int = 8, **kw: Any) -> edge_pb2.UplinkFrame:
        f = self.frame(slot, k, **kw)
        self.stream.send(f)
        return f

    def reopen(self, metadata: Any = None) -> None:
        """A new Control stream, bound to this session (or by ``metadata``)."""
        self.stream = UgvStream(
            self.stub, self.binding.metadata() if metadata is None else metadata
        )


@pytest.fixture
def connect() -> Iterator[Callable[..., dict[str, Ugv]]]:
    """``connect(edge, pair_id)`` -> {"front": Ugv, "rear": Ugv} on one channel."""
    channels: list[grpc.Channel] = []
    ugvs: list[Ugv] = []

    def _connect(edge: EdgeInThread, pair_id: str) -> dict[str, Ugv]:
        ch = grpc.insecure_channel(edge.grpc_target)
        channels.append(ch)
        pair = {r: Ugv(ch, pair_id, r, edge.service.codecs[r]) for r in ("front", "rear")}
        ugvs.extend(pair.values())
        return pair

    yield _connect
    for u in ugvs:
        u.stream.close()
    for ch in channels:
        ch.close()


@pytest.fixture
def expected() -> Callable[..., Any]:
    """What the edge must answer for one slot, computed offline from its codecs and policies:
    ``expected(edge, z_front, k_front, z_rear, k_rear, gains, slot)`` -> (front cmd, rear cmd,
    ks); ``slot`` matters for the front's soft-start speed."""

    def _expected(
        edge: EdgeInThread,
        z_front: np.ndarray,
        k_front: int,
        z_rear: np.ndarray,
        k_rear: int,
        gains: tuple[float, float] = (0.0, 0.0),
        slot: int = 0,
    ) -> Any:
        svc = edge.service
        xf = svc.codecs["front"].decode(z_front, k_front)
        xr = svc.codecs["rear"].decode(z_rear, k_rear)
        obs = control_observation(xf[None], xr[None], np.array([GOAL]))
        a1, a2 = svc.policies.control(obs)
        ks = svc.policies.k(
            k_observation(xf[None], xr[None], np.array([gains[0]]), np.array([gains[1]]))
        )
        s = svc.settings.sim
        return (
            front_command(a1[0], s, slot),
            rear_command(a2[0], s, slot),
            (int(ks[0, 0]), int(ks[0, 1])),
        )

    return _expected


@pytest.fixture
def admin_auth() -> dict[str, str]:
    return {"Authorization": f"Bearer {ADMIN_TOKEN}"}


def report(ugv: Ugv, seed: int, outcome: str, reason: str, slots: int) -> int:
    ack = ugv.stub.ReportEpisode(
        edge_pb2.EpisodeReport(
            session_token=ugv.token,
            pair_id=ugv.pair_id,
            seed=seed,
            outcome=outcome,
            reason=reason,
            slots=slots,
            sim_time_s=slots * 0.1,
        )
    )
    return int(ack.episode_id)


@pytest.fixture
def report_episode() -> Callable[..., int]:
    """``report_episode(ugv, seed, outcome, reason, slots)`` -> episode id (real RPC)."""
    return report


@pytest.fixture
def make_settings(tmp_path: Path, models_dir: Path) -> Callable[..., Settings]:
    """``make_settings(**edge)``: settings of a test edge (tmp DB, free ports, stand-in models)."""
    return lambda **edge: edge_settings(tmp_path, models_dir, **edge)
