"""The distributed pair against the in-process pair, and the UGVs' fail-safe when the edge dies.

Stand-in models (untrained policies, synthetic codecs, seeded untrained encoders) on both sides:
these tests check that two implementations of one pipeline agree and that the link failure path
works, not what the policies do.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from edge_service.background import EdgeInThread
from edge_service.loading import load_models
from edge_service.strategies import parse_strategy
from ugvedge.config import ROLES
from uplink_proxy.server import start_proxy_server

SEED = 200_003


async def _run_distributed(dist, s, seed: int, episodes: int = 1):
    world, rec = await dist.start_world(s)
    proxy = await start_proxy_server(s, serve_metrics=False)
    codecs, policies = load_models(s)
    edge = EdgeInThread(s, codecs=codecs, policies=policies).start()
    clients = dist.start_clients(s, episodes=episodes, seed_start=seed)
    try:
        await asyncio.wait_for(clients.tasks[0], 120)  # the front ends after its episodes
    finally:
        await clients.stop()
        await proxy.stop(0.2)
        edge.stop()
        await world.stop()
    return clients, rec


def _shipped_models() -> Path | None:
    """models/ when it holds every trained artifact a run needs, else None."""
    from ugvedge.config import load_settings
    from ugvedge_cli.stack import missing_artifacts

    s = load_settings()
    return None if missing_artifacts(s) else Path(s.paths.models_dir).resolve()


@pytest.mark.slow
@pytest.mark.parametrize("models", ["stand-in", "shipped"])
def test_distributed_run_equals_in_process_pair(
    tmp_path: Path, stand_in_models: Path, dist, models: str
):
    """Same seed -> same outcome, slot count, k and every command the world receives."""
    from training.pair_loop import InProcessPair, episode_channel

    models_dir = stand_in_models if models == "stand-in" else _shipped_models()
    if models_dir is None:
        pytest.skip("no trained artifacts shipped in models/ yet")
    s = dist.stack_settings(tmp_path, models_dir)
    # the in-process pair keys the channel by the layout seed; the proxy is given that seed
    s_dist = s.model_copy(update={"channel": episode_channel(s.channel, SEED)})
    clients, rec = asyncio.run(_run_distributed(dist, s_dist, SEED))
    result = clients.front.stats.episode_results[0]
    dist_cmds = [(slot, role, v, w) for ep, slot, role, v, w in rec.commands if ep == 1]

    stacks = dist.onboard_stacks(s)
    codecs, policies = load_models(s)
    pair = InProcessPair(
        s,
        {r: stacks[r].encoder for r in ROLES},
        {r: stacks[r].codec for r in ROLES},
        lidar_preset="tiny",
    )
    local_cmds = []
    original = pair.world.set_command

    def recording(role, linear, angular, apply_at):
        local_cmds.append((pair.world.slot, role, float(linear), float(angular)))
        original(role, linear, angular, apply_at)

    pair.world.set_command = recording  # type: ignore[method-assign]
    strategy = parse_strategy(s.edge.default_strategy, k_min=s.codec.k_min, k_max=s.codec.k_max)
    try:
        st = pair.run_episode(SEED, controller="policies", policies=policies, strategy=strategy)
    finally:
        pair.close()

    assert result["outcome"] == ("success" if st.success else "failure")
    assert result["reason"] == st.reason
    assert result["slots"] == st.slots > 0
    assert len(dist_cmds) == len(local_cmds) == 2 * st.slots
    for a, b in zip(sorted(dist_cmds), sorted(local_cmds), strict=True):
        assert a[:2] == b[:2]
        assert a[2:] == pytest.approx(b[2:], abs=1e-6), (a, b)


def _start_edge_process(s, tmp_path: Path, tag: str) -> subprocess.Popen:
    exe = Path(sys.executable).with_name("ugvedge")
    ready = tmp_path / f"edge-{tag}.ready"
    ready.unlink(missing_ok=True)
    sv = s.service
    cmd = [
        str(exe),
        "--set", f"paths.models_dir={s.paths.models_dir}",
        "--set", f"paths.db_path={s.paths.db_path}",
        "--set", f"service.edge_port={sv.edge_port}",
        "--set", f"service.admin_port={sv.admin_port}",
        "edge", "--ready-file", str(ready),
    ]  # fmt: skip
    log = (tmp_path / f"edge-{tag}.log").open("wb")
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 90
    while not ready.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError((tmp_path / f"edge-{tag}.log").read_text()[-2000:])
        time.sleep(0.1)
    assert json.loads(ready.read_text())["grpc_port"] == sv.edge_port
    return proc


@pytest.mark.slow
def test_killing_the_edge_stops_both_ugvs_and_they_rejoin(tmp_path, stand_in_models, dist):
    """SIGKILL the edge mid-episode: both UGVs command zero velocity within 2 slots, drive
    nothing else while it is gone, and rejoin and drive again once it is back."""
    s = dist.stack_settings(tmp_path, stand_in_models)
    edge = _start_edge_process(s, tmp_path, "a")

    async def scenario():
        world, rec = await dist.start_world(s)
        proxy = await start_proxy_server(s, serve_metrics=False)
        clients = dist.start_clients(s, episodes=1000, seed_start=SEED)
        edge2 = None
        try:
            # kill while both UGVs have a frame in flight (mid-slot, mid-episode)
            for _ in range(20_000):
                snap = world.clock.snapshot()
                if (
                    clients.front.stats.slots >= 3
                    and clients.front.stats.awaiting_downlink
                    and clients.rear.stats.awaiting_downlink
                    and snap.slot == 0  # an episode's first slot: it has a next one
                    and not snap.done
                ):
                    break
                await asyncio.sleep(0.001)
            else:
                raise AssertionError("the pair never got going")
            kill_ep, kill_slot = rec.episode, world.clock.snapshot().slot
            n_before = len(rec.commands)
            os.killpg(edge.pid, signal.SIGKILL)
            edge.wait(10)
            t_kill = time.monotonic()
            while min(c.stats.failsafe_stops for c in (clients.front, clients.rear)) < 1:
                assert time.monotonic() - t_kill < 10, "no fail-safe within 10 s"
                await asyncio.sleep(0.02)
            await asyncio.sleep(1.0)  # the UGVs are retrying Join now
            during = rec.commands[n_before:]
            for role in ROLES:
                mine = [c for c in during if c[2] == role]
                late = [c for c in mine if c[0] != kill_ep or c[1] > kill_slot + 1]
                # nothing but zero velocity after the slot in flight at the kill
                assert all(c[3] == 0.0 and c[4] == 0.0 for c in late), late
                zero = [c for c in mine if c[3] == 0.0 and c[4] == 0.0]
                # the downlink of the slot in flight may have beaten the kill: then the next
                assert zero and zero[0][0] == kill_ep, (kill_slot, mine)
                assert zero[0][1] <= kill_slot + 1, (kill_slot, mine)
            # the edge comes back on the same ports: both UGVs rejoin and drive again
            edge2 = await asyncio.to_thread(_start_edge_process, s, tmp_path, "b")
            joins = {c: c.stats.joins for c in (clients.front, clients.rear)}
            slots = clients.front.stats.slots
            t_back = time.monotonic()
            while clients.front.stats.slots < slots + 3 or clients.rear.stats.slots < 3:
                assert time.monotonic() - t_back < 30, "UGVs did not resume after the edge"
                await asyncio.sleep(0.05)
            for c, j in joins.items():
                assert c.stats.joins == j + 1 and c.stats.reconnects >= 1
            return clients
        finally:
            await clients.stop()
            await proxy.stop(0.2)
            await world.stop()
            for p in (edge, edge2):
                if p is not None and p.poll() is None:
                    os.killpg(p.pid, signal.SIGTERM)
                    p.wait(15)

    clients = asyncio.run(scenario())
    assert clients.front.stats.failsafe_stops >= 1 and clients.rear.stats.failsafe_stops >= 1
