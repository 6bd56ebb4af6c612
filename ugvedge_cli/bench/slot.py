"""`ugvedge bench slot`: the whole control slot, stage by stage, in-process and distributed.

In-process (``--mode inprocess``): ``InProcessPair.run_episode``, the evaluation loop itself,
with the shipped artifacts, policies from ``training.evaluate.load_policy_set`` and the k
strategy from ``edge_service.strategies.strategy_from_settings``. The stages are timed by the
timing points in the pipeline's own code (``ugvedge.stage_clock``: physics, each scan,
preprocessing, each network forward, codec, frame, channel, edge inference), so what is timed
is what evaluation runs, in its order; ``other`` is the slot's wall time no stage claims (the
evaluation's bookkeeping, the reward, Python between the calls).

Distributed (``--mode distributed``): one pair of real services on loopback, as ``ugvedge up``
runs them: ``ugvedge edge``, ``ugvedge proxy`` and two ``ugvedge ugv`` processes (scans over
World.Scan), and the world served from this process by ``simulator.service.start_world_server``
(what ``ugvedge world --no-shm`` runs; ``--realtime`` paces it at wall clock) over a world that
times its own ray casts and physics, as the distributed tests serve theirs. The UGVs write one
line per slot (``ugvedge ugv --slot-timings``: their stage times and CLOCK_MONOTONIC stamps);
the edge's in-edge slot latency comes from its /v1/latency ring, its inference time and the
proxy's measured hold from their /metrics.

Episodes: consecutive seeds from ``--seed-start``, each capped at ``ceil((slots + warmup) /
seeds) + 1`` slots (``sim.max_slots``: the world's own episode limit), so ``--seeds`` layouts
are sampled; slot 0 of every episode (the reset) and the first ``--warmup`` slots are not
measured.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import platform
import socket
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from ugvedge.config import ROLES, Settings
from ugvedge.stats import bucket_quantile, quantile
from ugvedge_cli.bench import app
from ugvedge_cli.bench.encode import _cpu_model
from ugvedge_cli.common import fail, settings_from, write_json

MODES = ("inprocess", "distributed")
CONTROLLERS = ("policies", "expert")

# What each stage name measures, and where (the JSON carries this table).
STAGE_INFO: dict[str, str] = {
    "physics": "WarehouseWorld.step_slot: one slot of physics (24 steps at 240 Hz)",
    "scan.{r}": "WarehouseWorld.scan: the {r} UGV's LiDAR rays, in the world",
    "preprocess.{r}": "OnboardEncoder.preprocess: crop, voxel grid, order, cap ({r})",
    "encode.{r}": "the {r} PointNet++ network forward (OnboardEncoder.encode_clouds)",
    "codec.{r}": "LSA encode on board, plus (in-process) the edge's frame decode ({r})",
    "frame.{r}": "build_uplink_frame, plus (in-process) frame_bits ({r})",
    "channel": "in-process: both frames' gain g(t), T_up and loss draw (ShannonChannel)",
    "edge_inference": "in-process: edge_service.inference.infer_batch on the slot's SlotJob",
    "other": "in-process: the slot's wall time outside every stage (loop bookkeeping, r3)",
    "grpc.status.{r}": "slot begins in the world -> the {r} UGV asks for its scan "
    "(World.Status long-poll wake-up and client loop)",
    "grpc.scan.{r}": "World.Scan round trip minus the world's ray cast ({r}: the points "
    "serialized, sent, parsed)",
    "uplink_hold.{r}": "T_up the proxy held the {r} frame (the stamped T_up the downlink "
    "echoes; the proxy's measured hold is under 'proxy')",
    "pair_wait.{r}": "the {r} frame waits at the edge for its partner's (from the UGVs' "
    "stamps: the later frame's send + T_up minus this one's)",
    "edge_round_trip.{r}": "frame handed to the link -> its downlink, minus T_up and the pair "
    "wait ({r}): the gRPC hops UGV->proxy->edge and edge->proxy->UGV plus the edge's "
    "processing (edge.slot)",
    "edge.slot": "inside the edge: both frames of the slot in -> both downlinks written "
    "(/v1/latency; no per-slot value, percentiles over the window)",
    "edge.inference": "inside the edge: one batch through pi1, pi2, pi3 (/metrics histogram: "
    "mean exact, p50/p99 interpolated in its buckets)",
    "grpc.drive.{r}": "World.Drive round trip of the {r} UGV, minus the physics it waited for "
    "(lock-step: the Drive that closes the slot runs its physics)",
}


def _info(stage: str) -> str:
    base, _, role = stage.rpartition(".")
    if role in ROLES:
        return STAGE_INFO.get(f"{base}.{{r}}", "").format(r=role)
    return STAGE_INFO.get(stage, "")


# -- statistics ------------------------------------------------------------------------------------
def _ms(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else round(1e3 * float(x), 3)


def stage_table(
    rows: Sequence[dict[str, float]], slot_s: Sequence[float], order: Sequence[str]
) -> dict[str, dict[str, Any]]:
    """Per stage: p50/p99/mean in ms over the slots that ran it (``slots``), and its share.

    Share = the stage's mean cost per slot (0 in a slot that did not run it) over the mean
    slot wall time: means add up, percentiles do not. ``slot_s`` may hold fewer values than
    ``rows`` (a real-time slot a UGV skipped has no wall time)."""
    mean_slot = float(np.mean(slot_s)) if len(slot_s) else 0.0
    names = [n for n in order if any(n in r for r in rows)]
    names += sorted({n for r in rows for n in r} - set(names))
    out: dict[str, dict[str, Any]] = {}
    for name in names:
        v = np.asarray([r[name] for r in rows if name in r], dtype=np.float64)
        out[name] = {
            "p50_ms": _ms(quantile(v, 0.50)),
            "p99_ms": _ms(quantile(v, 0.99)),
            "mean_ms": _ms(float(v.mean())),
            "share": round(float(v.sum()) / len(rows) / mean_slot, 4) if mean_slot > 0 else None,
            "slots": int(v.size),
            "what": _info(name),
        }
    return out


def _stage_order() -> list[str]:
    """Stages in the order a slot runs them (the JSON's and the chart's order)."""
    out: list[str] = []
    for r in ROLES:
        out += [f"grpc.status.{r}", f"scan.{r}", f"grpc.scan.{r}"]
    for r in ROLES:
        out += [f"preprocess.{r}", f"encode.{r}", f"codec.{r}", f"frame.{r}"]
    out += ["channel"]
    for r in ROLES:
        out += [f"uplink_hold.{r}", f"pair_wait.{r}", f"edge_round_trip.{r}"]
    out += ["edge.slot", "edge.inference", "edge_inference"]
    out += [f"grpc.drive.{r}" for r in ROLES]
    return [*out, "physics", "other"]


def _machine(load_start: tuple[float, float, float]) -> dict[str, Any]:
    import torch

    return {
        "cpu_count": os.cpu_count(),
        "cpu": _cpu_model(),
        "loadavg_start": [round(x, 2) for x in load_start],
        "loadavg_end": [round(x, 2) for x in os.getloadavg()],
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
    }


def _settings_block(s: Settings, **extra: Any) -> dict[str, Any]:
    return {
        "lidar_preset": s.sim.lidar_preset,
        "rays": s.sim.preset().rays,
        "lidar_backend": getattr(s.sim, "lidar_backend", "pybullet"),
        "lidar_threads": s.sim.lidar_threads,
        "encoder_torch_threads": s.encoder.torch_threads,
        "slot_s": s.sim.slot_s,
        "episode_cap_slots": s.sim.max_slots,
        **extra,
    }


def _summary(
    *,
    mode: str,
    s: Settings,
    rows: list[dict[str, float]],
    slot_s: list[float],
    warmup: int,
    seeds: list[int],
    realtime_miss: float | None,
    settings_extra: dict[str, Any],
    load_start: tuple[float, float, float],
) -> dict[str, Any]:
    slot = np.asarray(slot_s, dtype=np.float64)
    return {
        "mode": mode,
        "lidar_preset": s.sim.lidar_preset,
        "slots": len(rows),
        "warmup_slots": warmup,
        "seeds": seeds,
        "slot_ms_p50": _ms(quantile(slot, 0.50)) if slot.size else None,
        "slot_ms_p99": _ms(quantile(slot, 0.99)) if slot.size else None,
        "slot_ms_mean": _ms(float(slot.mean())) if slot.size else None,
        "over_slot_fraction": round(float((slot > s.sim.slot_s).mean()), 4) if slot.size else None,
        "realtime_miss_fraction": realtime_miss,
        "stages": stage_table(rows, slot_s, _stage_order()),
        "share_basis": "mean stage time / mean slot time",
        "settings": _settings_block(s, **settings_extra),
        "machine": _machine(load_start),
    }


# -- in-process ------------------------------------------------------------------------------------
def _run_inprocess(
    s: Settings,
    *,
    slots: int,
    warmup: int,
    seed_start: int,
    controller: str,
    strategy_spec: str,
    models_dir: Path | None,
) -> tuple[list[dict[str, float]], list[float], list[int], dict[str, Any]]:
    """Episodes of ``InProcessPair.run_episode`` until ``warmup + slots`` slots (slot 0 of
    each excluded) were timed; per measured slot its stage seconds and wall time, the seeds
    measured, and what to report with them."""
    import torch
    from tqdm import tqdm

    from edge_service.strategies import strategy_from_settings
    from training.evaluate import load_policy_set
    from training.pair_loop import InProcessPair
    from ugvedge.stage_clock import SlotTimes, StageClock

    threads_before = torch.get_num_threads()
    torch.set_num_threads(s.encoder.torch_threads)  # as evaluation workers run (one thread)
    strategy = strategy_from_settings(strategy_spec, s)
    policies = None
    if controller == "policies" or strategy.needs_pi3:
        policies = load_policy_set(
            s, str(models_dir) if models_dir else None, None, strategy.needs_pi3
        )
    pair = InProcessPair.from_artifacts(s, models_dir=models_dir)
    need = warmup + slots
    timed: list[SlotTimes] = []
    bar = tqdm(
        total=need, desc="bench slot (in-process)", unit="slot", file=sys.stderr, disable=None
    )

    def on_slot(rec: SlotTimes) -> None:
        if rec.meta.get("slot", 0) >= 1 and len(timed) < need:  # slot 0 holds the reset
            timed.append(rec)
            bar.update(1)

    clock = pair.stage_clock = StageClock(on_slot=on_slot)
    outcomes: list[dict[str, Any]] = []
    try:
        seed = seed_start
        while len(timed) < need:
            clock.restart()  # the reset and the episode's setup belong to no slot
            ep = pair.run_episode(seed, controller=controller, policies=policies, strategy=strategy)
            outcomes.append({"seed": seed, "slots": ep.slots, "reason": ep.reason})
            seed += 1
        torch_threads = torch.get_num_threads()
    finally:
        bar.close()
        pair.close()
        torch.set_num_threads(threads_before)
    measured = timed[warmup:]
    rows = []
    for rec in measured:
        row = dict(rec.stages)
        row["other"] = max(0.0, rec.wall_s - sum(rec.stages.values()))
        rows.append(row)
    extra = {
        "torch_threads": torch_threads,
        "controller": controller,
        "strategy": strategy_spec,
        "episodes": outcomes,
    }
    seeds = sorted({int(r.meta["seed"]) for r in measured})
    return rows, [r.wall_s for r in measured], seeds, extra


# -- distributed: the world, timed from inside -----------------------------------------------------
@dataclass
class WorldSlot:
    """One slot of the served world: when it began, its ray casts, which roles' commands it
    applied, its physics (``time.perf_counter`` stamps, CLOCK_MONOTONIC on Linux)."""

    episode: int
    seed: int
    slot: int
    begin: float
    scan_s: dict[str, float] = field(default_factory=dict)
    commands: set[str] = field(default_factory=set)
    physics: tuple[float, float] | None = None


class TimedWorldFactory:
    """Builds the ``WarehouseWorld`` the world service serves, one that records a
    ``WorldSlot`` per slot (the physics thread writes, the benchmark reads ``closed``)."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.slots: list[WorldSlot] = []
        self.episode = 0

    def closed(self) -> list[WorldSlot]:
        """Slots with physics done, slot 0 of each episode (the reset's) left out."""
        return [w for w in list(self.slots) if w.physics is not None and w.slot >= 1]

    def window(self, warmup: int) -> tuple[int, list[WorldSlot]]:
        """(slots of warm-up seen so far, up to ``warmup``; the closed slots after it).

        Warm-up ends after ``warmup`` slots that applied both UGVs' commands: slots counted
        in wall time would, at --realtime, be spent while a UGV process still loads its
        first network forward (half a second) and leave nothing warm to measure."""
        closed = self.closed()
        done = 0
        for i, w in enumerate(closed):
            if done >= warmup:
                return done, closed[i:]
            if w.commands == set(ROLES):
                done += 1
        return done, []

    def __call__(self) -> Any:
        from simulator.quiet import quiet_stdout
        from simulator.world import WarehouseWorld

        rec = self

        class _TimedWorld(WarehouseWorld):
            def reset(self, seed: int) -> None:
                super().reset(seed)
                rec.episode += 1
                rec.slots.append(WorldSlot(rec.episode, int(seed), self.slot, time.perf_counter()))

            def scan(self, role: str) -> np.ndarray:
                t0 = time.perf_counter()
                points = super().scan(role)
                if rec.slots:
                    rec.slots[-1].scan_s[role] = time.perf_counter() - t0
                return points

            def set_command(self, role, linear, angular, apply_at_sim_time, *, slot=None):  # type: ignore[no-untyped-def]
                if rec.slots and slot == rec.slots[-1].slot:
                    rec.slots[-1].commands.add(role)
                return super().set_command(role, linear, angular, apply_at_sim_time, slot=slot)

            def step_slot(self) -> None:
                t0 = time.perf_counter()
                super().step_slot()
                t1 = time.perf_counter()
                cur = rec.slots[-1]
                cur.physics = (t0, t1)
                rec.slots.append(WorldSlot(cur.episode, cur.seed, self.slot, t1))

        with quiet_stdout():
            return _TimedWorld(self.settings.sim, mode="direct")


def _free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for sk in socks:
            sk.bind(("127.0.0.1", 0))
        return [sk.getsockname()[1] for sk in socks]
    finally:
        for sk in socks:
            sk.close()


def _http_text(url: str, timeout_s: float = 10.0) -> str:
    import urllib.request

    with urllib.request.urlopen(url, timeout=timeout_s) as resp:  # noqa: S310 - loopback URL
        return str(resp.read().decode())


def _histograms(text: str, names: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Prometheus text -> {histogram: {"buckets": [(le, cumulative)], "sum", "count"}}."""
    from prometheus_client.parser import text_string_to_metric_families

    out: dict[str, dict[str, Any]] = {n: {"buckets": [], "sum": 0.0, "count": 0.0} for n in names}
    for fam in text_string_to_metric_families(text):
        if fam.name not in out:
            continue
        h = out[fam.name]
        for smp in fam.samples:
            if smp.name.endswith("_bucket"):
                h["buckets"].append((float(smp.labels["le"]), float(smp.value)))
            elif smp.name.endswith("_sum"):
                h["sum"] += float(smp.value)
            elif smp.name.endswith("_count"):
                h["count"] += float(smp.value)
    return out


def _hist_window(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """Histogram ``b`` minus an earlier reading ``a`` of the same series (the measured window)."""
    before = dict(a["buckets"])
    return {
        "buckets": [(le, c - before.get(le, 0.0)) for le, c in b["buckets"]],
        "sum": b["sum"] - a["sum"],
        "count": b["count"] - a["count"],
    }


def _counters(s: Settings, after_seq: int = 0) -> dict[str, Any]:
    """Readings of the edge's latency ring (slots after ``after_seq``) and histograms, and the
    proxy's histograms, at one moment."""
    admin = f"http://127.0.0.1:{s.service.admin_port}"
    latency = json.loads(_http_text(f"{admin}/v1/latency?after_seq={int(after_seq)}"))
    edge = _histograms(_http_text(f"{admin}/metrics"), ["ugvedge_edge_inference_seconds"])
    proxy = _histograms(
        _http_text(f"http://127.0.0.1:{s.service.proxy_metrics_port}/metrics"),
        ["ugvedge_proxy_hold_seconds", "ugvedge_proxy_hold_error_seconds"],
    )
    return {"latency": latency, "hists": {**edge, **proxy}}


@dataclass
class DistributedRun:
    """What a distributed run recorded: the world's slots, the UGVs' slot lines keyed by
    (episode, slot, role), the edge's latency ring over the measured window, and the edge's
    and proxy's histograms over the same window."""

    world: list[WorldSlot]  # the measured slots, in order
    ugv: dict[tuple[int, int, str], dict[str, Any]]
    edge_latency: dict[str, Any]
    hists: dict[str, dict[str, Any]]


async def _distributed_async(
    s: Settings,
    *,
    slots: int,
    warmup: int,
    seed_start: int,
    strategy: str | None,
    realtime: bool,
    globals_: list[str],
    untrained_encoder: bool,
    run_dir: Path,
    timeout_s: float,
) -> DistributedRun:
    """Serve the timed world here, start edge, proxy and the two UGVs as child processes,
    run until ``warmup + slots`` slots closed, stop everything, collect the records."""
    from tqdm import tqdm

    from simulator.service import start_world_server
    from ugvedge_cli.health_cmd import check
    from ugvedge_cli.supervisor import Supervisor
    from ugvedge_cli.up import ugvedge_argv

    prog = ugvedge_argv()
    if logging.getLogger().getEffectiveLevel() >= logging.INFO:
        # the world served here logs every reset at INFO: keep the progress bar readable
        logging.getLogger("simulator").setLevel(logging.WARNING)
    factory = TimedWorldFactory(s)
    running = await start_world_server(
        s, factory, host="127.0.0.1", port=s.service.world_port, realtime=realtime
    )
    sup = Supervisor(run_dir / "logs")
    ugvs = [f"ugv-{r}" for r in ROLES]
    deadline = time.monotonic() + timeout_s
    try:
        edge_argv = ["edge", *(["--strategy", strategy] if strategy else [])]
        sup.start("edge", [*prog, *globals_, *edge_argv])
        sup.start("proxy", [*prog, *globals_, "proxy"])
        pending = {"edge", "proxy"}
        while pending:
            _child_failed(sup)
            for name in sorted(pending):
                ok, _ = await asyncio.to_thread(check, name, s, timeout_s=1.0)
                if ok:
                    pending.discard(name)
            if time.monotonic() > deadline:
                fail(f"{sorted(pending)} not healthy within --timeout; logs in {run_dir}/logs")
            if pending:
                await asyncio.sleep(0.2)
        world = f"127.0.0.1:{running.port}"
        for role, name in zip(ROLES, ugvs, strict=True):
            argv = [
                "ugv",
                "--role",
                role,
                "--world",
                world,
                "--scan",
                "grpc",
                "--slot-timings",
                str(run_dir / f"{name}.jsonl"),
            ]
            if role == "front":
                argv += ["--episodes", "0", "--seed-start", str(seed_start)]
            if untrained_encoder:
                argv.append("--allow-untrained-encoder")
            sup.start(name, [*prog, *globals_, *argv])
        need = warmup + slots
        bar = tqdm(
            total=need, desc="bench slot (distributed)", unit="slot", file=sys.stderr, disable=None
        )
        first: dict[str, Any] | None = None
        try:
            while True:
                warm, measured = factory.window(warmup)
                n = min(warm + len(measured), need)
                bar.update(n - bar.n)
                if first is None and warm >= warmup:  # the measured window starts here
                    first = await asyncio.to_thread(_counters, s)
                if len(measured) >= slots:
                    break
                _child_failed(sup)
                if time.monotonic() > deadline:
                    fail(
                        f"{warm}/{warmup} warm-up and {len(measured)}/{slots} measured slots "
                        f"within --timeout; logs in {run_dir}/logs"
                    )
                await asyncio.sleep(0.1)
        finally:
            bar.close()
        assert first is not None
        last = await asyncio.to_thread(_counters, s, int(first["latency"]["seq"]))
        for name in ugvs:  # SIGTERM: each commands zero velocity and closes its timings file
            await asyncio.to_thread(sup.stop, sup.get(name), 15.0)
    finally:
        await asyncio.to_thread(sup.stop_all)
        await running.stop()
    ugv: dict[tuple[int, int, str], dict[str, Any]] = {}
    for name in ugvs:
        path = run_dir / f"{name}.jsonl"
        if path.exists():
            for line in path.read_text().splitlines():
                if line.strip():
                    r = json.loads(line)
                    ugv[(int(r["episode"]), int(r["slot"]), str(r["role"]))] = r
    hists = {k: _hist_window(first["hists"][k], v) for k, v in last["hists"].items()}
    return DistributedRun(factory.window(warmup)[1][:slots], ugv, last["latency"], hists)


def _child_failed(sup: Any) -> None:
    bad = sup.failed()
    if bad:
        c = bad[0]
        fail(
            f"{c.name} exited with code {c.proc.returncode}; last log lines "
            f"({c.log_path}):\n{c.log_tail()}"
        )


def distributed_rows(
    run: DistributedRun, *, slot_s: float, realtime: bool
) -> tuple[list[dict[str, float]], list[float], dict[str, Any]]:
    """Per measured slot: the stage seconds (world, UGV lines, derived gaps), the slot's wall
    time, and how many slots missed real time.

    Slot wall time: lock-step, slot begin -> its physics done (the clock's period: the next
    slot begins then); real time, slot begin -> the later UGV's Drive done, plus the slot's
    physics (the time the slot's work needed; the pacer's own 100 ms says nothing). A real-time
    slot misses when that exceeds ``slot_s`` or the world closed it without both commands."""
    rows: list[dict[str, float]] = []
    walls: list[float] = []
    misses = 0
    without_both = 0
    for w in run.world:
        assert w.physics is not None
        p0, p1 = w.physics
        row: dict[str, float] = {"physics": p1 - p0}
        recs = {r: run.ugv.get((w.episode, w.slot, r)) for r in ROLES}
        arrive = {r: u["t_framed"] + u["t_up_s"] for r, u in recs.items() if u is not None}
        for r, u in recs.items():
            if r in w.scan_s:
                row[f"scan.{r}"] = w.scan_s[r]
            if u is None:
                continue
            row[f"grpc.status.{r}"] = max(0.0, u["t_scan"] - w.begin)
            row[f"grpc.scan.{r}"] = max(0.0, u["t_scanned"] - u["t_scan"] - w.scan_s.get(r, 0.0))
            row.update({k: float(v) for k, v in u["stages"].items()})
            row[f"uplink_hold.{r}"] = float(u["t_up_s"])
            wait = max(arrive.values()) - arrive[r] if len(arrive) == len(ROLES) else 0.0
            row[f"pair_wait.{r}"] = wait
            rtt = u["t_downlink"] - u["t_framed"]
            row[f"edge_round_trip.{r}"] = max(0.0, rtt - u["t_up_s"] - wait)
            drive = u["t_driven"] - u["t_downlink"]
            if not realtime and u["t_downlink"] <= p0 <= u["t_driven"]:
                drive -= p1 - p0  # this Drive closed the slot and waited for its physics
            row[f"grpc.drive.{r}"] = max(0.0, drive)
        both = all(recs.values())
        if realtime:
            if both:
                wall = max(u["t_driven"] for u in recs.values() if u) - w.begin + (p1 - p0)
            else:
                wall = float("nan")  # a UGV skipped the slot: a miss, no wall time
        else:
            wall = p1 - w.begin
        if w.commands != set(ROLES):
            without_both += 1
        if realtime and (not both or not wall <= slot_s or w.commands != set(ROLES)):
            misses += 1
        rows.append(row)
        walls.append(wall)
    info = {
        "slots_closed_without_both_commands": without_both,
        "realtime_misses": misses if realtime else None,
    }
    return rows, walls, info


def _edge_stages(run: DistributedRun, slot_mean_s: float) -> dict[str, dict[str, Any]]:
    """edge.slot (exact ring percentiles) and edge.inference (histogram) as stage entries."""
    lat = run.edge_latency
    out: dict[str, dict[str, Any]] = {}
    if lat.get("count"):
        out["edge.slot"] = {
            "p50_ms": _ms(lat["p50_s"]),
            "p99_ms": _ms(lat["p99_s"]),
            "mean_ms": _ms(lat["mean_s"]),
            "share": round(lat["mean_s"] / slot_mean_s, 4) if slot_mean_s > 0 else None,
            "slots": int(lat["count"]),
            "what": _info("edge.slot"),
        }
    h = run.hists.get("ugvedge_edge_inference_seconds")
    if h and h["count"] > 0:
        mean = h["sum"] / h["count"]
        out["edge.inference"] = {
            "p50_ms": _ms(bucket_quantile(h["buckets"], 0.50)),
            "p99_ms": _ms(bucket_quantile(h["buckets"], 0.99)),
            "mean_ms": _ms(mean),
            "share": round(mean / slot_mean_s, 4) if slot_mean_s > 0 else None,
            "slots": int(h["count"]),
            "what": _info("edge.inference"),
        }
    return out


def _proxy_block(run: DistributedRun) -> dict[str, Any]:
    hold = run.hists.get("ugvedge_proxy_hold_seconds") or {"count": 0}
    err = run.hists.get("ugvedge_proxy_hold_error_seconds") or {"count": 0}
    if not hold["count"]:
        return {"frames": 0}
    return {
        "frames": int(hold["count"]),
        "hold_ms_mean": _ms(hold["sum"] / hold["count"]),
        "hold_ms_p50_histogram": _ms(bucket_quantile(hold["buckets"], 0.50)),
        "hold_ms_p99_histogram": _ms(bucket_quantile(hold["buckets"], 0.99)),
        "hold_error_ms_mean": _ms(err["sum"] / err["count"]) if err["count"] else None,
        "what": "the proxy's own measured hold (arrival -> upstream write) over the window, "
        "from its /metrics histograms; hold error = measured hold - computed T_up",
    }


def _run_distributed(
    ctx: typer.Context,
    s: Settings,
    *,
    slots: int,
    warmup: int,
    seed_start: int,
    strategy: str | None,
    realtime: bool,
    allow_stand_ins: bool,
    timeout_s: float,
) -> tuple[list[dict[str, float]], list[float], dict[str, Any], dict[str, Any]]:
    """Pick free loopback ports, check or stand in the artifacts (as `ugvedge up`), run."""
    from ugvedge_cli.stack import missing_artifacts, prepare_stand_in_models
    from ugvedge_cli.up import _flatten, _merge

    run_dir = (
        Path(s.paths.runs_dir) / "bench_slot" / f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    )
    edge_port, proxy_port, world_port, admin_port, metrics_port = _free_ports(5)
    ports = {
        "edge_port": edge_port,
        "proxy_port": proxy_port,
        "world_port": world_port,
        "admin_port": admin_port,
        "proxy_metrics_port": metrics_port,
    }
    extra: dict[str, Any] = {
        "service": {"host": "127.0.0.1", "proxy_host": "127.0.0.1", **ports},
        "paths": {"db_path": str(run_dir / "edge.sqlite3"), "models_dir": str(s.paths.models_dir)},
        "sim": {"lidar_preset": s.sim.lidar_preset, "max_slots": s.sim.max_slots},
    }
    s = s.model_copy(update={"service": s.service.model_copy(update=extra["service"])})
    stand_ins: list[str] = []
    missing = missing_artifacts(s)
    if missing:
        lines = "\n".join(f"  - {name}: {why}" for name, why in missing.items())
        if not allow_stand_ins:
            fail(
                f"trained artifacts missing in {s.paths.models_dir}/:\n{lines}\n"
                "Train them, or time the processes with stand-ins via --allow-stand-ins."
            )
        run_dir.mkdir(parents=True, exist_ok=True)
        stand_ins = prepare_stand_in_models(s, run_dir / "stand_in_models")
        extra["paths"]["models_dir"] = str(run_dir / "stand_in_models")
    run_dir.mkdir(parents=True, exist_ok=True)
    root = ctx.find_root()
    root_obj = root.obj or {}
    globals_ = ["--log-level", "WARNING"]
    if root_obj.get("config_file"):
        globals_ += ["--config", str(root_obj["config_file"])]
    for item in _flatten(_merge(dict(root_obj.get("overrides", {})), extra)):
        globals_ += ["--set", item]
    run = asyncio.run(
        _distributed_async(
            s,
            slots=slots,
            warmup=warmup,
            seed_start=seed_start,
            strategy=strategy,
            realtime=realtime,
            globals_=globals_,
            untrained_encoder=any(n.startswith("encoder_") for n in stand_ins),
            run_dir=run_dir,
            timeout_s=timeout_s,
        )
    )
    rows, walls, info = distributed_rows(run, slot_s=s.sim.slot_s, realtime=realtime)
    seeds = sorted({w.seed for w in run.world})
    extra_out = {
        "seeds": seeds,
        "edge_stages": _edge_stages(run, float(np.nanmean(walls)) if walls else 0.0),
        "proxy": _proxy_block(run),
        "info": info,
        "stand_ins": stand_ins,
        "run_dir": str(run_dir),
    }
    settings_extra = {
        "realtime": realtime,
        "strategy": strategy or s.edge.default_strategy,
        "controller": "policies",
        "scan_source": "grpc",
        "edge_torch_threads": s.edge.torch_threads,
        "edge_batched": s.edge.batched,
    }
    return rows, walls, extra_out, settings_extra


# -- charts ----------------------------------------------------------------------------------------
def _chart_stages(result: dict[str, Any]) -> list[tuple[str, float, float]]:
    """(stage, p50, p99) in ms for the chart, the whole slot first."""
    out = [("slot (whole)", result.get("slot_ms_p50") or 0.0, result.get("slot_ms_p99") or 0.0)]
    for name, st in result.get("stages", {}).items():
        out.append((name, st.get("p50_ms") or 0.0, st.get("p99_ms") or 0.0))
    return out


def _label(result: dict[str, Any], fallback: str) -> str:
    st = result.get("settings", {})
    mode = result.get("mode", "?")
    if st.get("realtime"):
        mode += ", realtime"
    return (
        f"{fallback}: {mode}, {result.get('lidar_preset', '?')} "
        f"({st.get('lidar_backend', '?')} rays), {result.get('slots', '?')} slots"
    )


def draw_chart(results: Sequence[dict[str, Any]], labels: Sequence[str], path: Path) -> None:
    """Horizontal bars per stage: p50 (bar) and p99 (tick), one colour per result; the slot
    budget as a dashed line. With two results: before/after on the same axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names: list[str] = []
    per: list[dict[str, tuple[float, float]]] = []
    for r in results:
        rows = _chart_stages(r)
        per.append({n: (a, b) for n, a, b in rows})
        names += [n for n, _, _ in rows if n not in names]
    n, k = len(names), len(results)
    height = 0.8 / k
    fig, ax = plt.subplots(figsize=(9.5, 0.32 * n * max(1, k) ** 0.5 + 1.6))
    colors = ["#4C72B0", "#DD8452", "#55A868", "#C44E52"]
    y = np.arange(n)
    for i, (vals, label) in enumerate(zip(per, labels, strict=True)):
        p50 = [vals.get(nm, (0.0, 0.0))[0] for nm in names]
        p99 = [vals.get(nm, (0.0, 0.0))[1] for nm in names]
        yy = y - 0.4 + height * (i + 0.5)
        ax.barh(yy, p50, height=height * 0.9, color=colors[i % len(colors)], label=label)
        ax.scatter(
            p99, yy, marker="|", s=120, color="black", zorder=3, label="p99" if i == 0 else None
        )
        for yv, v, top in zip(yy, p50, p99, strict=True):
            if v > 0:  # the p50 value, right of the p99 tick so that neither hides the other
                ax.text(max(v, top), yv, f"  {v:.1f}", va="center", fontsize=7)
    slot_s = results[0].get("settings", {}).get("slot_s", 0.1)
    ax.axvline(
        slot_s * 1e3,
        color="grey",
        linestyle="--",
        linewidth=1,
        label=f"slot budget {slot_s * 1e3:.0f} ms",
    )
    ax.set_yticks(y, names, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("ms (bar: p50, tick: p99)")
    ax.set_title("ugvedge bench slot: time per stage", fontsize=10)
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _load_result(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        fail(f"--compare: cannot read {path}: {exc}")
    if not isinstance(data, dict) or "stages" not in data:
        fail(f"--compare: {path} is no `ugvedge bench slot` JSON (no 'stages')")
    return data


# -- the command -----------------------------------------------------------------------------------
@app.command("slot")
def bench_slot(
    ctx: typer.Context,
    mode: Annotated[str, typer.Option("--mode", help="inprocess or distributed")] = "inprocess",
    preset: Annotated[
        str | None,
        typer.Option("--lidar-preset", help="paper, light or tiny (default: sim.lidar_preset)"),
    ] = None,
    slots: Annotated[int, typer.Option("--slots", min=1, help="slots to measure")] = 300,
    warmup: Annotated[int, typer.Option("--warmup", min=0, help="first slots not measured")] = 10,
    seeds: Annotated[
        int, typer.Option("--seeds", min=1, help="layouts to sample (episodes are capped)")
    ] = 3,
    seed_start: Annotated[
        int | None, typer.Option("--seed-start", help="first seed (default: evaluation's first)")
    ] = None,
    controller: Annotated[
        str, typer.Option("--controller", help="in-process: policies or expert")
    ] = "policies",
    strategy: Annotated[
        str | None, typer.Option("--strategy", help="k strategy (default: drl / the edge's)")
    ] = None,
    realtime: Annotated[
        bool, typer.Option("--realtime", help="distributed: the world paces slots at wall clock")
    ] = False,
    models_dir: Annotated[
        Path | None, typer.Option("--models-dir", help="artifacts (default: paths.models_dir)")
    ] = None,
    allow_stand_ins: Annotated[
        bool,
        typer.Option(
            "--allow-stand-ins",
            help="distributed: untrained stand-ins when no "
            "trained artifacts (times only; labelled in the JSON)",
        ),
    ] = False,
    timeout_s: Annotated[
        float, typer.Option("--timeout", min=1.0, help="distributed: give up after (s)")
    ] = 1800.0,
    json_path: Annotated[str | None, typer.Option("--json", help="result ('-' = stdout)")] = None,
    png_path: Annotated[Path | None, typer.Option("--png", help="bar chart stage by stage")] = None,
    compare: Annotated[
        tuple[Path, Path] | None,
        typer.Option("--compare", help="draw two earlier JSONs (before, after) into --png"),
    ] = None,
    labels: Annotated[
        str, typer.Option("--labels", help="--compare: the two legends, comma-separated")
    ] = "before,after",
) -> None:
    """Time every stage of the control slot (in-process or the real services); JSON, chart."""
    if compare is not None:
        if png_path is None:
            fail("--compare draws a chart: give --png PATH")
        names = [x.strip() for x in labels.split(",")]
        if len(names) != 2 or not all(names):
            fail(f"--labels needs two comma-separated names, got {labels!r}")
        results = [_load_result(p) for p in compare]
        draw_chart(results, [_label(r, nm) for r, nm in zip(results, names, strict=True)], png_path)
        typer.echo(f"chart: {png_path}", err=True)
        return
    if mode not in MODES:
        fail(f"--mode must be one of {', '.join(MODES)}, got {mode!r}")
    if controller not in CONTROLLERS:
        fail(f"--controller must be one of {', '.join(CONTROLLERS)}, got {controller!r}")
    if mode == "inprocess" and realtime:
        fail("--realtime paces the served world: it needs --mode distributed")
    if mode == "inprocess" and allow_stand_ins:
        fail("--allow-stand-ins is for --mode distributed (in-process runs the shipped artifacts)")
    if mode == "distributed" and controller != "policies":
        fail("--mode distributed runs the edge's policies; --controller expert is in-process only")
    base = settings_from(
        ctx,
        sim={"lidar_preset": preset},
        paths={"models_dir": str(models_dir) if models_dir else None},
    )
    try:
        base.sim.preset()
    except ValueError as exc:
        fail(f"--lidar-preset: {exc}")
    from edge_service.strategies import StrategyError, strategy_from_settings

    spec = strategy or (base.edge.default_strategy if mode == "distributed" else "drl")
    try:
        strategy_from_settings(spec, base)
    except StrategyError as exc:
        fail(f"--strategy: {exc}")
    cap = math.ceil((slots + warmup) / seeds) + 1  # + slot 0, which is not measured
    s = base.model_copy(
        update={"sim": base.sim.model_copy(update={"max_slots": min(base.sim.max_slots, cap)})}
    )
    first_seed = s.seeds.evaluation[0] if seed_start is None else seed_start
    load_start = os.getloadavg()
    extra: dict[str, Any] = {}
    if mode == "inprocess":
        from ugv_client.artifacts_loader import ModelArtifactError
        from ugvedge.artifacts import ArtifactError

        try:
            rows, walls, seeds_run, settings_extra = _run_inprocess(
                s,
                slots=slots,
                warmup=warmup,
                seed_start=first_seed,
                controller=controller,
                strategy_spec=spec,
                models_dir=models_dir,
            )
        except (ModelArtifactError, ArtifactError) as exc:
            fail(f"in-process needs the shipped artifacts: {exc}")
        realtime_miss = None
    else:
        rows, walls, extra, settings_extra = _run_distributed(
            ctx,
            s,
            slots=slots,
            warmup=warmup,
            seed_start=first_seed,
            strategy=strategy,
            realtime=realtime,
            allow_stand_ins=allow_stand_ins,
            timeout_s=timeout_s,
        )
        seeds_run = extra["seeds"]
        misses = extra["info"]["realtime_misses"]
        realtime_miss = round(misses / len(rows), 4) if realtime and rows else None
    finite = [w for w in walls if math.isfinite(w)]
    result = _summary(
        mode=mode,
        s=s,
        rows=rows,
        slot_s=finite,
        warmup=warmup,
        seeds=seeds_run,
        realtime_miss=realtime_miss,
        settings_extra=settings_extra,
        load_start=load_start,
    )
    if "episodes" in result["settings"]:  # in-process: each episode's seed, length, end
        result["episodes"] = result["settings"].pop("episodes")
    if mode == "distributed":
        result["stages"] = _merge_stages(result["stages"], extra["edge_stages"])
        result["proxy"] = extra["proxy"]
        result.update(extra["info"])
        result["stand_ins"] = extra["stand_ins"]
        result["run_dir"] = extra["run_dir"]
        result["share_basis"] += (
            "; the two UGVs run side by side, so their stages overlap and shares add up to "
            "more than 1; edge.slot overlaps edge_round_trip"
        )
    write_json(result, json_path)
    if png_path is not None:
        draw_chart([result], [_label(result, "this run")], png_path)
    typer.echo(_line(result), err=True)


def _merge_stages(
    stages: dict[str, dict[str, Any]], edge: dict[str, dict[str, Any]]
) -> dict[str, dict[str, Any]]:
    """The edge's stages in their place of the stage order."""
    order = _stage_order()
    merged = {**stages, **edge}
    return dict(
        sorted(merged.items(), key=lambda kv: order.index(kv[0]) if kv[0] in order else len(order))
    )


def _line(r: dict[str, Any]) -> str:
    top = sorted(r["stages"].items(), key=lambda kv: -(kv[1]["mean_ms"] or 0.0))[:4]
    parts = ", ".join(f"{n} {st['p50_ms']} ms" for n, st in top)
    miss = r["realtime_miss_fraction"]
    return (
        f"[{r['mode']}, {r['lidar_preset']}] {r['slots']} slots: slot p50 {r['slot_ms_p50']} "
        f"ms, p99 {r['slot_ms_p99']} ms"
        + (f", realtime miss {miss:.1%}" if miss is not None else "")
        + f"; heaviest: {parts}; load {r['machine']['loadavg_start'][0]}->"
        f"{r['machine']['loadavg_end'][0]}"
    )
