"""`ugvedge bench edge`: load-test one edge server with N pairs of real gRPC clients.

Starts the real `ugvedge edge` process on loopback (or uses `--target`/`--admin`), drives N pairs
from worker processes at `--rate` Hz and reads the slot latency measured *inside* the edge (both
frames in -> both downlinks written) from its `/v1/latency` endpoint over the measured window.
Without trained artifacts the edge serves stand-in models (untrained PPO of the served shapes,
codec bases fitted on synthetic latents) from a temp dir: the cost is the same, and the JSON
says so (`"policies_trained": false`). `--compare` runs batched and then unbatched inference.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from ugvedge_cli.bench import app
from ugvedge_cli.common import fail, settings_from, write_json


def _pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    return float(np.percentile(np.asarray(values), q * 100, method="inverted_cdf"))


def _ms(v: float | None) -> float | None:
    return None if v is None else round(v * 1000.0, 3)


def _cpu_seconds(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _get_json(url: str) -> dict[str, Any]:
    import httpx

    r = httpx.get(url, timeout=10.0)
    r.raise_for_status()
    return dict(r.json())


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
    from ugvedge.artifacts import ArtifactStore

    store = ArtifactStore(models_dir)
    names = [*settings.edge.policy_artifacts.values()]
    names += [
        settings.edge.codec_artifact.format(codec=settings.codec.codec, role=r)
        for r in ("front", "rear")
    ]
    return all(store.has(n) for n in names)


class _EdgeProcess:
    """`ugvedge edge` as a child process on free loopback ports."""

    def __init__(
        self, workdir: Path, models_dir: Path, unbatched: bool, strategy: str, extra_set: list[str]
    ) -> None:
        self.ready = workdir / "ready.json"
        self.ready.unlink(missing_ok=True)
        cmd = [sys.executable, "-m", "ugvedge_cli.main", "--log-level", "WARNING"]
        for s in extra_set:
            cmd += ["--set", s]
        cmd += [
            "edge",
            "--host",
            "127.0.0.1",
            "--port",
            "0",
            "--admin-port",
            "0",
            "--models-dir",
            str(models_dir),
            "--db",
            str(workdir / "bench.sqlite3"),
            "--strategy",
            strategy,
            "--ready-file",
            str(self.ready),
        ]
        if unbatched:
            cmd.append("--unbatched")
        self.log = open(workdir / ("edge-unbatched.log" if unbatched else "edge.log"), "w")  # noqa: SIM115
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT)

    def wait_ready(self, timeout: float = 120.0) -> dict[str, Any]:
        t_end = time.time() + timeout
        while time.time() < t_end:
            if self.ready.exists():
                return dict(json.loads(self.ready.read_text()))
            if self.proc.poll() is not None:
                break
            time.sleep(0.1)
        self.stop()
        fail(f"edge did not start (exit {self.proc.poll()}); see {self.log.name}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()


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
    prefix: str,
    client_nice: int = 0,
) -> dict[str, Any]:
    from edge_service.loadgen import LoadResult, LoadSpec, run_worker

    ctx = mp.get_context("spawn")  # no gRPC object exists in this process yet
    out = ctx.Queue()
    pair_ids = [f"{prefix}-{i:04d}" for i in range(pairs)]
    start_at = time.time() + 3.0 + pairs * 0.006
    procs = []
    for c in range(clients):
        ids = pair_ids[c::clients]
        if not ids:
            continue
        spec = LoadSpec(
            target=target,
            pair_ids=ids,
            rate_hz=rate,
            duration_s=duration,
            start_at=start_at,
            seed=seed * 1000 + c,
            k_min=settings.codec.k_min,
            k_max=settings.codec.k_max,
            dtype=settings.codec.dtype,
            aligned=aligned,
            max_message_bytes=settings.service.max_message_bytes,
            nice=client_nice,
        )
        p = ctx.Process(target=run_worker, args=(spec.__dict__, out), daemon=True)
        p.start()
        procs.append(p)
    # measured window: [start + warmup, start + duration] (+ one slot for the last answers)
    time.sleep(max(0.0, start_at + warmup - time.time()))
    seq0 = _get_json(f"{admin}/v1/latency")["seq"]
    cpu0, t_cpu0 = (_cpu_seconds(edge_pid) if edge_pid else None), time.time()
    ccpu0 = [_cpu_seconds(p.pid) for p in procs if p.pid]
    time.sleep(max(0.0, start_at + duration + 2.0 / rate - time.time()))
    lat = _get_json(f"{admin}/v1/latency?after_seq={seq0}")
    cpu1, t_cpu1 = (_cpu_seconds(edge_pid) if edge_pid else None), time.time()
    ccpu1 = [_cpu_seconds(p.pid) for p in procs if p.pid]
    client_cpu = sum((b or 0.0) - (a or 0.0) for a, b in zip(ccpu0, ccpu1, strict=False))
    counters = _edge_counters(admin)
    batch_mean = _hist_mean(counters, "ugvedge_edge_batch_size")
    inf_s = _hist_mean(counters, "ugvedge_edge_inference_seconds")
    total = LoadResult()
    for _ in procs:
        total.merge(LoadResult(**out.get(timeout=duration + 120)))
    for p in procs:
        p.join(30)
    measured_s = max(1e-9, duration - warmup)
    lost = total.frames_sent - total.frames_answered
    result: dict[str, Any] = {
        "pairs": pairs,
        "rate_hz": rate,
        "duration_s": duration,
        "frames_sent": total.frames_sent,
        "frames_answered": total.frames_answered,
        "frames_lost": lost,
        "slot_latency_ms_p50": _ms(lat["p50_s"]),
        "slot_latency_ms_p99": _ms(lat["p99_s"]),
        "slot_latency_ms_p90": _ms(lat["p90_s"]),
        "slot_latency_ms_max": _ms(lat["max_s"]),
        "slot_latency_ms_mean": _ms(lat["mean_s"]),
        "slots_measured": lat["count"],
        "measured_window_s": measured_s,
        "throughput_fps": round(total.frames_answered / duration, 1),
        "throughput_fps_measured_window": round(2 * lat["count"] / measured_s, 1),
        "client_rtt_ms_p50": _ms(_pct(total.rtt_s, 0.5)),
        "client_rtt_ms_p99": _ms(_pct(total.rtt_s, 0.99)),
        "client_send_lag_ms_p99": _ms(_pct(total.send_lag_s, 0.99)) if total.send_lag_s else 0.0,
        "batch_size_mean": None if batch_mean is None else round(batch_mean, 2),
        # whole run, warm-up included: the three policies' forwards + commands per batch
        "inference_ms_per_batch_mean": None if inf_s is None else round(1e3 * inf_s, 3),
        "edge_cpu_percent": (
            round(100 * (cpu1 - cpu0) / (t_cpu1 - t_cpu0), 1)
            if cpu0 is not None and cpu1 is not None
            else None
        ),
        "edge_slots_complete": _sum(counters, 'ugvedge_edge_slots_processed_total{path="complete"'),
        "edge_slots_deadline": _sum(counters, 'ugvedge_edge_slots_processed_total{path="deadline"'),
        "edge_slots_superseded": _sum(
            counters, 'ugvedge_edge_slots_processed_total{path="superseded"'
        ),
        "edge_frames_late": _sum(counters, "ugvedge_edge_frames_late_total"),
        "edge_frames_rejected": _sum(counters, "ugvedge_edge_frames_rejected_total"),
        "client_cpu_percent": round(100 * client_cpu / (t_cpu1 - t_cpu0), 1),
        "join_failures": total.join_failures,
        "stream_errors": total.stream_errors[:10],
        "client_processes": len(procs),
        "client_nice": client_nice,
        "phase": "aligned" if aligned else "random",
    }
    result["target_met"] = bool(
        lost == 0
        and result["slot_latency_ms_p99"] is not None
        and result["slot_latency_ms_p99"] <= 20.0
    )
    return result


@app.command("edge")
def bench_edge(
    ctx: typer.Context,
    pairs: Annotated[int, typer.Option("--pairs", min=1, help="UGV pairs (2 streams each)")] = 200,
    rate: Annotated[
        float, typer.Option("--rate", min=0.1, help="frames per second per UGV")
    ] = 10.0,
    duration: Annotated[float, typer.Option("--duration", min=1.0, help="seconds of load")] = 10.0,
    warmup: Annotated[float, typer.Option("--warmup", min=0.0, help="seconds not measured")] = 2.0,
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
    clients: Annotated[int, typer.Option("--clients", min=1, help="load-generator processes")] = 2,
    aligned: Annotated[
        bool, typer.Option("--aligned", help="all pairs tick at the same instant")
    ] = False,
    strategy: Annotated[str, typer.Option("--strategy", help="k strategy the edge runs")] = "drl",
    models_dir: Annotated[
        Path | None, typer.Option("--models-dir", help="artifacts to serve")
    ] = None,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    client_nice: Annotated[
        int,
        typer.Option(
            "--client-nice",
            min=0,
            max=19,
            help="niceness of the load-generator processes (they share the edge's cores)",
        ),
    ] = 19,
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
    if target is not None:
        if admin is None:
            fail("--target needs --admin (the edge's admin URL) to read its slot latency")
        if compare or unbatched:
            fail("--compare/--unbatched start their own edge; drop --target")
        res = _run_load(
            target,
            admin.rstrip("/"),
            pairs=pairs,
            rate=rate,
            duration=duration,
            warmup=warmup,
            clients=clients,
            seed=seed,
            aligned=aligned,
            settings=settings,
            edge_pid=None,
            prefix="bench",
            client_nice=client_nice,
        )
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
        for ub in modes:
            edge = _EdgeProcess(work, mdir, ub, strategy, edge_set)
            try:
                info = edge.wait_ready()
                res = _run_load(
                    f"127.0.0.1:{info['grpc_port']}",
                    f"http://127.0.0.1:{info['admin_port']}",
                    pairs=pairs,
                    rate=rate,
                    duration=duration,
                    warmup=warmup,
                    clients=clients,
                    seed=seed,
                    aligned=aligned,
                    settings=settings,
                    edge_pid=info["pid"],
                    prefix="bench",
                    client_nice=client_nice,
                )
            finally:
                edge.stop()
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
