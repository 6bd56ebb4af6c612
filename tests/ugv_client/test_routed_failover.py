"""Two real `ugvedge edge` processes on one PostgreSQL store, the proxy routing pairs over both
(rendezvous hashing, health probes), and one of the edges killed mid-episode.

Pairs: two simulated pairs (real worlds, real UGV clients with the tiny LiDAR and stand-in
models), one hashed to each edge, and four replayed pairs (ugv_client/loadgen's trace source:
recorded latents, no physics), two per edge. The edge serving the first simulated pair is
SIGKILLed while both of its UGVs have a frame in flight: its UGVs fail safe, their next Join
lands on the live edge within the failover bound (docs/SCALING.md), the episode in flight is
reported there and stored once, later episodes go on, and the other edge's pairs never notice.
/v1/stats and /v1/episodes of the live edge (the shared store) count every reported episode
once.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from ugv_client.loadgen import LoadSpec, drive
from ugvedge.artifacts import ArtifactStore
from ugvedge.config import ROLES, Settings
from uplink_proxy.router import rendezvous
from uplink_proxy.server import start_proxy_server

ROOT = Path(__file__).resolve().parents[2]
TRACE = ROOT / "tests" / "data" / "latent_traces_small.npz"
ADMIN_TOKEN = "routed-failover-test-token-0123"
SEED = 300_001
INTERVAL_S, TIMEOUT_S, FAILURES = 0.5, 0.5, 2


def _edge_argv(
    s: Settings, name: str, ports: tuple[int, int], tmp_path: Path, db_url: str
) -> list[str]:
    """`ugvedge edge` with this stack's settings, its own (gRPC, admin) ports and admin-token
    file, on the shared store ``db_url``."""
    sets = {
        "paths.models_dir": s.paths.models_dir, "paths.db_path": tmp_path / f"{name}.sqlite3",
        "paths.db_url": db_url, "service.edge_port": ports[0], "service.admin_port": ports[1],
        "edge.admin_token": ADMIN_TOKEN,
        "sim.lidar_preset": s.sim.lidar_preset, "sim.max_slots": s.sim.max_slots,
        "edge.slot_deadline_s": s.edge.slot_deadline_s,
        "edge.store_flush_s": s.edge.store_flush_s,
        "edge.ugv_lost_abort_s": s.edge.ugv_lost_abort_s,
    }  # fmt: skip
    ready = tmp_path / f"edge-{name}.ready"
    args = [a for k, v in sets.items() for a in ("--set", f"{k}={v}")]
    return [str(Path(sys.executable).with_name("ugvedge")), *args, "edge", "--ready-file",
            str(ready)]  # fmt: skip


def _start_edges(
    s: Settings, ports: dict[str, tuple[int, int]], tmp_path: Path, db_url: str
) -> dict[str, subprocess.Popen]:
    """Both edge processes at once (each loads torch and its models), ready when both have
    written their ready files."""
    procs = {}
    for name in ("a", "b"):
        log = (tmp_path / f"edge-{name}.log").open("wb")
        procs[name] = subprocess.Popen(
            _edge_argv(s, name, ports[name], tmp_path, db_url), stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip
    deadline = time.monotonic() + 120
    for name, proc in procs.items():
        ready = tmp_path / f"edge-{name}.ready"
        while not ready.exists():
            if proc.poll() is not None or time.monotonic() > deadline:
                _end(*procs.values())
                raise RuntimeError((tmp_path / f"edge-{name}.log").read_text()[-3000:])
            time.sleep(0.1)
    return procs


def _end(*procs: subprocess.Popen) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)


def _rest(port: int, path: str) -> Any:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=10) as r:
        return json.loads(r.read())


async def _wait(pred: Any, timeout_s: float, what: str) -> float:
    t0 = time.monotonic()
    while not pred():
        assert time.monotonic() - t0 < timeout_s, what
        await asyncio.sleep(0.01)
    return time.monotonic() - t0


def _ids_on(targets: list[str], target: str, prefix: str, n: int) -> list[str]:
    """``n`` pair ids that rendezvous hashing over ``targets`` places on ``target``."""
    ids = (f"{prefix}-{i}" for i in range(1000))
    return [p for p in ids if rendezvous(p, targets) == target][:n]


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_killing_one_of_two_routed_edges_moves_its_pairs_and_counts_every_episode_once(
    tmp_path: Path, stand_in_models: Path, dist: Any, pg_url: str
) -> None:
    s = dist.stack_settings(
        tmp_path, stand_in_models, sim={"max_slots": 12},
        edge={"store_flush_s": 0.25},
        service={"proxy_health_interval_s": INTERVAL_S, "proxy_health_timeout_s": TIMEOUT_S,
                 "proxy_health_failures": FAILURES},
    )  # fmt: skip
    ports = {name: (dist.free_port(), dist.free_port()) for name in ("a", "b")}  # gRPC, admin
    targets = [f"127.0.0.1:{ports[name][0]}" for name in ("a", "b")]
    admin = {targets[0]: ports["a"][1], targets[1]: ports["b"][1]}
    # one simulated pair and two replayed pairs hashed to each edge
    (sim_a,) = _ids_on(targets, targets[0], "sim", 1)
    (sim_b,) = _ids_on(targets, targets[1], "sim", 1)
    replay_a, replay_b = (_ids_on(targets, x, "load", 2) for x in targets)
    # the failover bound: out of the healthy set, then at most one UGV backoff to the next Join
    detect_s = FAILURES * INTERVAL_S + TIMEOUT_S
    bound_s = detect_s + s.service.ugv_backoff_max_s
    edges = _start_edges(s, ports, tmp_path, pg_url)
    victim, live = targets

    async def scenario() -> dict[str, Any]:
        proxy = await start_proxy_server(s, serve_metrics=False, upstream_targets=targets)
        assert sorted(proxy.router.healthy_targets()) == sorted(targets)
        worlds, clients = {}, {}
        for i, pid in enumerate((sim_a, sim_b)):
            si = s.model_copy(deep=True)
            si.service.world_port = dist.free_port()
            worlds[pid] = await dist.start_world(si)
            clients[pid] = dist.start_clients(si, episodes=1000, seed_start=SEED + 1000 * i,
                                              pair_id=pid)  # fmt: skip
        moved, other = clients[sim_a], clients[sim_b]
        (world, rec) = worlds[sim_a]
        store = ArtifactStore(stand_in_models)
        codec_paths = {
            r: str(store.path(s.edge.codec_artifact.format(codec=s.codec.codec, role=r)))
            for r in ROLES
        }
        replaying = None
        try:
            await _wait(lambda: all(c.front.stats.episodes_reported >= 1 for c in clients.values()),
                        120, "the simulated pairs did not get going")  # fmt: skip
            spec = LoadSpec(
                target=f"127.0.0.1:{s.service.proxy_port}", pair_ids=replay_a + replay_b,
                rate_hz=5.0, duration_s=14.0, start_at=time.time() + 0.5, source="trace",
                trace_path=str(TRACE), codec_paths=codec_paths, dtype=s.codec.dtype,
                drain_s=1.0,
            )  # fmt: skip
            replaying = asyncio.create_task(drive(spec))
            await asyncio.sleep(2.5)
            assert all(proxy.router.placement(p) == victim for p in [sim_a, *replay_a])
            # kill while both UGVs of sim_a have a frame in flight, past the episode's slot 0
            front, rear = moved.front, moved.rear

            def in_flight() -> bool:
                snap = world.clock.snapshot()
                return (front.stats.awaiting_downlink and rear.stats.awaiting_downlink
                        and snap.slot >= 1 and not snap.done)  # fmt: skip

            await _wait(in_flight, 60, "sim_a never had both frames in flight mid-episode")
            snap = world.clock.snapshot()
            kill = {"episode": snap.episode, "seed": snap.seed, "slot": snap.slot}
            n_before = len(rec.commands)
            joins = {r: c.stats.joins for r, c in (("front", front), ("rear", rear))}
            slots = {r: c.stats.slots for r, c in (("front", front), ("rear", rear))}
            other_slots, reported = other.front.stats.slots, front.stats.episodes_reported
            os.killpg(edges["a"].pid, signal.SIGKILL)
            edges["a"].wait(10)
            t_kill = time.monotonic()
            t: dict[str, float] = {}  # seconds from the kill until ...
            for what, pred in (
                ("fail_safe", lambda: front.stats.failsafe_stops >= 1
                 and rear.stats.failsafe_stops >= 1),
                ("out_of_healthy_set", lambda: proxy.router.healthy_targets() == [live]),
                ("rejoined", lambda: front.stats.joins > joins["front"]
                 and rear.stats.joins > joins["rear"]),
                ("driving", lambda: front.stats.slots > slots["front"]
                 and rear.stats.slots > slots["rear"]),
            ):  # fmt: skip
                await _wait(pred, 30, f"not reached after the kill: {what}")
                t[what] = time.monotonic() - t_kill
            assert proxy.router.placement(sim_a) == live
            await _wait(lambda: front.stats.episodes_reported >= reported + 3, 120,
                        "no episodes after the failover")  # fmt: skip
            assert other.front.stats.slots > other_slots
            replay_result = await asyncio.wait_for(replaying, 60)
            replaying = None
            # each front ends its plan after the episode it is in, once that one is reported:
            # then what the fronts reported is everything the edges were told
            for c in clients.values():
                assert c.front.plan is not None
                c.front.plan.episodes = c.front.stats.episodes_reported + 1
            await asyncio.wait_for(asyncio.gather(*(c.tasks[0] for c in clients.values())), 120)
            for c in clients.values():
                await c.stop()
            await asyncio.sleep(3 * s.edge.store_flush_s)
            port = admin[live]
            episodes = await asyncio.to_thread(_rest, port, "/v1/episodes?limit=1000")
            stats = await asyncio.to_thread(_rest, port, "/v1/stats")
            per_pair = {
                p: await asyncio.to_thread(_rest, port, f"/v1/stats?pair={p}")
                for p in (sim_a, sim_b)
            }
            pairs = await asyncio.to_thread(_rest, port, "/v1/pairs")
            return {
                "t": t, "kill": kill, "commands": rec.commands[n_before:],
                "results": {p: c.front.stats.episode_results for p, c in clients.items()},
                "failsafe": {p: (c.front.stats.failsafe_stops, c.rear.stats.failsafe_stops)
                             for p, c in clients.items()},
                "episodes": episodes["episodes"], "stats": stats, "per_pair": per_pair,
                "pairs": {v["pair_id"]: v for v in pairs["pairs"]}, "replay": replay_result,
            }  # fmt: skip
        finally:
            if replaying is not None:
                replaying.cancel()
            for c in clients.values():
                await c.stop()
            await proxy.stop(0.2)
            for w, _ in worlds.values():
                await w.stop()

    try:
        out = asyncio.run(scenario())
    finally:
        _end(*edges.values())
    t, kill = out["t"], out["kill"]

    # the moved pair's UGVs failed safe (their fail-safe counters, below) and, when the world
    # went on with the kill's episode past the kill's slot, commanded zero velocity in it. An
    # answer the edge sent just before SIGKILL still lands, so the zero command may be for a
    # later slot than the one in flight; and with the stand-in policies an episode can end in
    # that very slot (the box drops within a few slots), leaving no later slot to command
    (inflight_ep,) = [
        e for e in out["episodes"] if e["pair_id"] == sim_a and e["seed"] == kill["seed"]
    ]
    if inflight_ep["slots"] > kill["slot"] + 1:
        for role in ROLES:
            zeros = [
                c
                for c in out["commands"]
                if c[:1] == (kill["episode"],) and c[1] >= kill["slot"] and c[2] == role
                and c[3] == c[4] == 0.0
            ]  # fmt: skip
            assert zeros, (role, kill, [c for c in out["commands"] if c[2] == role][:6])
    assert min(out["failsafe"][sim_a]) >= 1
    assert out["failsafe"][sim_b] == (0, 0)  # the live edge's pair never noticed
    # within the bound: out of the healthy set, the next Join on the live edge
    slack_s = 2.0  # a Join and a stream open on this shared, loaded 2-core machine
    assert t["out_of_healthy_set"] <= detect_s + slack_s, t
    assert t["rejoined"] <= bound_s + slack_s, t

    # every reported episode is stored once, on the shared store, read from the live edge
    reported = {p: [(r["episode_id"], r["seed"]) for r in rs] for p, rs in out["results"].items()}
    stored = {p: sorted((e["id"], e["seed"]) for e in out["episodes"] if e["pair_id"] == p)
              for p in (sim_a, sim_b)}  # fmt: skip
    for p in (sim_a, sim_b):
        assert sorted(reported[p]) == stored[p], p
        assert len({seed for _, seed in stored[p]}) == len(stored[p])  # no seed twice
        assert out["per_pair"][p]["episodes"] == len(reported[p])
        assert out["per_pair"][p]["aborted"] == 0
    assert out["stats"]["episodes"] == sum(len(v) for v in reported.values())
    # the episode in flight at the kill was reported (after the kill, so to the live edge) and
    # stored once; the live edge processed only its slots from the kill on (none, when the
    # world ended the episode in the slot the UGVs failed safe in)
    (inflight,) = [
        e for e in out["episodes"] if e["pair_id"] == sim_a and e["seed"] == kill["seed"]
    ]
    assert 0 <= inflight["edge_slots"] <= inflight["slots"] - kill["slot"], (inflight, kill)
    view = out["pairs"][sim_a]
    assert view["counts"]["frames"] > 0 and view["roles"]["front"]["joined"]

    # replayed pairs: the killed edge's lost their streams, the live edge's had no error
    errors = out["replay"].stream_errors
    assert errors and all(e.split("/")[0].split(":")[0] in replay_a for e in errors), errors
    assert {e.split("/")[0].split(":")[0] for e in errors} == set(replay_a)
    assert out["replay"].frames_answered > 0 and out["replay"].join_failures == 0
    print(
        f"edge killed mid-episode (slot {kill['slot']}): fail-safe after "
        f"{t['fail_safe'] * 1e3:.0f} ms, out of the proxy's healthy set after "
        f"{t['out_of_healthy_set'] * 1e3:.0f} ms (bound {detect_s:.1f} s), both UGVs joined the "
        f"live edge after {t['rejoined'] * 1e3:.0f} ms (bound {bound_s:.1f} s), driving after "
        f"{t['driving'] * 1e3:.0f} ms; episodes stored once: "
        f"{ {p: len(v) for p, v in stored.items()} }, in-flight episode: {inflight['slots']} "
        f"slots, {inflight['edge_slots']} on the live edge"
    )
