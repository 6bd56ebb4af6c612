"""`ugvedge loadtest`: many UGV pairs against one edge, optionally through the proxy.

--mode replay (default): the load generator's trace source (ugv_client/loadgen) streams latent
  traces recorded from real simulator rollouts for N pairs at --rate Hz, no physics: LSA with the
  k the edge sends, real frames, real Control streams. The trace is the shipped `latent_traces`
  artifact, or --trace.
--mode sim: N real worlds and 2N real UGV client processes (`ugvedge up`'s commands) for
  --duration seconds; the lock-step worlds run as fast as the machine allows, so the achieved
  slot rate is reported instead of --rate.
--mode replay --sim-pairs M: the soak: M real sim pairs (worlds + UGV processes) run beside the
  replay pairs, all through the proxy; both groups' frames are counted (lost = sent - answered,
  the sim UGVs' frame in flight at the stop excepted), and the edge's resident memory is read
  at the start and the end of the measured window (`edge_rss_mb`).
The edge (and with --through-proxy the proxy) are started here by the stack launcher with the
commands `ugvedge up` uses. Without trained artifacts the edge serves stand-ins (untrained PPO,
synthetic codecs): their cost is the same, the JSON says so. Edge/proxy CPU from /proc.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from ugv_client.loadgen import measure
from ugv_client.loadgen.driver import get_json
from ugv_client.loadgen.procstat import cpu_seconds
from ugv_client.loadgen.sim import sim_result
from ugvedge.stats import quantile
from ugvedge_cli import load_options as lo
from ugvedge_cli import stack
from ugvedge_cli.common import fail, settings_from, write_json
from ugvedge_cli.stack import Launcher, StackError

log = logging.getLogger("ugvedge.loadtest")


def loadtest(
    ctx: typer.Context,
    pairs: Annotated[int, typer.Option("--pairs", min=1, help="UGV pairs")] = 50,
    rate: lo.Rate = lo.RATE,
    duration: lo.Duration = lo.DURATION,
    warmup: lo.Warmup = lo.WARMUP,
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
    clients: lo.Clients = lo.CLIENTS,
    client_nice: lo.ClientNice = lo.CLIENT_NICE,
    seed: lo.Seed = 0,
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
    trained = not stack.missing_artifacts(s)
    trace_path, trace_meta = (None, {}) if mode == "sim" else _find_trace(s, trace)
    if not trained:
        stand_ins = stack.prepare_stand_in_models(s, run_dir / "stand_in_models", seed=seed)
        models_dir = run_dir / "stand_in_models"
    opts = stack.StackOptions(
        pairs=sim_pairs if sim_pairs else pairs,
        episodes=sim_pairs if sim_pairs else pairs,
        strategy=strategy,
        scan=s.service.ugv_scan_source,
        allow_untrained_encoder=any(n.startswith("encoder_") for n in stand_ins),
    )
    try:
        cmds = stack.service_commands(opts)
    except ValueError as exc:
        fail(str(exc))
    root = ctx.find_root().obj or {}
    extra = {"paths": {"models_dir": str(models_dir), "db_path": str(run_dir / "edge.sqlite3")}}
    globals_ = stack.global_options(root.get("overrides", {}), extra, log_level="WARNING")
    sup = Launcher(s, run_dir / "logs", globals_=globals_)
    try:
        servers = ["edge", "proxy"] if (through_proxy or mode == "sim") else ["edge"]
        if mode == "sim" or sim_pairs:
            servers = [n for n in cmds if n.startswith("world")] + servers
        for name in servers:
            sup.start_service(name, cmds[name])
        sup.wait_healthy(servers)
        edge_pid = sup.get("edge").proc.pid
        proxy_pid = sup.get("proxy").proc.pid if "proxy" in servers else None
        if mode == "replay":
            sim_ugvs = []
            if sim_pairs:
                sim_ugvs = _start_ugvs(sup, cmds, s, run_dir, sim_pairs)
            port = s.service.proxy_port if through_proxy else s.service.edge_port
            res = _run_replay(
                s, f"127.0.0.1:{port}", models_dir, trace_path, pairs, rate, duration, warmup,
                clients, client_nice, seed, edge_pid, proxy_pid,
            )  # fmt: skip
            res["trace"] = {"path": str(trace_path), **trace_meta}
            if sim_pairs:
                for name in sim_ugvs:
                    sup.stop(sup.get(name), grace_s=15)
                res["sim"] = {"pairs": sim_pairs, **_ugv_frames(run_dir, sim_ugvs)}
                res["frames_lost_total"] = res["frames_lost"] + res["sim"]["frames_lost"]
        else:
            res = _run_sim(sup, cmds, s, run_dir, duration, warmup, edge_pid, proxy_pid)
    except StackError as exc:
        fail(str(exc))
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


def _run_replay(
    s, target, models_dir, trace_path, pairs, rate, duration, warmup, clients, nice, seed,
    edge_pid, proxy_pid,
) -> dict[str, Any]:  # fmt: skip
    spec = lo.load_spec(
        s, target, pairs=pairs, prefix="load", rate=rate, duration=duration, seed=seed,
        nice=nice, source="trace", trace_path=str(trace_path),
        codec_paths=lo.codec_paths(s, models_dir),
    )  # fmt: skip
    admin = f"http://127.0.0.1:{s.service.admin_port}"
    m = measure(spec, clients, admin=admin, warmup_s=warmup,
                watch={"edge": edge_pid, "proxy": proxy_pid})  # fmt: skip
    total, lat = m.result, m.latency
    stats = get_json(f"{admin}/v1/stats")
    rss = m.rss_mb["edge"]
    t_up = stats["t_up_s"]["mean"]
    return {
        "rate_hz": rate,
        "duration_s": duration,
        "warmup_s": warmup,
        **lo.frame_counts(total),
        **lo.rtt_ms(total),
        "rtt_what": "slot round trip at the UGV: frame written -> the downlink answering it "
        "(includes the proxy's T_up hold when through the proxy)",
        "edge_slot_latency_ms_p50": lo.ms(lat["p50_s"]),
        "edge_slot_latency_ms_p99": lo.ms(lat["p99_s"]),
        "edge_cpu_percent": m.cpu_percent["edge"],
        "proxy_cpu_percent": m.cpu_percent["proxy"],
        "edge_rss_mb": {
            "start": rss[0],
            "end": rss[-1],
            "max": max((v for v in rss if v is not None), default=None),
            "what": "VmRSS of the edge process at the start and end of the "
            "measured window (after --warmup), sampled every 5 s",
        },  # fmt: skip
        "client_cpu_percent": m.client_cpu_percent,
        "mean_k_sent": total.mean_k(),
        "edge_stats_k_mean": {r: stats["k"][r]["mean"] for r in ("front", "rear")},
        "edge_t_up_mean_ms": lo.ms(t_up),
        "frames_late_at_edge": stats["frames"]["late"],
        "join_failures": total.join_failures,
        "stream_errors": total.stream_errors[:10],
        "send_lag_ms_p99": lo.ms(quantile(total.send_lag_s, 0.99)) or 0.0,
        "client_processes": m.clients,
    }


def _start_ugvs(sup: Launcher, cmds, s, run_dir, pairs: int) -> list[str]:
    """Start every UGV process of ``cmds`` (episodes back to back) and wait until each pair
    has joined and had a slot processed; their names."""
    ugvs = [n for n in cmds if n.startswith("ugv-")]
    for name in ugvs:
        argv = list(cmds[name])
        if "--episodes" in argv:  # run episodes back to back for the whole duration
            argv[argv.index("--episodes") + 1] = "0"
        sup.start_service(name, [*argv, "--json", str(run_dir / f"{name}.json")])
    admin = f"http://127.0.0.1:{s.service.admin_port}"
    t_ready = time.time()
    while not _all_pairs_running(admin, pairs):  # UGV processes take seconds to start
        sup.check_children()
        if time.time() - t_ready > 180:
            fail("the UGV pairs did not all start within 180 s")
        time.sleep(0.5)
    return ugvs


def _ugv_frames(run_dir: Path, ugvs: list[str]) -> dict[str, Any]:
    """Frames of stopped UGV processes, from the stats JSON each wrote on exit."""
    res = sim_result(run_dir / f"{name}.json" for name in ugvs)
    return {
        **lo.frame_counts(res),
        "frames_in_flight_at_stop": res.frames_in_flight_at_stop,
        **lo.rtt_ms(res),
    }


def _run_sim(sup: Launcher, cmds, s, run_dir, duration, warmup, edge_pid, proxy_pid):
    pids = {"edge": edge_pid, "proxy": proxy_pid}
    t_ready = time.time()
    ugvs = _start_ugvs(sup, cmds, s, run_dir, len([n for n in cmds if n.startswith("ugv-")]) // 2)
    startup_s = time.time() - t_ready
    time.sleep(warmup)
    c0, t0 = {n: cpu_seconds(p) if p else None for n, p in pids.items()}, time.time()
    time.sleep(max(0.0, duration - warmup))
    c1, t1 = {n: cpu_seconds(p) if p else None for n, p in pids.items()}, time.time()
    for name in ugvs:
        sup.stop(sup.get(name), grace_s=15)
    fr = _ugv_frames(run_dir, ugvs)
    cpu = {
        n: (round(100 * (c1[n] - c0[n]) / (t1 - t0), 1) if c0[n] is not None and c1[n] else None)
        for n in pids
    }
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
        views = get_json(f"{admin}/v1/pairs")["pairs"]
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
