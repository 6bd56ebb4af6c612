"""`ugvedge loadtest`: many UGV pairs against one edge, optionally through the proxy.

--mode replay (default): replay pairs (ugv_client/replay.py) stream latent traces recorded from
  real simulator rollouts for N pairs at --rate Hz, no physics: LSA with the k the edge sends,
  real frames, real Control streams. The trace is the shipped `latent_traces` artifact, or --trace.
--mode sim: N real worlds and 2N real UGV client processes (`ugvedge up`'s commands) for
  --duration seconds; the lock-step worlds run as fast as the machine allows, so the achieved
  slot rate is reported instead of --rate.
--mode replay --sim-pairs M: the soak: M real sim pairs (worlds + UGV processes) run beside the
  replay pairs, all through the proxy; both groups' frames are counted (lost = sent - answered,
  the sim UGVs' frame in flight at the stop excepted), and the edge's resident memory is read
  at the start and the end of the measured window (`edge_rss_mb`).
The edge (and with --through-proxy the proxy) are started here as child processes with the same
commands `ugvedge up` uses. Without trained artifacts the edge serves stand-ins (untrained PPO,
synthetic codecs): their cost is the same, the JSON says so. Edge/proxy CPU from /proc.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import time
import urllib.request
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from ugvedge_cli.common import fail, settings_from, write_json
from ugvedge_cli.stack import (
    StackOptions,
    missing_artifacts,
    prepare_stand_in_models,
    service_commands,
)
from ugvedge_cli.supervisor import Supervisor

log = logging.getLogger("ugvedge.loadtest")


def _cpu_seconds(pid: int) -> float | None:
    """utime + stime of a process from /proc (None once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _rss_mb(pid: int | None) -> float | None:
    """Resident set size of a process from /proc (None once it is gone)."""
    if not pid:
        return None
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return round(int(line.split()[1]) / 1024.0, 1)
    except (OSError, ValueError, IndexError):
        return None
    return None


def _pct_ms(values: list[float], q: float) -> float | None:
    if not values:
        return None
    return round(float(np.percentile(np.asarray(values), q, method="inverted_cdf")) * 1e3, 3)


def _get(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=10) as resp:  # noqa: S310 - local URL
        return json.loads(resp.read())


def loadtest(
    ctx: typer.Context,
    pairs: Annotated[int, typer.Option("--pairs", min=1, help="UGV pairs")] = 50,
    rate: Annotated[float, typer.Option("--rate", min=0.1, help="frames/s per UGV")] = 10.0,
    duration: Annotated[float, typer.Option("--duration", min=1.0, help="seconds of load")] = 10.0,
    warmup: Annotated[float, typer.Option("--warmup", min=0.0, help="seconds not measured")] = 2.0,
    mode: Annotated[str, typer.Option("--mode", help="replay or sim")] = "replay",
    through_proxy: Annotated[
        bool, typer.Option("--through-proxy", help="frames pass the channel-emulating proxy")
    ] = False,
    trace: Annotated[
        Path | None, typer.Option("--trace", help="latent trace (default: models' latent_traces)")
    ] = None,
    record_trace: Annotated[
        Path | None,
        typer.Option(
            "--record-trace",
            help="record a small trace from real expert rollouts to this path, then exit",
        ),
    ] = None,
    record_episodes: Annotated[int, typer.Option("--record-episodes", min=1)] = 1,
    strategy: Annotated[str | None, typer.Option("--strategy", help="edge k strategy")] = None,
    clients: Annotated[int, typer.Option("--clients", min=1, help="replay processes")] = 2,
    client_nice: Annotated[int, typer.Option("--client-nice", min=0, max=19)] = 10,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    sim_pairs: Annotated[
        int,
        typer.Option(
            "--sim-pairs",
            min=0,
            help="replay mode: also run this many real sim pairs "
            "(worlds + UGV processes), everything through the proxy (the soak)",
        ),
    ] = 0,  # fmt: skip
    json_path: Annotated[str | None, typer.Option("--json", help="result (- = stdout)")] = None,
) -> None:
    """Load-test one edge with N pairs: frames sent/answered/lost, slot round trip, edge CPU."""
    s = settings_from(ctx)
    logging.getLogger("httpx").setLevel(logging.WARNING)
    if record_trace is not None:
        info = record_latent_trace(s, record_trace, episodes=record_episodes)
        write_json(info, json_path or "-")
        return
    if mode not in ("replay", "sim"):
        fail(f"--mode must be replay or sim, got {mode!r}")
    if warmup >= duration:
        fail("--warmup must be shorter than --duration")
    if sim_pairs and mode != "replay":
        fail("--sim-pairs is for --mode replay (--mode sim runs only sim pairs)")
    if sim_pairs:
        through_proxy = True
    run_dir = Path(s.paths.runs_dir) / "loadtest" / time.strftime("%Y%m%d-%H%M%S")
    run_dir.mkdir(parents=True, exist_ok=True)
    stand_ins: list[str] = []
    models_dir = Path(s.paths.models_dir)
    trained = not missing_artifacts(s)
    trace_path, trace_meta = (None, {}) if mode == "sim" else _find_trace(s, trace)
    if not trained:
        stand_ins = prepare_stand_in_models(s, run_dir / "stand_in_models", seed=seed)
        models_dir = run_dir / "stand_in_models"
    opts = StackOptions(
        pairs=sim_pairs if sim_pairs else pairs,
        episodes=sim_pairs if sim_pairs else pairs,
        strategy=strategy,
        scan=s.service.ugv_scan_source,
        allow_untrained_encoder=any(n.startswith("encoder_") for n in stand_ins),
    )
    try:
        cmds = service_commands(opts)
    except ValueError as exc:
        fail(str(exc))
    globals_ = [
        "--log-level", "WARNING",
        "--set", f"paths.models_dir={models_dir}",
        "--set", f"paths.db_path={run_dir / 'edge.sqlite3'}",
    ]  # fmt: skip
    root = ctx.find_root().obj or {}
    from ugvedge_cli.up import _flatten, ugvedge_argv

    for item in _flatten(dict(root.get("overrides", {}))):
        if not item.startswith(("paths.models_dir=", "paths.db_path=")):
            globals_ += ["--set", item]
    prog = ugvedge_argv()
    sup = Supervisor(run_dir / "logs")
    try:
        servers = ["edge", "proxy"] if (through_proxy or mode == "sim") else ["edge"]
        if mode == "sim" or sim_pairs:
            servers = [n for n in cmds if n.startswith("world")] + servers
        _start(sup, prog, globals_, cmds, servers, s, pairs)
        edge_pid = sup.get("edge").proc.pid
        proxy_pid = sup.get("proxy").proc.pid if "proxy" in servers else None
        if mode == "replay":
            sim_ugvs = []
            if sim_pairs:
                sim_ugvs = _start_ugvs(sup, prog, globals_, cmds, s, run_dir, sim_pairs)
            target = (
                f"127.0.0.1:{s.service.proxy_port}"
                if through_proxy
                else f"127.0.0.1:{s.service.edge_port}"
            )
            res = _run_replay(
                s, target, models_dir, trace_path, pairs, rate, duration, warmup, clients,
                client_nice, seed, edge_pid, proxy_pid,
            )  # fmt: skip
            res["trace"] = {"path": str(trace_path), **trace_meta}
            if sim_pairs:
                for name in sim_ugvs:
                    sup.stop(sup.get(name), grace_s=15)
                res["sim"] = {"pairs": sim_pairs, **_ugv_frames(run_dir, sim_ugvs)}
                res["frames_lost_total"] = res["frames_lost"] + res["sim"]["frames_lost"]
        else:
            res = _run_sim(sup, prog, globals_, cmds, s, run_dir, duration, warmup, edge_pid,
                           proxy_pid)  # fmt: skip
    finally:
        sup.stop_all()
    res.update(
        mode=mode,
        pairs=pairs,
        sim_pairs=sim_pairs,
        through_proxy=bool(through_proxy or mode == "sim"),
        policies_trained=trained,
        stand_ins=stand_ins,
        cpus=os.cpu_count(),
        loadavg_1m=round(os.getloadavg()[0], 2),
        run_dir=str(run_dir),
    )
    typer.echo(
        f"[{mode}{' via proxy' if res['through_proxy'] else ''}] pairs={pairs} "
        f"sent={res['frames_sent']} answered={res['frames_answered']} lost={res['frames_lost']} "
        f"rtt p50/p95/p99={res['rtt_ms_p50']}/{res['rtt_ms_p95']}/{res['rtt_ms_p99']} ms "
        f"edge cpu={res['edge_cpu_percent']}%",
        err=True,
    )
    write_json(res, json_path)
    if json_path is None:
        typer.echo(json.dumps(res, indent=2))


def _find_trace(s, trace: Path | None) -> tuple[Path, dict[str, Any]]:
    from ugvedge.artifacts import ArtifactError, ArtifactStore

    if trace is not None:
        if not trace.is_file():
            fail(f"--trace {trace} does not exist")
        return trace, {"source": "--trace", **_trace_meta(trace)}
    store = ArtifactStore(s.paths.models_dir)
    try:
        return store.path("latent_traces"), {"source": "artifact latent_traces",
                                             **store.meta("latent_traces")}  # fmt: skip
    except ArtifactError as exc:
        fail(
            f"no latent trace: {exc}. Pass --trace PATH (the repository has a small one recorded "
            "with untrained encoders: tests/data/latent_traces_small.npz), or record one from "
            "real rollouts with `ugvedge loadtest --record-trace PATH`."
        )


def _trace_meta(path: Path) -> dict[str, Any]:
    """The meta a trace file carries about itself (encoders, seeds, preset)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return dict(json.loads(str(z["meta"]))) if "meta" in z.files else {}
    except (OSError, ValueError):
        return {}


def _start(sup, prog, globals_, cmds, servers, s, pairs: int) -> None:
    from ugvedge_cli.health_cmd import check

    for name in servers:
        sup.start(name, [*prog, *globals_, *cmds[name]])
    probes = {(n.split("-")[0], int(n.split("-")[1]) if "-" in n else 0) for n in servers}
    deadline = time.monotonic() + 180
    while probes:
        bad = sup.failed()
        if bad:
            fail(f"{bad[0].name} exited: {bad[0].log_tail()}")
        probes = {p for p in probes if not check(p[0], s, pair=p[1], timeout_s=1.0)[0]}
        if time.monotonic() > deadline:
            fail(f"not healthy after 180 s: {sorted(probes)}")
        if probes:
            time.sleep(0.3)


def _cpu_now(pids: dict[str, int | None]) -> dict[str, Any]:
    return {name: (_cpu_seconds(pid) if pid else None) for name, pid in pids.items()}


def _cpu_percent(c0: dict, c1: dict, dt: float) -> dict[str, float | None]:
    return {
        k: (round(100 * (c1[k] - c0[k]) / dt, 1) if c0.get(k) is not None and c1.get(k) else None)
        for k in c0
    }


def _run_replay(
    s, target, models_dir, trace_path, pairs, rate, duration, warmup, clients, nice, seed,
    edge_pid, proxy_pid,
) -> dict[str, Any]:  # fmt: skip
    from ugv_client.replay import ReplayResult, ReplaySpec, run_worker
    from ugvedge.artifacts import ArtifactStore

    store = ArtifactStore(models_dir)
    codec_paths = {
        r: str(store.path(s.edge.codec_artifact.format(codec=s.codec.codec, role=r)))
        for r in ("front", "rear")
    }
    ctx = mp.get_context("spawn")  # no gRPC object exists in this process yet
    out = ctx.Queue()
    ids = [f"load-{i:04d}" for i in range(pairs)]
    start_at = time.time() + 3.0 + pairs * 0.01
    procs = []
    for c in range(clients):
        mine = ids[c::clients]
        if not mine:
            continue
        spec = ReplaySpec(
            target=target, pair_ids=mine, rate_hz=rate, duration_s=duration, start_at=start_at,
            trace_path=str(trace_path), codec_paths=codec_paths, seed=seed * 1000 + c,
            dtype=s.codec.dtype, k_min=s.codec.k_min, k_max=s.codec.k_max,
            max_message_bytes=s.service.max_message_bytes, nice=nice,
        )  # fmt: skip
        p = ctx.Process(target=run_worker, args=(spec.__dict__, out), daemon=True)
        p.start()
        procs.append(p)
    admin = f"http://127.0.0.1:{s.service.admin_port}"
    pids = {"edge": edge_pid, "proxy": proxy_pid}
    time.sleep(max(0.0, start_at + warmup - time.time()))
    seq0 = _get(f"{admin}/v1/latency")["seq"]
    c0, t0 = _cpu_now(pids), time.time()
    rss0 = _rss_mb(edge_pid)
    cc0 = sum(_cpu_seconds(p.pid) or 0.0 for p in procs if p.pid)
    rss_samples = [rss0]
    while time.time() < start_at + duration:
        time.sleep(max(0.0, min(5.0, start_at + duration - time.time())))
        rss_samples.append(_rss_mb(edge_pid))
    c1, t1 = _cpu_now(pids), time.time()
    rss1 = _rss_mb(edge_pid)
    cc1 = sum(_cpu_seconds(p.pid) or 0.0 for p in procs if p.pid)
    total = ReplayResult()
    for _ in procs:
        total.merge(ReplayResult(**out.get(timeout=duration + 120)))
    for p in procs:
        p.join(30)
    lat = _get(f"{admin}/v1/latency?after_seq={seq0}")
    stats = _get(f"{admin}/v1/stats")
    cpu = _cpu_percent(c0, c1, t1 - t0)
    sent = total.frames_sent
    return {
        "rate_hz": rate,
        "duration_s": duration,
        "warmup_s": warmup,
        "frames_sent": sent,
        "frames_answered": total.frames_answered,
        "frames_lost": sent - total.frames_answered,
        "rtt_ms_p50": _pct_ms(total.rtt_s, 50),
        "rtt_ms_p95": _pct_ms(total.rtt_s, 95),
        "rtt_ms_p99": _pct_ms(total.rtt_s, 99),
        "rtt_what": "slot round trip at the UGV: frame written -> the downlink answering it "
        "(includes the proxy's T_up hold when through the proxy)",
        "edge_slot_latency_ms_p50": None if lat["p50_s"] is None else round(lat["p50_s"] * 1e3, 3),
        "edge_slot_latency_ms_p99": None if lat["p99_s"] is None else round(lat["p99_s"] * 1e3, 3),
        "edge_cpu_percent": cpu["edge"],
        "proxy_cpu_percent": cpu["proxy"],
        "edge_rss_mb": {
            "start": rss0,
            "end": rss1,
            "max": max((v for v in rss_samples if v is not None), default=None),
            "what": "VmRSS of the edge process at the start and end of the "
            "measured window (after --warmup), sampled every 5 s",
        },  # fmt: skip
        "client_cpu_percent": round(100 * (cc1 - cc0) / (t1 - t0), 1),
        "mean_k_sent": {r: (v / (sent / 2) if sent else None) for r, v in total.k_sum.items()},
        "edge_stats_k_mean": {r: stats["k"][r]["mean"] for r in ("front", "rear")},
        "edge_t_up_mean_ms": None
        if stats["t_up_s"]["mean"] is None
        else round(stats["t_up_s"]["mean"] * 1e3, 3),
        "frames_late_at_edge": stats["frames"]["late"],
        "join_failures": total.join_failures,
        "stream_errors": total.stream_errors[:10],
        "send_lag_ms_p99": _pct_ms(total.send_lag_s, 99) or 0.0,
        "client_processes": len(procs),
    }


def _start_ugvs(sup, prog, globals_, cmds, s, run_dir, pairs: int) -> list[str]:
    """Start every UGV process of ``cmds`` (episodes back to back) and wait until each pair
    has joined and had a slot processed; their names."""
    ugvs = [n for n in cmds if n.startswith("ugv-")]
    for name in ugvs:
        argv = list(cmds[name])
        if "--episodes" in argv:  # run episodes back to back for the whole duration
            argv[argv.index("--episodes") + 1] = "0"
        sup.start(name, [*prog, *globals_, *argv, "--json", str(run_dir / f"{name}.json")])
    admin = f"http://127.0.0.1:{s.service.admin_port}"
    t_ready = time.time()
    while not _all_pairs_running(admin, pairs):  # UGV processes take seconds to start
        bad = sup.failed()
        if bad:
            fail(f"{bad[0].name} exited: {bad[0].log_tail()}")
        if time.time() - t_ready > 180:
            fail("the UGV pairs did not all start within 180 s")
        time.sleep(0.5)
    return ugvs


def _ugv_frames(run_dir: Path, ugvs: list[str]) -> dict[str, Any]:
    """Frames of stopped UGV processes, from the stats JSON each wrote on exit."""
    sent = answered = in_flight = 0
    rtts: list[float] = []
    for name in ugvs:
        p = run_dir / f"{name}.json"
        st = json.loads(p.read_text()) if p.exists() else {}
        sent += st.get("frames_sent", 0)
        answered += len(st.get("rtt_s", []))
        in_flight += int(bool(st.get("awaiting_downlink")))
        rtts += st.get("rtt_s", [])
    return {
        "frames_sent": sent,
        "frames_answered": answered,
        "frames_lost": sent - answered - in_flight,
        "frames_in_flight_at_stop": in_flight,
        "rtt_ms_p50": _pct_ms(rtts, 50),
        "rtt_ms_p95": _pct_ms(rtts, 95),
        "rtt_ms_p99": _pct_ms(rtts, 99),
    }


def _run_sim(sup, prog, globals_, cmds, s, run_dir, duration, warmup, edge_pid, proxy_pid):
    pids = {"edge": edge_pid, "proxy": proxy_pid}
    t_ready = time.time()
    ugvs = _start_ugvs(sup, prog, globals_, cmds, s, run_dir,
                       len([n for n in cmds if n.startswith("ugv-")]) // 2)  # fmt: skip
    startup_s = time.time() - t_ready
    time.sleep(warmup)
    c0, t0 = _cpu_now(pids), time.time()
    time.sleep(max(0.0, duration - warmup))
    c1, t1 = _cpu_now(pids), time.time()
    for name in ugvs:
        sup.stop(sup.get(name), grace_s=15)
    fr = _ugv_frames(run_dir, ugvs)
    cpu = _cpu_percent(c0, c1, t1 - t0)
    return {
        "duration_s": duration,
        "warmup_s": warmup,
        **{
            k: fr[k]
            for k in ("frames_sent", "frames_answered", "frames_lost", "frames_in_flight_at_stop")
        },  # fmt: skip
        "ugv_startup_s": round(startup_s, 1),
        "achieved_slots_per_s_per_ugv": round(
            fr["frames_answered"] / max(1, len(ugvs)) / (time.time() - t_ready), 2
        ),
        "rtt_ms_p50": fr["rtt_ms_p50"],
        "rtt_ms_p95": fr["rtt_ms_p95"],
        "rtt_ms_p99": fr["rtt_ms_p99"],
        "rtt_what": "slot round trip at the UGV client: frame written -> its downlink",
        "edge_cpu_percent": cpu["edge"],
        "proxy_cpu_percent": cpu["proxy"],
        "lidar_preset": s.sim.lidar_preset,
    }


def _all_pairs_running(admin: str, pairs: int) -> bool:
    """Every pair's two UGVs joined, connected and through a processed slot."""
    try:
        views = _get(f"{admin}/v1/pairs")["pairs"]
    except (OSError, ValueError, KeyError):
        return False
    running = [
        v for v in views
        if all(r["connected"] for r in v["roles"].values())
        and (v["last_processed_slot"] or 0) >= 1
    ]  # fmt: skip
    return len(running) >= pairs


def record_latent_trace(s, path: Path, *, episodes: int = 1) -> dict[str, Any]:
    """A small latent trace from real expert rollouts (validation seeds), every slot, encoded
    with the shipped encoders, or seeded untrained ones if none is shipped (recorded in meta)."""
    import tempfile

    from training.codec_fit import encode_records, save_traces, trace_records
    from ugv_client.artifacts_loader import ModelArtifactError, load_encoder
    from ugv_client.encoder import OnboardEncoder

    encoders, kinds = {}, {}
    for r in ("front", "rear"):
        try:
            encoders[r], kinds[r] = load_encoder(s, r), "shipped (trained)"
        except ModelArtifactError:
            encoders[r], kinds[r] = OnboardEncoder.untrained(s, r), "UNTRAINED (seeded init)"
    with tempfile.TemporaryDirectory() as tmp:
        recs = trace_records(s, Path(tmp), episodes, s.pretrain.trace_seed_offset)
    lat = encode_records(encoders, recs)
    meta = {
        "encoders": kinds,
        "seeds": [r.seed for r in recs],
        "lidar_preset": s.pretrain.lidar_preset,
        "controller": "ExpertController (privileged, no noise, no latency)",
        "command": f"ugvedge loadtest --record-trace {path} --record-episodes {episodes}",
    }
    save_traces(path, recs, lat, meta)
    return {"path": str(path), "slots": int(sum(r.samples for r in recs)), **meta}
