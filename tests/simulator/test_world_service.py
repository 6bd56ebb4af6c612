"""World gRPC service over a real loopback port with real stubs and the real WarehouseWorld."""

from __future__ import annotations

import asyncio
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from simulator.client import WorldClient
from simulator.service import SERVICE_NAME, RunningWorldServer, start_world_server
from ugvedge.config import Settings, load_settings
from ugvedge.v1 import common_pb2, world_pb2, world_pb2_grpc

world_mod = pytest.importorskip("simulator.world")

SEED = 200_123  # an evaluation seed
DEADLINE_S = 0.5


def _settings(**sim: Any) -> Settings:
    return load_settings(
        overrides={
            "sim": {"lidar_preset": "tiny", **sim},
            "service": {"world_slot_deadline_s": DEADLINE_S, "world_status_max_wait_s": 5.0},
        }
    )


class ServerThread:
    """A world server on its own event loop in a background thread (the tests are clients)."""

    def __init__(self, settings: Settings, factory: Callable[[], Any], **kw: Any) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.running: RunningWorldServer = self.call(
            start_world_server(settings, factory, host="127.0.0.1", port=0, **kw)
        )
        self.target = f"127.0.0.1:{self.running.port}"

    def call(self, coro: Any, timeout: float = 60.0) -> Any:
        fut: Future[Any] = asyncio.run_coroutine_threadsafe(coro, self.loop)
        return fut.result(timeout)

    def world_call(self, fn: Callable[[Any], Any]) -> Any:
        """Run ``fn(world)`` on the server's physics thread (PyBullet stays single-threaded)."""
        clock = self.running.clock
        return self.call(clock._run(lambda: fn(clock._world)))

    def stop(self) -> None:
        self.call(self.running.stop(0.2))
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)


@pytest.fixture(scope="module")
def server() -> Iterator[ServerThread]:
    s = _settings(max_slots=4)
    srv = ServerThread(s, lambda: world_mod.WarehouseWorld(s.sim, mode="direct"), shm_key=0)
    yield srv
    srv.stop()


@pytest.fixture()
def stub(server: ServerThread) -> Iterator[world_pb2_grpc.WorldStub]:
    with grpc.insecure_channel(server.target) as ch:
        yield world_pb2_grpc.WorldStub(ch)


def _drive(
    stub: world_pb2_grpc.WorldStub,
    role: int,
    slot: int,
    lin: float = 0.0,
    ang: float = 0.0,
    delay: float = 0.0,
) -> world_pb2.WorldStatus:
    return stub.Drive(
        world_pb2.DriveRequest(
            role=role,
            slot=slot,
            command=common_pb2.Command(linear_mps=lin, angular_radps=ang),
            apply_delay_s=delay,
        ),
        timeout=10,
    )


FRONT, REAR = common_pb2.ROLE_FRONT, common_pb2.ROLE_REAR


def _code(fn: Callable[[], Any]) -> grpc.StatusCode:
    with pytest.raises(grpc.RpcError) as exc:
        fn()
    err = exc.value
    assert err.details()  # a clear message comes with every refusal
    return err.code()


def test_health_serving(server: ServerThread) -> None:
    with grpc.insecure_channel(server.target) as ch:
        h = health_pb2_grpc.HealthStub(ch)
        for name in ("", SERVICE_NAME):
            reply = h.Check(health_pb2.HealthCheckRequest(service=name), timeout=5)
            assert reply.status == health_pb2.HealthCheckResponse.SERVING


def test_reset_scan_drive_status_round_trip(stub: world_pb2_grpc.WorldStub) -> None:
    st = stub.Reset(world_pb2.ResetRequest(seed=SEED), timeout=30)
    assert (st.seed, st.slot, st.sim_time_s, st.done, st.outcome) == (SEED, 0, 0.0, False, "")
    episode = st.episode
    assert episode >= 1
    scan = stub.Scan(world_pb2.ScanRequest(role=FRONT, slot=0), timeout=10)
    assert scan.slot == 0 and scan.num_points > 0 and len(scan.points) == 12 * scan.num_points
    pts = np.frombuffer(scan.points, dtype="<f4").reshape(-1, 3)
    assert np.all(np.isfinite(pts))
    r = np.linalg.norm(pts, axis=1)
    assert r.min() >= 0.3 - 1e-3 and r.max() <= 30.0 + 1e-3
    assert scan.HasField("goal") and scan.goal.distance_m > 0
    rear = stub.Scan(world_pb2.ScanRequest(role=REAR, slot=0), timeout=10)
    assert rear.num_points > 0 and not rear.HasField("goal")
    again = stub.Scan(world_pb2.ScanRequest(role=FRONT, slot=0), timeout=10)
    assert again.points == scan.points  # same slot, same scan
    st = _drive(stub, FRONT, 0, 0.5, 0.0, 0.05)
    assert st.slot == 0  # the rear has not answered yet
    st = _drive(stub, REAR, 0, 0.5, 0.0, 0.05)
    assert st.slot == 1 and st.sim_time_s == pytest.approx(0.1) and st.episode == episode
    st = stub.Status(world_pb2.StatusRequest(), timeout=5)
    assert st.slot == 1 and st.shm_key == 0
    moved = stub.Scan(world_pb2.ScanRequest(role=FRONT, slot=1), timeout=10)
    assert moved.slot == 1 and moved.sim_time_s == pytest.approx(0.1)


def test_slot_waits_for_both_roles_then_deadline(stub: world_pb2_grpc.WorldStub) -> None:
    stub.Reset(world_pb2.ResetRequest(seed=SEED), timeout=30)
    t0 = time.monotonic()
    assert _drive(stub, FRONT, 0, 0.5).slot == 0
    # Not before the deadline: a bounded wait for slot 1 comes back still at slot 0.
    st = stub.Status(world_pb2.StatusRequest(wait_for_slot=1, timeout_s=0.2), timeout=5)
    if time.monotonic() - t0 < DEADLINE_S - 0.05:
        assert st.slot == 0
    # After the deadline the slot closes without the rear; it keeps its previous command.
    st = stub.Status(world_pb2.StatusRequest(wait_for_slot=1, timeout_s=5.0), timeout=10)
    assert st.slot == 1
    assert time.monotonic() - t0 >= DEADLINE_S - 0.05
    # The rear's late Drive for slot 0 is now from the past.
    assert _code(lambda: _drive(stub, REAR, 0)) == grpc.StatusCode.FAILED_PRECONDITION


def test_bad_inputs_get_clear_statuses_and_server_keeps_serving(
    stub: world_pb2_grpc.WorldStub,
) -> None:
    stub.Reset(world_pb2.ResetRequest(seed=SEED), timeout=30)
    _drive(stub, FRONT, 0)
    _drive(stub, REAR, 0)  # slot 1 begins
    bad: list[tuple[Callable[[], Any], grpc.StatusCode]] = [
        (lambda: _drive(stub, common_pb2.ROLE_UNSPECIFIED, 1), grpc.StatusCode.INVALID_ARGUMENT),
        (lambda: _drive(stub, 7, 1), grpc.StatusCode.INVALID_ARGUMENT),
        (
            lambda: stub.Scan(world_pb2.ScanRequest(role=0, slot=1), timeout=5),
            grpc.StatusCode.INVALID_ARGUMENT,
        ),
        (lambda: _drive(stub, FRONT, 0), grpc.StatusCode.FAILED_PRECONDITION),  # from the past
        (
            lambda: stub.Scan(world_pb2.ScanRequest(role=FRONT, slot=0), timeout=5),
            grpc.StatusCode.FAILED_PRECONDITION,
        ),
        (lambda: _drive(stub, FRONT, 9), grpc.StatusCode.OUT_OF_RANGE),  # not begun
        (lambda: _drive(stub, FRONT, 1, math.nan), grpc.StatusCode.INVALID_ARGUMENT),
        (lambda: _drive(stub, FRONT, 1, 0.0, math.inf), grpc.StatusCode.INVALID_ARGUMENT),
        (lambda: _drive(stub, FRONT, 1, 0.0, 0.0, math.nan), grpc.StatusCode.INVALID_ARGUMENT),
        (lambda: _drive(stub, FRONT, 1, 0.0, 0.0, -0.1), grpc.StatusCode.INVALID_ARGUMENT),
        (lambda: _drive(stub, FRONT, 1, 50.0), grpc.StatusCode.INVALID_ARGUMENT),
        (
            lambda: stub.Drive(world_pb2.DriveRequest(role=FRONT, slot=1), timeout=5),
            grpc.StatusCode.INVALID_ARGUMENT,  # no command
        ),
        (
            lambda: stub.Status(
                world_pb2.StatusRequest(wait_for_slot=5, timeout_s=math.nan), timeout=5
            ),
            grpc.StatusCode.INVALID_ARGUMENT,
        ),
    ]
    for call, code in bad:
        assert _code(call) == code
        assert stub.Status(world_pb2.StatusRequest(), timeout=5).slot == 1  # still serving
    # Nothing bad was registered: the slot still needs both roles.
    _drive(stub, FRONT, 1)
    assert _drive(stub, REAR, 1).slot == 2


def test_drive_after_episode_end_is_refused(stub: world_pb2_grpc.WorldStub) -> None:
    st = stub.Reset(world_pb2.ResetRequest(seed=SEED), timeout=30)
    while not st.done:  # max_slots = 4 in this module: the episode times out (or ends sooner)
        _drive(stub, FRONT, st.slot)
        st = _drive(stub, REAR, st.slot)
    assert st.outcome in ("success", "failure") and st.reason
    st2 = stub.Status(world_pb2.StatusRequest(wait_for_slot=st.slot + 5, timeout_s=2), timeout=5)
    assert st2.done and st2.slot == st.slot  # a wait returns at once when the episode is over
    assert _code(lambda: _drive(stub, FRONT, st.slot)) == grpc.StatusCode.FAILED_PRECONDITION
    assert stub.Reset(world_pb2.ResetRequest(seed=SEED + 1), timeout=30).done is False


def test_client_wrapper_and_blocking_wait(server: ServerThread) -> None:
    async def scenario() -> None:
        async with WorldClient(server.target) as a, WorldClient(server.target) as b:
            await a.wait_ready(5)
            st = await a.reset(SEED)
            assert st.slot == 0 and not st.done
            front = await a.scan("front", 0)
            assert front.points.dtype == np.float32 and front.points.shape[1] == 3
            assert front.goal is not None
            waiter = asyncio.ensure_future(b.wait_for_slot(1, timeout_s=10))
            await asyncio.sleep(0.1)
            assert not waiter.done()  # blocked until slot 1 begins
            await a.drive("front", 0, 0.5, 0.0, 0.02)
            await a.drive("rear", 0, 0.5, 0.0, 0.02)
            st = await asyncio.wait_for(waiter, 10)
            assert st.slot == 1
            with pytest.raises(grpc.aio.AioRpcError) as exc:
                await a.drive("front", 0, 0.5, 0.0)
            assert exc.value.code() == grpc.StatusCode.FAILED_PRECONDITION
            with pytest.raises(ValueError):
                await a.drive("middle", 1, 0.0, 0.0)  # caught client-side before the wire

    asyncio.run(scenario())


def test_missing_role_keeps_its_last_command(server: ServerThread) -> None:
    """Slots closed by the deadline leave the silent rear on its last command: it keeps pushing
    at the front's pace (if it were stopped instead, the box would drop within two slots)."""

    def poses() -> np.ndarray:
        return server.world_call(
            lambda w: np.array([w.lidar_pose(r)[0][:2] for r in ("front", "rear")])
        )

    async def scenario() -> tuple[np.ndarray, np.ndarray, Any]:
        async with WorldClient(server.target) as c:
            await c.reset(SEED)
            await c.drive("front", 0, 0.3, 0.0)
            await c.drive("rear", 0, 0.3, 0.0)
            start = await asyncio.to_thread(poses)
            for slot in (1, 2):  # the rear stays silent; each slot closes at the deadline
                await c.drive("front", slot, 0.3, 0.0)
                await c.wait_for_slot(slot + 1, timeout_s=5)
            end = await asyncio.to_thread(poses)
            return start, end, await c.status()

    start, end, st = asyncio.run(scenario())
    front_moved, rear_moved = np.linalg.norm(end - start, axis=1)
    assert st.slot == 3 and not st.done  # box still clamped
    assert front_moved > 0.02
    assert rear_moved == pytest.approx(front_moved, rel=0.05)


def test_drive_for_an_older_slot_landing_late_is_dropped_and_counted(
    server: ServerThread, stub: world_pb2_grpc.WorldStub
) -> None:
    """The Drive path tags each command with its slot: slot 0's front command, 250 ms after its
    scan, would land after slot 1's (10 ms after slot 1's scan); the world discards it and the
    clock's status counts it."""
    pre = server.running.clock._sim.clamp_preload_mps
    stub.Reset(world_pb2.ResetRequest(seed=SEED), timeout=30)
    assert server.running.clock.snapshot().stale_commands == 0
    _drive(stub, FRONT, 0, 0.0, 1.0, 0.25)
    _drive(stub, REAR, 0, pre, 0.0, 0.0)
    _drive(stub, FRONT, 1, 0.0, -1.0, 0.01)
    _drive(stub, REAR, 1, pre, 0.0, 0.0)
    _drive(stub, FRONT, 2, 0.0, -1.0, 0.01)
    st = _drive(stub, REAR, 2, pre, 0.0, 0.0)
    assert st.slot == 3
    assert server.world_call(lambda w: w.state().front.command) == (0.0, -1.0)
    assert server.running.clock.snapshot().stale_commands == 1
    assert st.stale_commands == 1  # WorldStatus reports it to clients
    reset = stub.Reset(world_pb2.ResetRequest(seed=SEED), timeout=30)  # counted per episode
    assert server.running.clock.snapshot().stale_commands == 0 == reset.stale_commands


def test_realtime_clock_never_runs_early() -> None:
    s = _settings(max_slots=50)
    srv = ServerThread(
        s, lambda: world_mod.WarehouseWorld(s.sim, mode="direct"), shm_key=0, realtime=True
    )
    try:
        with grpc.insecure_channel(srv.target) as ch:
            stub = world_pb2_grpc.WorldStub(ch)
            stub.Reset(world_pb2.ResetRequest(seed=SEED), timeout=30)
            t0 = time.monotonic()
            st = stub.Status(world_pb2.StatusRequest(wait_for_slot=3, timeout_s=5), timeout=10)
            elapsed = time.monotonic() - t0
            assert st.slot >= 3  # advanced with no Drive at all
            assert elapsed >= 3 * s.sim.slot_s - 0.02  # paced by the wall clock, not faster
    finally:
        srv.stop()


_SHM_WORKER = """
import json, sys
import numpy as np
from simulator.shm_lidar import SharedMemoryLidar
from ugvedge.config import load_settings
key, role, out = int(sys.argv[1]), sys.argv[2], sys.argv[3]
sim = load_settings(overrides={"sim": {"lidar_preset": "tiny"}}).sim
with SharedMemoryLidar(key, role, sim) as lidar:
    np.save(out, lidar.scan())
"""


@pytest.mark.slow
def test_grpc_scan_equals_shared_memory_lidar_in_another_process(tmp_path: Path) -> None:
    key = 40_000 + os.getpid() % 20_000
    s = _settings()
    srv = ServerThread(
        s,
        lambda: world_mod.WarehouseWorld(s.sim, mode="shared_memory_server", shm_key=key),
        shm_key=key,
    )
    root = Path(__file__).resolve().parents[2]
    try:
        with grpc.insecure_channel(srv.target) as ch:
            stub = world_pb2_grpc.WorldStub(ch)
            st = stub.Reset(world_pb2.ResetRequest(seed=SEED), timeout=30)
            assert st.shm_key == key
            _drive(stub, FRONT, 0, 0.4, 0.1)
            _drive(stub, REAR, 0, 0.4, 0.1)  # compare at slot 1, after some motion
            for role, enum in (("front", FRONT), ("rear", REAR)):
                reply = stub.Scan(world_pb2.ScanRequest(role=enum, slot=1), timeout=10)
                grpc_pts = np.frombuffer(reply.points, dtype="<f4").reshape(-1, 3)
                out = tmp_path / f"{role}.npy"
                proc = subprocess.run(
                    [sys.executable, "-c", _SHM_WORKER, str(key), role, str(out)],
                    cwd=root,
                    capture_output=True,
                    text=True,
                    timeout=60,
                )
                assert proc.returncode == 0, proc.stderr[-2000:]
                shm_pts = np.load(out)
                assert len(grpc_pts) > 50
                np.testing.assert_array_equal(shm_pts, grpc_pts)  # bit-identical
    finally:
        srv.stop()


def test_reset_wakes_a_waiting_client(server: ServerThread) -> None:
    async def scenario() -> None:
        async with WorldClient(server.target) as a, WorldClient(server.target) as b:
            first = await a.reset(SEED)
            waiter = asyncio.ensure_future(b.status(wait_for_slot=3, timeout_s=10))
            await asyncio.sleep(0.1)
            assert not waiter.done()
            await a.reset(SEED + 7)
            st = await asyncio.wait_for(waiter, 5)  # returns at once with the new episode
            assert st.episode == first.episode + 1 and st.seed == SEED + 7 and st.slot == 0

    asyncio.run(scenario())


def test_a_wait_naming_its_episode_ends_at_a_reset_it_had_not_seen(server: ServerThread) -> None:
    """A reset that lands between a client's look and its wait: naming the episode it saw makes
    the wait return the new episode's slot 0 at once; unnamed, the wait counts the slot in the new
    episode: it lasts until that slot begins (here nobody drives: the whole timeout)."""

    async def scenario() -> None:
        async with WorldClient(server.target) as a, WorldClient(server.target) as b:
            seen = await b.status()
            await a.reset(SEED)
            t0 = time.monotonic()
            st = await b.status(wait_for_slot=seen.slot + 1, timeout_s=3, episode=seen.episode)
            assert time.monotonic() - t0 < DEADLINE_S / 2
            assert (st.episode, st.slot) == (seen.episode + 1, 0)

            seen = await b.status()
            await a.reset(SEED)
            t0 = time.monotonic()
            st = await b.status(wait_for_slot=seen.slot + 1, timeout_s=1.0)
            assert time.monotonic() - t0 >= 0.9
            assert (st.episode, st.slot) == (seen.episode + 1, 0)

    asyncio.run(scenario())
