"""`ugvedge up`: the whole local stack as child processes, the same commands compose runs.

world (one per pair), edge, proxy, then two UGV clients per pair once those are healthy; the
front UGVs run the episodes (seeds split over the pairs) and exit; progress and per-episode
results come from the edge's admin API; the summary is GET /v1/stats plus the proxy's bit
counters. Ctrl-C / SIGTERM stops every child (process groups). Each run gets its own directory
under runs/up/ (child logs, the edge's SQLite file, summary.json).
"""

from __future__ import annotations

import json
import logging
import signal
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import typer

from ugvedge_cli import stack
from ugvedge_cli.common import fail, settings_from, write_json
from ugvedge_cli.stack import (
    Launcher,
    StackError,
    StackOptions,
    global_options,
    missing_artifacts,
    prepare_stand_in_models,
    service_commands,
)

log = logging.getLogger("ugvedge.up")
# the stack launcher's helpers under the names bench/slot.py imports from here
ugvedge_argv, _flatten, _merge = stack.ugvedge_argv, stack.flatten_settings, stack.merge_settings

STAND_IN_BANNER = (
    "STAND-IN RUN: {names} are NOT trained artifacts (untrained PPO / synthetic codec bases / "
    "untrained encoders). The commands they produce mean nothing; success rates of this run say "
    "nothing about ugvedge. Use it to exercise the processes only."
)


def up(
    ctx: typer.Context,
    pairs: int = typer.Option(1, "--pairs", min=1, help="UGV pairs run at once"),
    episodes: int = typer.Option(5, "--episodes", min=1, help="episodes in all (split over pairs)"),
    strategy: str | None = typer.Option(
        None, "--strategy", help="k strategy: drl, fixed:K, random, greedy, full (edge default)"
    ),
    json_path: str | None = typer.Option(None, "--json", help="write the summary here (- = out)"),
    keep_running: bool = typer.Option(
        False, "--keep-running", help="leave the stack up for REST queries; Ctrl-C ends it"
    ),
    preset: str | None = typer.Option(
        None, "--lidar-preset", help="LiDAR preset for the world (e.g. tiny for a quick check)"
    ),
    scan: str | None = typer.Option(
        None, "--scan", help="grpc (World.Scan) or shm (own rays); default service.ugv_scan_source"
    ),
    seed_start: int | None = typer.Option(None, "--seed-start", help="first seed"),
    realtime: bool = typer.Option(
        False, "--realtime", help="worlds pace slots at wall-clock speed (default: lock-step)"
    ),
    allow_stand_ins: bool = typer.Option(
        False,
        "--allow-stand-ins",
        help="RUN WITHOUT TRAINED MODELS: untrained policies/encoders, synthetic codecs, "
        "labelled as such everywhere. For exercising the processes only.",
    ),
    timeout_s: float = typer.Option(0, "--timeout", min=0, help="give up after this (0 = never)"),
) -> None:
    """Run world, edge, proxy and two UGV clients per pair; print a summary from /v1/stats."""
    s = settings_from(ctx, sim={"lidar_preset": preset}, service={"ugv_scan_source": scan})
    try:
        s.sim.preset()
    except ValueError as exc:
        fail(str(exc))
    if strategy is not None:
        from edge_service.strategies import StrategyError, strategy_from_settings

        try:
            strategy_from_settings(strategy, s)
        except StrategyError as exc:
            fail(f"--strategy: {exc}")
    if episodes < pairs:
        fail(f"--episodes ({episodes}) must be >= --pairs ({pairs})")
    try:
        service_commands(StackOptions(pairs=pairs, episodes=episodes,
                                      scan=s.service.ugv_scan_source))  # fmt: skip
    except ValueError as exc:
        fail(str(exc))
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run_dir = Path(s.paths.runs_dir) / "up" / stamp

    missing = missing_artifacts(s)
    stand_ins: list[str] = []
    root_obj = ctx.find_root().obj or {}
    overrides = dict(root_obj.get("overrides", {}))
    extra: dict[str, Any] = {"paths": {"db_path": str(run_dir / "edge.sqlite3")}}
    if preset:
        extra["sim"] = {"lidar_preset": preset}
    if scan:
        extra.setdefault("service", {})["ugv_scan_source"] = scan
    if missing:
        lines = "\n".join(f"  - {name}: {why}" for name, why in missing.items())
        if not allow_stand_ins:
            fail(
                f"trained artifacts missing in {s.paths.models_dir}/ (models/manifest.json):\n"
                f"{lines}\nTrain them (`ugvedge train all`), or run the processes with stand-ins "
                "(meaningless results) via --allow-stand-ins."
            )
        run_dir.mkdir(parents=True, exist_ok=True)
        stand_ins = prepare_stand_in_models(s, run_dir / "stand_in_models")
        extra["paths"]["models_dir"] = str(run_dir / "stand_in_models")
        typer.secho(STAND_IN_BANNER.format(names=", ".join(stand_ins)), fg="yellow", err=True)

    opts = StackOptions(
        pairs=pairs,
        episodes=episodes,
        seed_start=seed_start,
        strategy=strategy,
        scan=s.service.ugv_scan_source,
        allow_untrained_encoder=any(n.startswith("encoder_") for n in stand_ins),
        realtime=realtime,
    )
    try:
        cmds = service_commands(opts)
    except ValueError as exc:
        fail(str(exc))
    level = ctx.find_root().params.get("log_level")
    globals_ = global_options(
        overrides,
        extra,
        log_level=str(level) if level and str(level).upper() != "INFO" else None,
        config_file=root_obj.get("config_file"),
    )

    run_dir.mkdir(parents=True, exist_ok=True)
    sup = Launcher(s, run_dir / "logs", globals_=globals_)
    prev_term = signal.signal(signal.SIGTERM, _raise_interrupt)
    t0 = time.time()
    result: dict[str, Any] | None = None
    try:
        _start_servers(sup, cmds, timeout_s or 180.0)
        for name, argv in cmds.items():
            if name.startswith("ugv-"):
                sup.start_service(name, argv)
        fronts = {n for n in cmds if n.startswith("ugv-front")}
        episodes_seen = _follow(sup, s, fronts, episodes, t0, timeout_s)
        result = _summary(s, opts, episodes_seen, stand_ins, run_dir, time.time() - t0)
        _print_summary(result)
        write_json(result, str(run_dir / "summary.json"))
        write_json(result, json_path)
        if keep_running:
            typer.echo(
                f"stack is up: admin http://{s.service.host}:{s.service.admin_port}/v1/stats "
                "(OpenAPI at /docs); Ctrl-C to stop",
                err=True,
            )
            while not sup.failed(allowed_exit=fronts):
                time.sleep(0.5)
            sup.check_children(fronts)
    except StackError as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        typer.echo("\nstopping the stack ...", err=True)
        if result is None:
            sup.stop_all()
            raise typer.Exit(130) from None
    finally:
        sup.stop_all()
        signal.signal(signal.SIGTERM, prev_term)
        typer.echo(f"stack stopped; logs in {run_dir}/logs", err=True)
    if result is not None and stand_ins:
        typer.secho(STAND_IN_BANNER.format(names=", ".join(stand_ins)), fg="yellow", err=True)


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _start_servers(sup: Launcher, cmds: dict[str, list[str]], timeout_s: float) -> None:
    servers = [n for n in cmds if not n.startswith("ugv-")]
    for name in servers:
        sup.start_service(name, cmds[name])
    typer.echo(f"starting {', '.join(servers)} ... (waiting for health)", err=True)
    sup.wait_healthy(servers, timeout_s=timeout_s)
    typer.echo("world, edge and proxy healthy; starting the UGV clients", err=True)


def _get_json(url: str, timeout_s: float = 5.0) -> Any:
    with urllib.request.urlopen(url, timeout=timeout_s) as resp:  # noqa: S310 - local URL
        return json.loads(resp.read())


def _follow(sup, s, fronts: set[str], total: int, t0: float, timeout_s: float) -> list[dict]:
    """Per-episode lines and a progress bar until every front UGV finished its episodes."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    base = f"http://127.0.0.1:{s.service.admin_port}"
    seen: dict[int, dict] = {}
    console = Console(stderr=True)
    with Progress(
        TextColumn("episodes"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        console=console, transient=False,
    ) as bar:  # fmt: skip
        task = bar.add_task("episodes", total=total)
        while True:
            try:
                eps = _get_json(f"{base}/v1/episodes?limit=1000")["episodes"]
            except (urllib.error.URLError, OSError, ValueError, KeyError):
                eps = []
            for e in sorted(eps, key=lambda e: e["id"]):
                if e["id"] in seen:
                    continue
                seen[e["id"]] = e
                bar.console.print(_episode_line(len(seen), total, e))
                bar.update(task, completed=len(seen))
            done = all(sup.get(n).exited for n in fronts)
            sup.check_children(fronts)
            if done and len(seen) >= total:
                break
            if done:  # fronts exited: wait for the store flush to show the last episodes
                time.sleep(0.5)
                if time.time() - t0 > 5 and _settled(base, len(seen)):
                    break
            if timeout_s and time.time() - t0 > timeout_s:
                fail(f"episodes not done after {timeout_s:.0f} s ({len(seen)}/{total})")
            time.sleep(0.5)
    return [seen[i] for i in sorted(seen)]


def _settled(base: str, n: int) -> bool:
    try:
        return len(_get_json(f"{base}/v1/episodes?limit=1000")["episodes"]) <= n
    except (urllib.error.URLError, OSError, ValueError, KeyError):
        return True


def _episode_line(i: int, total: int, e: dict) -> str:
    kf, kr, tu = e.get("mean_k_front"), e.get("mean_k_rear"), e.get("mean_t_up_s")
    return (
        f"ep {i}/{total} {e['pair_id']} seed {e['seed']}: {e['outcome']}/{e['reason']} "
        f"{e['slots']} slots, k {_f(kf, '.0f')}/{_f(kr, '.0f')}, "
        f"T_up {_f(tu * 1e3 if tu is not None else None, '.1f')} ms"
    )


def _f(v: float | None, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


def _proxy_bits(s) -> dict[str, dict[str, float | None]]:
    """Per role: frames forwarded, bits, bits per frame (= per slot per UGV), from the proxy."""
    from prometheus_client.parser import text_string_to_metric_families

    url = f"http://127.0.0.1:{s.service.proxy_metrics_port}/metrics"
    try:
        with urllib.request.urlopen(url, timeout=5.0) as resp:  # noqa: S310 - local URL
            text = resp.read().decode()
    except (urllib.error.URLError, OSError):
        return {}
    frames: dict[str, float] = {}
    bits: dict[str, float] = {}
    for fam in text_string_to_metric_families(text):
        for smp in fam.samples:
            role = smp.labels.get("role")
            if smp.name == "ugvedge_proxy_frames_forwarded_total" and role:
                frames[role] = smp.value
            elif smp.name == "ugvedge_proxy_forwarded_bytes_total" and role:
                bits[role] = 8 * smp.value  # the proxy counts bytes (Prometheus' base unit)
    return {
        r: {"frames": frames[r], "bits": bits.get(r, 0.0),
            "bits_per_slot": bits.get(r, 0.0) / frames[r] if frames[r] else None}
        for r in frames
    }  # fmt: skip


def _summary(s, opts: StackOptions, eps: list[dict], stand_ins, run_dir: Path, wall_s: float):
    stats = _get_json(f"http://127.0.0.1:{s.service.admin_port}/v1/stats")
    health = _get_json(f"http://127.0.0.1:{s.service.admin_port}/healthz")
    return {
        "pairs": opts.pairs,
        "episodes_requested": opts.episodes,
        "strategy": opts.strategy or s.edge.default_strategy,
        "lidar_preset": s.sim.lidar_preset,
        "scan": opts.scan,
        "stand_ins": stand_ins,
        "policies_trained": health.get("policies_trained"),
        "policy_versions": health.get("policy_versions"),
        "stats": stats,
        "uplink": _proxy_bits(s),
        "episodes": eps,
        "run_dir": str(run_dir),
        "wall_s": round(wall_s, 1),
    }


def _print_summary(r: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    st = r["stats"]
    t = Table(title=f"ugvedge up: {r['pairs']} pair(s), strategy {r['strategy']}")
    t.add_column("metric")
    t.add_column("value", justify="right")
    ci = st.get("success_rate_ci95") or (None, None)
    sr = st.get("success_rate")
    t.add_row("episodes", str(st["episodes"]))
    t.add_row(
        "success rate",
        "-" if sr is None else f"{sr:.0%} (95% CI {ci[0]:.0%}-{ci[1]:.0%})",
    )
    if st.get("failure_reasons"):
        t.add_row("failures", ", ".join(f"{k}: {v}" for k, v in st["failure_reasons"].items()))
    for role in ("front", "rear"):
        k = st["k"].get(role, {})
        t.add_row(f"k {role} mean (p50/p95)",
                  f"{_f(k.get('mean'), '.1f')} ({k.get('p50')}/{k.get('p95')})")  # fmt: skip
    tu = st["t_up_s"]
    t.add_row("T_up mean / p95", f"{_f(_ms(tu.get('mean')))} / {_f(_ms(tu.get('p95')))} ms")
    for role, u in sorted(r["uplink"].items()):
        t.add_row(f"bits per slot {role}", _f(u.get("bits_per_slot"), ".0f"))
    fr = st["frames"]
    t.add_row("frames late / invalid / dropped late",
              f"{fr['late']} / {fr['invalid']} / {fr['dropped_late']}")  # fmt: skip
    t.add_row("policies", "TRAINED" if r["policies_trained"] else "UNTRAINED (stand-ins)")
    t.add_row("wall time", f"{r['wall_s']} s")
    Console().print(t)


def _ms(v: float | None) -> float | None:
    return None if v is None else v * 1e3
