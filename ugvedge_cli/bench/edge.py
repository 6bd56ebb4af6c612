"""`ugvedge bench edge`: load-test one edge server with N pairs of real gRPC clients.

Starts the real `ugvedge edge` process on loopback (the stack launcher; or uses `--target`/
`--admin`), drives N pairs of the load generator's synthetic source (ugv_client/loadgen) from
worker processes at `--rate` Hz and reads the slot latency measured *inside* the edge (both
frames in -> both downlinks written) from its `/v1/latency` endpoint over the measured window.
Without trained artifacts the edge serves stand-in models (untrained PPO of the served shapes,
codec bases fitted on synthetic latents) from a temp dir: the cost is the same, and the JSON
says so (`"policies_trained": false`). `--compare` runs batched and then unbatched inference.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import tempfile
from pathlib import Path
from typing import Annotated, Any

import typer

from ugv_client.loadgen import measure
from ugvedge.artifacts import ArtifactStore, codec_artifact_name
from ugvedge.config import ROLES
from ugvedge.stats import quantile
from ugvedge_cli import load_options as lo
from ugvedge_cli.bench import app
from ugvedge_cli.common import fail, settings_from, write_json
from ugvedge_cli.stack import Launcher, StackError, global_options


def _edge_counters(admin: str) -> dict[str, float]:
    """Totals from the edge's /metrics: batch sizes and how slots were processed."""
    import httpx

    text = httpx.get(f"{admin}/metrics", timeout=10.0).text
    vals: dict[str, float] = {}
    for line in text.splitlines():
        if line.startswith("#") or " " not in line:
            continue
        name, value = line.rsplit(" ", 1)
        if name.startswith("ugvedge_edge_"):
            vals[name] = vals.get(name, 0.0) + float(value)
    return vals


def _hist_mean(vals: dict[str, float], name: str) -> float | None:
    """Mean of a Prometheus histogram/summary from its ``_sum`` and ``_count``."""
    n = vals.get(f"{name}_count", 0.0)
    return vals[f"{name}_sum"] / n if n else None


def _sum(vals: dict[str, float], prefix: str) -> int:
    return int(sum(v for k, v in vals.items() if k.startswith(prefix)))


def _have_real_models(models_dir: Path, settings: Any) -> bool:
    store = ArtifactStore(models_dir)
    names = [*settings.edge.policy_artifacts.values()]
    names += [codec_artifact_name(settings, r) for r in ROLES]
    return all(store.has(n) for n in names)


def _run_load(
    target: str,
    admin: str,
    *,
    pairs: int,
    rate: float,
    duration: float,
    warmup: float,
    clients: int,
    seed: int,
    aligned: bool,
    settings: Any,
    edge_pid: int | None,
    client_nice: int,
) -> dict[str, Any]:
    spec = lo.load_spec(
        settings, target, pairs=pairs, prefix="bench", rate=rate, duration=duration, seed=seed,
        nice=client_nice, source="synthetic", aligned=aligned,
    )  # fmt: skip
    m = measure(spec, clients, admin=admin, warmup_s=warmup, watch={"edge": edge_pid})
    total, lat = m.result, m.latency
    counters = _edge_counters(admin)
    batch_mean = _hist_mean(counters, "ugvedge_edge_batch_size")
    inf_s = _hist_mean(counters, "ugvedge_edge_inference_seconds")
    slots = 'ugvedge_edge_slots_processed_total{path="'
    result: dict[str, Any] = {
        "pairs": pairs,
        "rate_hz": rate,
        "duration_s": duration,
        **lo.frame_counts(total),
        "slot_latency_ms_p50": lo.ms(lat["p50_s"]),
        "slot_latency_ms_p99": lo.ms(lat["p99_s"]),
        "slot_latency_ms_p90": lo.ms(lat["p90_s"]),
        "slot_latency_ms_max": lo.ms(lat["max_s"]),
        "slot_latency_ms_mean": lo.ms(lat["mean_s"]),
        "slots_measured": lat["count"],
        "measured_window_s": m.measured_s,
        "throughput_fps": round(total.frames_answered / duration, 1),
        "throughput_fps_measured_window": round(2 * lat["count"] / m.measured_s, 1),
        "client_rtt_ms_p50": lo.ms(quantile(total.rtt_s, 0.5)),
        "client_rtt_ms_p99": lo.ms(quantile(total.rtt_s, 0.99)),
        "client_send_lag_ms_p99": lo.ms(quantile(total.send_lag_s, 0.99)) or 0.0,
        "batch_size_mean": None if batch_mean is None else round(batch_mean, 2),
        # whole run, warm-up included: the three policies' forwards + commands per batch
        "inference_ms_per_batch_mean": None if inf_s is None else round(1e3 * inf_s, 3),
        "edge_cpu_percent": m.cpu_percent["edge"],
        "edge_slots_complete": _sum(counters, slots + 'complete"'),
        "edge_slots_deadline": _sum(counters, slots + 'deadline"'),
        "edge_slots_superseded": _sum(counters, slots + 'superseded"'),
        "edge_frames_late": _sum(counters, "ugvedge_edge_frames_late_total"),
        "edge_frames_rejected": _sum(counters, "ugvedge_edge_frames_rejected_total"),
        "client_cpu_percent": m.client_cpu_percent,
        "join_failures": total.join_failures,
        "stream_errors": total.stream_errors[:10],
        "client_processes": m.clients,
        "client_nice": client_nice,
        "phase": "aligned" if aligned else "random",
    }
    result["target_met"] = bool(
        total.frames_lost == 0
        and result["slot_latency_ms_p99"] is not None
        and result["slot_latency_ms_p99"] <= 20.0
    )
    return result


@app.command("edge")
def bench_edge(
    ctx: typer.Context,
    pairs: Annotated[int, typer.Option("--pairs", min=1, help="UGV pairs (2 streams each)")] = 200,
    rate: lo.Rate = lo.RATE,
    duration: lo.Duration = lo.DURATION,
    warmup: lo.Warmup = lo.WARMUP,
    json_path: Annotated[
        str | None, typer.Option("--json", help="write the result here (- = stdout)")
    ] = None,
    target: Annotated[
        str | None, typer.Option("--target", help="host:port of a running edge")
    ] = None,
    admin: Annotated[
        str | None, typer.Option("--admin", help="admin URL of --target's edge")
    ] = None,
    unbatched: Annotated[bool, typer.Option("--unbatched", help="one slot per forward")] = False,
    compare: Annotated[bool, typer.Option("--compare", help="batched, then unbatched")] = False,
    clients: lo.Clients = lo.CLIENTS,
    aligned: Annotated[
        bool, typer.Option("--aligned", help="all pairs tick at the same instant")
    ] = False,
    strategy: Annotated[str, typer.Option("--strategy", help="k strategy the edge runs")] = "drl",
    models_dir: Annotated[
        Path | None, typer.Option("--models-dir", help="artifacts to serve")
    ] = None,
    seed: lo.Seed = 0,
    client_nice: lo.ClientNice = lo.CLIENT_NICE,
    edge_set: Annotated[
        list[str] | None,
        typer.Option(
            "--edge-set", help="setting for the started edge, e.g. edge.batch_window_ms=1"
        ),
    ] = None,
) -> None:
    """Edge load test: frames sent/answered/lost, in-edge slot latency p50/p99, throughput."""
    edge_set = edge_set or []
    settings = settings_from(ctx)
    logging.getLogger("httpx").setLevel(logging.WARNING)
    if warmup >= duration:
        fail("--warmup must be shorter than --duration")
    load = functools.partial(
        _run_load, pairs=pairs, rate=rate, duration=duration, warmup=warmup, clients=clients,
        seed=seed, aligned=aligned, settings=settings, client_nice=client_nice,
    )  # fmt: skip
    if target is not None:
        if admin is None:
            fail("--target needs --admin (the edge's admin URL) to read its slot latency")
        if compare or unbatched:
            fail("--compare/--unbatched start their own edge; drop --target")
        res = load(target, admin.rstrip("/"), edge_pid=None)
        res["mode"] = "external"
        _report(res, json_path)
        return

    modes = [False, True] if compare else [unbatched]
    results: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="ugvedge-bench-edge-") as tmp:
        work = Path(tmp)
        mdir = models_dir or settings.paths.models_dir
        trained = _have_real_models(mdir, settings)
        if not trained:
            if models_dir is not None:
                fail(f"{models_dir} lacks the edge's artifacts (codecs, pi1..pi3)")
            from edge_service.stand_in import build_stand_in_models

            mdir = work / "models"
            build_stand_in_models(mdir, settings, seed=seed)
        globals_ = global_options(log_level="WARNING")
        for item in edge_set:
            globals_ += ["--set", item]
        for ub in modes:
            name = "edge-unbatched" if ub else "edge"
            argv = ["--models-dir", str(mdir), "--db", str(work / "bench.sqlite3")]
            argv += ["--strategy", strategy, *(["--unbatched"] if ub else [])]
            with Launcher(settings, work, globals_=globals_) as launcher:
                try:
                    _, info = launcher.start_edge(name, argv, free_ports=True)
                except StackError as exc:
                    fail(str(exc))
                res = load(
                    f"127.0.0.1:{info['grpc_port']}",
                    f"http://127.0.0.1:{info['admin_port']}",
                    edge_pid=info["pid"],
                )
            res["mode"] = "unbatched" if ub else "batched"
            res["strategy"] = strategy
            res["policies_trained"] = trained
            res["models"] = (
                "shipped artifacts"
                if trained
                else (
                    "stand-ins: untrained PPO (served shapes, SB3 default MlpPolicy) "
                    "+ synthetic codec"
                )
            )
            res["edge_settings"] = edge_set
            res["cpus"] = os.cpu_count()
            res["loadavg_1m"] = round(os.getloadavg()[0], 2)
            results[res["mode"]] = res
            typer.echo(_line(res), err=True)
    if compare:
        out = dict(results["batched"])
        out["unbatched"] = results["unbatched"]
        b, u = results["batched"], results["unbatched"]
        if b["slot_latency_ms_p99"] and u["slot_latency_ms_p99"]:
            out["p99_speedup_batched_vs_unbatched"] = round(
                u["slot_latency_ms_p99"] / b["slot_latency_ms_p99"], 2
            )
        if b["edge_cpu_percent"] and u["edge_cpu_percent"]:
            out["cpu_ratio_unbatched_vs_batched"] = round(
                u["edge_cpu_percent"] / b["edge_cpu_percent"], 2
            )
        _report(out, json_path, echo=False)
    else:
        _report(next(iter(results.values())), json_path, echo=False)


def _line(r: dict[str, Any]) -> str:
    return (
        f"[{r.get('mode')}] pairs={r['pairs']} sent={r['frames_sent']} "
        f"answered={r['frames_answered']} lost={r['frames_lost']} "
        f"p50={r['slot_latency_ms_p50']}ms p99={r['slot_latency_ms_p99']}ms "
        f"fps={r['throughput_fps']} cpu={r['edge_cpu_percent']}% "
        f"batch={r['batch_size_mean']}"
    )


def _report(res: dict[str, Any], json_path: str | None, echo: bool = True) -> None:
    if echo:
        typer.echo(_line(res), err=True)
    write_json(res, json_path)
    if json_path is None:
        typer.echo(json.dumps(res, indent=2))
