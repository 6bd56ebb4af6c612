"""`ugvedge bench edge`: load-test the edge with N pairs of real gRPC clients, the edge on its own
core(s), the bare gRPC echo floor measured in the same invocation, optionally N replicas behind
the proxy's router.

What one invocation does (each step with its own processes, stopped before the next):

1. **Pinning.** The edge process(es) and the load-generator processes run on disjoint CPU sets
   (``os.sched_setaffinity``: a child inherits the affinity of the thread that starts it, so
   every thread of it runs there): ``--edge-cpus`` (default core 0; with ``--replicas N`` one
   core each, 0..N-1, when the machine has more than N cores, else all on core 0),
   ``--client-cpus`` (default: every other core this process may use). The affinity in force is
   read back from every thread of every process during the measured window and reported. A CPU
   that does not exist here, overlapping edge and client sets, or a machine with one core refuse
   with exit 2; with no CPU option on a one-core machine (or ``--no-pin``) nothing is pinned and
   the JSON says so (``pinned: false``, ``pin_note``).
2. **Echo floor** (skip with ``--no-echo``): the bare grpc.aio echo server
   (``ugvedge_cli/bench/echo.py``: one Downlink per UplinkFrame, nothing else) in place of each
   edge, pinned as the edge, under the same load generator (same pairs, rate, duration, seed,
   processes, pinning, router if any): the client round trip the gRPC traffic alone costs.
3. **Edge run(s)**: the real `ugvedge edge` (stack launcher; or ``--target``/``--admin``),
   N pairs of the load generator's synthetic source (ugv_client/loadgen) from ``--clients``
   worker processes at ``--rate`` Hz; the slot latency measured *inside* the edge (both frames
   in -> both downlinks written) from its ``/v1/latency`` over the window after ``--warmup``.
   ``--compare`` runs batched and then unbatched inference.

``--replicas N`` (or ``--router`` with one) starts N edges, each pinned, and the real proxy
(`ugvedge proxy --edge-target ...` per replica, pinned to ``--router-cpus``, default the client
cores) in front of them: the load goes through its router (rendezvous hashing by pair, health
probes), with the emulated uplink's hold and loss off (``channel.bandwidth_hz=1e15``, ``loss_prob
0``, ``proxy_spin_s 0``), so what is added is the router's forwarding. The echo floor then runs
as N echo servers behind the same router.

Without trained artifacts the edge serves stand-in models (untrained PPO of the served shapes,
codec bases fitted on synthetic latents) from a temp dir: the cost is the same, and the JSON says
so (``"policies_trained": false``).

JSON keys (times in ms; ``--compare`` nests the unbatched run under ``unbatched``):

- load: ``pairs``, ``rate_hz``, ``duration_s``, ``frames_sent``, ``frames_answered``,
  ``frames_lost``, ``client_rtt_ms_p50``/``_p99`` (frame written -> its downlink, every frame of
  the run), ``client_send_lag_ms_p99``, ``client_cpu_percent``, ``client_processes``,
  ``client_nice``, ``join_failures``, ``stream_errors``, ``phase``, ``target_met`` (0 lost and
  in-edge p99 <= 20 ms; routed: on every replica)
- in-edge: ``slot_latency_ms_p50``/``_p90``/``_p99``/``_max``/``_mean``, ``slots_measured``,
  ``measured_window_s``, ``throughput_fps``, ``throughput_fps_measured_window``,
  ``batch_size_mean``, ``inference_ms_per_batch_mean``, ``edge_cpu_percent``,
  ``edge_slots_complete``/``_deadline``/``_superseded``, ``edge_frames_late``,
  ``edge_frames_rejected`` (routed: the slot latency percentiles are the worst replica's, the
  mean count-weighted, counters and CPU summed over the replicas)
- pinning: ``pinned``, ``pin_note``, ``edge_cpus_requested``, ``edge_cpus`` (read back: the
  union over every thread of the edge process(es)), ``edge_cpus_by_process``,
  ``client_cpus_requested``, ``client_cpus`` (read back from the load-generator processes),
  ``client_cpus_by_process``; routed also ``router_cpus_requested``, ``router_cpus``
- echo floor: ``echo_rtt_ms_p50``, ``echo_rtt_ms_p99``, ``rtt_vs_echo_p99_ratio`` (the edge's
  ``client_rtt_ms_p99`` / ``echo_rtt_ms_p99``), ``rtt_vs_echo_p50_ratio``, and ``echo``: its
  frames, round trips, send lag, server CPU (``server_cpu_percent``, summed over the echo
  servers), client CPU, the CPUs read back (``server_cpus``, ``client_cpus``; routed
  ``router_cpus``, ``router_cpu_percent``)
- replicas: ``replicas``, ``routed``; routed also ``router_cpu_percent``,
  ``router_evicted_calls`` (calls the router ended because a replica left its healthy set) and
  ``per_replica``: for each replica ``name``, ``target``, ``pairs_placed`` (rendezvous hashing of
  the pair ids), ``pairs_seen`` (the edge's own pairs gauge), ``cpus_requested``, ``cpus``, its
  in-edge keys as above and ``target_met``
- run: ``mode``, ``strategy``, ``policies_trained``, ``models``, ``edge_settings``, ``cpus``
  (``os.cpu_count()``), ``loadavg_1m``; ``--compare`` adds ``p99_speedup_batched_vs_unbatched``
  and ``cpu_ratio_unbatched_vs_batched``
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import typer

from ugv_client.loadgen import ClientGroup, LoadResult, LoadSpec, measure
from ugv_client.loadgen.driver import get_json
from ugv_client.loadgen.procstat import cpu_seconds
from ugvedge.artifacts import ArtifactStore, codec_artifact_name
from ugvedge.config import ROLES
from ugvedge.stats import quantile
from ugvedge_cli import load_options as lo
from ugvedge_cli.bench import app
from ugvedge_cli.bench.echo import start_echo
from ugvedge_cli.common import exit_cleanly_on_sigterm, fail, settings_from, write_json
from ugvedge_cli.stack import Launcher, StackError, global_options

TARGET_P99_MS = 20.0

# The proxy as a pure router: no emulated hold (T_up of a 10 kbit frame at -30 dB: 70 ps), no
# loss, no polling tail.
ROUTER_SETTINGS = ("channel.bandwidth_hz=1e15", "channel.loss_prob=0", "service.proxy_spin_s=0")


# -- pinning --------------------------------------------------------------------------------------
class PinError(ValueError):
    """A CPU request that cannot be honoured (the message says why)."""


def parse_cpus(text: str, option: str = "--edge-cpus") -> frozenset[int]:
    """``"0"``, ``"0,2"``, ``"1-3"``, ``"0-1,3"`` -> the CPU numbers; PinError otherwise."""
    cpus: set[int] = set()
    for part in text.replace(" ", "").split(","):
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m:
            raise PinError(
                f"{option} {text!r} is not a CPU list (e.g. 0, 0,2 or 1-3: numbers, commas, ranges)"
            )
        lo_, hi = int(m.group(1)), int(m.group(2) or m.group(1))
        if hi < lo_:
            raise PinError(f"{option} {text!r}: range {part} runs backwards")
        cpus.update(range(lo_, hi + 1))
    return frozenset(cpus)


def format_cpus(cpus: Sequence[int] | frozenset[int] | set[int]) -> str:
    """{0, 1, 2, 5} -> "0-2,5"."""
    runs: list[list[int]] = []
    for c in sorted(cpus):
        if runs and runs[-1][1] == c - 1:
            runs[-1][1] = c
        else:
            runs.append([c, c])
    return ",".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


@dataclass(frozen=True)
class Pinning:
    """Which CPUs each process of the benchmark runs on (``None``: not pinned)."""

    edges: tuple[frozenset[int] | None, ...]  # one per replica
    clients: frozenset[int] | None
    router: frozenset[int] | None = None
    note: str | None = None  # why nothing is pinned

    @property
    def enabled(self) -> bool:
        return self.clients is not None or any(e is not None for e in self.edges)

    def edge_union(self) -> list[int] | None:
        sets = [e for e in self.edges if e is not None]
        return sorted(frozenset().union(*sets)) if sets else None


def plan_pinning(
    available: set[int] | frozenset[int],
    *,
    edge_cpus: Sequence[str] = (),
    client_cpus: str | None = None,
    router_cpus: str | None = None,
    replicas: int = 1,
    routed: bool = False,
    no_pin: bool = False,
    external_edge: bool = False,
) -> Pinning:
    """The CPU sets of a run from the options; PinError for a request that cannot be run.

    ``available``: the CPUs this process may use (``os.sched_getaffinity(0)``). ``edge_cpus``:
    none (defaults), one list (every replica on it) or one per replica."""
    explicit = bool(edge_cpus) or client_cpus is not None or router_cpus is not None
    here = format_cpus(available)
    if no_pin:
        if explicit:
            raise PinError(
                "--no-pin and --edge-cpus/--client-cpus/--router-cpus exclude each other"
            )
        return Pinning((None,) * replicas, None, None, note="--no-pin: nothing pinned")
    if router_cpus is not None and not routed:
        raise PinError("--router-cpus pins the router: it needs --replicas 2 or more, or --router")
    if external_edge:
        if edge_cpus:
            raise PinError(
                "--edge-cpus pins the edges this command starts; with --target pin that edge "
                "yourself (taskset -c CPUS ugvedge edge ...)"
            )
        if client_cpus is None:
            return Pinning((None,), None, note="--target without --client-cpus: nothing pinned")
    if len(available) < 2:
        if explicit:
            raise PinError(
                f"cannot pin: this process may run on one CPU only ({here}); the edge and the "
                "load generators need separate cores (drop the CPU options to run unpinned)"
            )
        return Pinning((None,) * replicas, None, note=f"one CPU ({here}): nothing pinned")

    def checked(text: str, option: str) -> frozenset[int]:
        cpus = parse_cpus(text, option)
        missing = sorted(cpus - set(available))
        if missing:
            raise PinError(
                f"{option} {text}: CPU {format_cpus(missing)} does not exist here (CPUs this "
                f"process may use: {here})"
            )
        return cpus

    cores = sorted(available)
    edges: tuple[frozenset[int] | None, ...]
    if external_edge:
        edges = (None,)
    elif not edge_cpus:
        if replicas < len(cores):
            edges = tuple(frozenset({cores[i]}) for i in range(replicas))
        else:
            edges = (frozenset({cores[0]}),) * replicas
    elif len(edge_cpus) in (1, replicas):
        sets = [checked(t, "--edge-cpus") for t in edge_cpus]
        edges = tuple(sets) if len(sets) == replicas else (sets[0],) * replicas
    else:
        raise PinError(
            f"--edge-cpus given {len(edge_cpus)} times for {replicas} replicas: give it once "
            "(every replica on that list) or once per replica"
        )
    edge_all = frozenset().union(*[e for e in edges if e is not None])
    if client_cpus is not None:
        clients = checked(client_cpus, "--client-cpus")
    else:
        clients = frozenset(available) - edge_all
        if not clients:
            raise PinError(
                f"no CPU left for the load generators: the edges take {format_cpus(edge_all)} "
                f"of {here}; give --client-cpus or fewer edge CPUs"
            )
    both = clients & edge_all
    if both:
        raise PinError(
            f"--client-cpus {format_cpus(clients)} and the edge CPUs {format_cpus(edge_all)} "
            f"share CPU {format_cpus(both)}: the point is separate cores (--no-pin runs "
            "everything unpinned)"
        )
    router = None
    if routed:
        router = checked(router_cpus, "--router-cpus") if router_cpus is not None else clients
    return Pinning(edges, clients, router)


@contextlib.contextmanager
def pinned(cpus: frozenset[int] | None) -> Iterator[None]:
    """Run the calling thread on ``cpus`` inside the block (processes it starts there inherit
    them), then restore its affinity. ``None``: no change."""
    if cpus is None:
        yield
        return
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, cpus)
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


def affinity(pid: int | None) -> list[int] | None:
    """The CPUs the threads of ``pid`` may run on (union over /proc/<pid>/task); None if the
    process is gone."""
    if not pid:
        return None
    cpus: set[int] = set()
    try:
        tids = [int(t.name) for t in Path(f"/proc/{pid}/task").iterdir()]
    except OSError:
        return None
    for tid in tids:
        with contextlib.suppress(OSError):
            cpus |= os.sched_getaffinity(tid)
    return sorted(cpus) or None


def spawned_children() -> list[int]:
    """The multiprocessing-spawned child processes of this process (the load generator's
    workers): /proc entries whose parent is this process and whose command is spawn_main."""
    me, out = os.getpid(), []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if ppid == me and b"spawn_main" in (d / "cmdline").read_bytes():
                out.append(int(d.name))
        except (OSError, IndexError, ValueError):
            continue
    return sorted(out)


# -- the processes of one run ---------------------------------------------------------------------
@dataclass
class Server:
    """An edge, an echo server or the router, as started for one run."""

    name: str
    pid: int
    grpc: str  # host:port
    admin: str | None = None  # edge: admin URL; router: its /metrics base URL
    cpus: frozenset[int] | None = None  # requested


def _start_servers(
    launcher: Launcher,
    kind: str,
    names: list[str],
    pin: Pinning,
    edge_argv: Callable[[int], list[str]] | None = None,
) -> list[Server]:
    out = []
    for i, name in enumerate(names):
        cpus = pin.edges[i]
        with pinned(cpus):
            if kind == "echo":
                try:
                    _, info = start_echo(launcher, name)
                except RuntimeError as exc:
                    raise StackError(str(exc)) from exc
                admin = None
            else:
                assert edge_argv is not None
                _, info = launcher.start_edge(name, edge_argv(i), free_ports=True)
                admin = f"http://127.0.0.1:{info['admin_port']}"
        out.append(Server(name, int(info["pid"]), f"127.0.0.1:{info['grpc_port']}", admin, cpus))
    return out


_SERVING = re.compile(r"proxy: serving on \S+?:(\d+) -> edge .*?(?:metrics on :(\d+))?; Ctrl-C")


def _start_router(
    launcher: Launcher, name: str, upstream: list[Server], cpus: frozenset[int] | None
) -> Server:
    """The real `ugvedge proxy` on free ports, routing over ``upstream``, holds and loss off."""
    argv = [*launcher.prog, *launcher.globals]
    for item in ROUTER_SETTINGS:
        argv += ["--set", item]
    argv += ["proxy", "--host", "127.0.0.1", "--port", "0", "--metrics-port", "0"]
    for s in upstream:
        argv += ["--edge-target", s.grpc]
    with pinned(cpus):
        child = launcher.start(name, argv)
    m = launcher.wait_ready(
        child,
        lambda: _SERVING.search(child.log_path.read_text(errors="replace")),
        60.0,
        StackError,
        what="start serving",
    )
    metrics = f"http://127.0.0.1:{m.group(2)}" if m.group(2) else None
    return Server(name, child.proc.pid, f"127.0.0.1:{m.group(1)}", metrics, cpus)


class _Window:
    """``measure``'s sleep, which also takes, at the measured window's start and end, what
    ``measure`` itself does not: every replica's ``/v1/latency`` (it reads one admin URL) and
    the affinity of every process of the run (once the load runs, so every thread exists)."""

    def __init__(
        self,
        spec: LoadSpec,
        warmup_s: float,
        *,
        admins: Sequence[str] = (),
        pids: dict[str, int | None] | None = None,
        client_pids: Callable[[], list[int]] = spawned_children,
    ) -> None:
        self.t_start = spec.start_at + warmup_s
        self.t_end = spec.start_at + spec.duration_s + 2.0 / spec.rate_hz  # as measure's end
        self.admins = list(admins)
        self.pids = dict(pids or {})
        self.client_pids = client_pids
        self.seq0: list[int] | None = None
        self.latency: list[dict[str, Any]] | None = None
        self.affinity: dict[str, list[int] | None] | None = None
        self.client_affinity: dict[str, list[int] | None] = {}

    def __call__(self, seconds: float) -> None:
        time.sleep(seconds)
        self.poll()

    def poll(self) -> None:
        now = time.time()
        if now >= self.t_start and self.seq0 is None:
            self.seq0 = [int(get_json(f"{a}/v1/latency")["seq"]) for a in self.admins]
            self.affinity = {n: affinity(p) for n, p in self.pids.items()}
            self.client_affinity = {str(p): affinity(p) for p in self.client_pids()}
        if now >= self.t_end and self.latency is None and self.seq0 is not None:
            self.latency = [
                get_json(f"{a}/v1/latency?after_seq={s}")
                for a, s in zip(self.admins, self.seq0, strict=True)
            ]

    def finish(self) -> None:
        """After the run: whatever the window did not catch (a run shorter than its polls)."""
        self.poll()
        if self.latency is None and self.seq0 is not None:
            self.t_end = 0.0
            self.poll()


def _union(by_process: dict[str, list[int] | None]) -> list[int] | None:
    sets = [set(v) for v in by_process.values() if v]
    return sorted(set().union(*sets)) if sets else None


# -- figures --------------------------------------------------------------------------------------
def _edge_counters(admin: str) -> dict[str, float]:
    """Totals from a /metrics page: batch sizes and how slots were processed (edge), evicted
    calls (router)."""
    import httpx

    text = httpx.get(f"{admin}/metrics", timeout=10.0).text
    vals: dict[str, float] = {}
    for line in text.splitlines():
        if line.startswith("#") or " " not in line:
            continue
        name, value = line.rsplit(" ", 1)
        if name.startswith(("ugvedge_edge_", "ugvedge_proxy_")):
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


def _ratio(a: float | None, b: float | None) -> float | None:
    return round(a / b, 2) if a and b else None


def _in_edge(lat: dict[str, Any], counters: dict[str, float]) -> dict[str, Any]:
    """The in-edge figures of one edge (or of replicas whose counters are summed)."""
    batch_mean = _hist_mean(counters, "ugvedge_edge_batch_size")
    inf_s = _hist_mean(counters, "ugvedge_edge_inference_seconds")
    slots = 'ugvedge_edge_slots_processed_total{path="'
    return {
        "slot_latency_ms_p50": lo.ms(lat["p50_s"]),
        "slot_latency_ms_p99": lo.ms(lat["p99_s"]),
        "slot_latency_ms_p90": lo.ms(lat["p90_s"]),
        "slot_latency_ms_max": lo.ms(lat["max_s"]),
        "slot_latency_ms_mean": lo.ms(lat["mean_s"]),
        "slots_measured": lat["count"],
        "batch_size_mean": None if batch_mean is None else round(batch_mean, 2),
        # whole run, warm-up included: the three policies' forwards + commands per batch
        "inference_ms_per_batch_mean": None if inf_s is None else round(1e3 * inf_s, 3),
        "edge_slots_complete": _sum(counters, slots + 'complete"'),
        "edge_slots_deadline": _sum(counters, slots + 'deadline"'),
        "edge_slots_superseded": _sum(counters, slots + 'superseded"'),
        "edge_frames_late": _sum(counters, "ugvedge_edge_frames_late_total"),
        "edge_frames_rejected": _sum(counters, "ugvedge_edge_frames_rejected_total"),
    }


def _worst(lats: list[dict[str, Any]]) -> dict[str, Any]:
    """Replicas' /v1/latency summaries as one: percentiles the worst replica's, the mean
    weighted by slot counts."""
    n = sum(x["count"] for x in lats)

    def worst(key: str) -> float | None:
        vals = [x[key] for x in lats if x[key] is not None]
        return max(vals) if vals else None

    mean = sum(x["mean_s"] * x["count"] for x in lats if x["mean_s"] is not None) / n if n else None
    return {
        "count": n,
        "mean_s": mean,
        **{k: worst(k) for k in ("p50_s", "p90_s", "p99_s", "max_s")},
    }


def _met(lost: int, p99_ms: float | None) -> bool:
    return bool(lost == 0 and p99_ms is not None and p99_ms <= TARGET_P99_MS)


def _load_figures(total: LoadResult, duration: float) -> dict[str, Any]:
    return {
        **lo.frame_counts(total),
        "throughput_fps": round(total.frames_answered / duration, 1),
        "client_rtt_ms_p50": lo.ms(quantile(total.rtt_s, 0.5)),
        "client_rtt_ms_p99": lo.ms(quantile(total.rtt_s, 0.99)),
        "client_send_lag_ms_p99": lo.ms(quantile(total.send_lag_s, 0.99)) or 0.0,
        "join_failures": total.join_failures,
        "stream_errors": total.stream_errors[:10],
    }


@dataclass
class _Load:
    """What every run of one invocation shares: the load and the pinning."""

    settings: Any
    pairs: int
    rate: float
    duration: float
    warmup: float
    clients: int
    seed: int
    aligned: bool
    client_nice: int
    pin: Pinning
    extra: dict[str, Any] = field(default_factory=dict)

    def spec(self, target: str) -> LoadSpec:
        return lo.load_spec(
            self.settings, target, pairs=self.pairs, prefix="bench", rate=self.rate,
            duration=self.duration, seed=self.seed, nice=self.client_nice, source="synthetic",
            aligned=self.aligned,
        )  # fmt: skip

    def pin_report(self, window: _Window, servers: list[Server], router: Server | None) -> dict:
        aff = window.affinity or {}
        by_edge = {s.name: aff.get(s.name) for s in servers}
        out: dict[str, Any] = {
            "pinned": self.pin.enabled,
            "pin_note": self.pin.note,
            "edge_cpus_requested": self.pin.edge_union(),
            "edge_cpus": _union(by_edge),
            "edge_cpus_by_process": by_edge,
            "client_cpus_requested": None if self.pin.clients is None else sorted(self.pin.clients),
            "client_cpus": _union(window.client_affinity),
            "client_cpus_by_process": window.client_affinity,
        }
        if router is not None:
            out["router_cpus_requested"] = None if router.cpus is None else sorted(router.cpus)
            out["router_cpus"] = aff.get(router.name)
        return out


def _run_edge(
    load: _Load,
    servers: list[Server],
    router: Server | None,
    placements: dict[str, int] | None,
) -> dict[str, Any]:
    """Drive the load at the edge(s) (through ``router`` if given) and read the figures."""
    spec = load.spec(router.grpc if router else servers[0].grpc)
    admins = [s.admin for s in servers if s.admin]
    pids: dict[str, int | None] = {s.name: s.pid for s in servers if s.pid}
    if router is not None:
        pids[router.name] = router.pid
    window = _Window(spec, load.warmup, admins=admins, pids=pids)
    with pinned(load.pin.clients):
        m = measure(spec, load.clients, admin=admins[0], warmup_s=load.warmup, watch=pids,
                    sleep=window)  # fmt: skip
    window.finish()
    total = m.result
    counters = [_edge_counters(a) for a in admins]
    summed: dict[str, float] = {}
    for c in counters:
        for k, v in c.items():
            summed[k] = summed.get(k, 0.0) + v
    lat = m.latency if router is None else _worst(window.latency or [])
    cpus = [m.cpu_percent.get(s.name) for s in servers]
    result: dict[str, Any] = {
        "pairs": load.pairs,
        "rate_hz": load.rate,
        "duration_s": load.duration,
        **_load_figures(total, load.duration),
        **_in_edge(lat, summed),
        "measured_window_s": m.measured_s,
        "throughput_fps_measured_window": round(2 * lat["count"] / m.measured_s, 1),
        "edge_cpu_percent": (
            None if any(c is None for c in cpus) else round(sum(c for c in cpus if c), 1)
        ),
        "client_cpu_percent": m.client_cpu_percent,
        "client_processes": m.clients,
        "client_nice": load.client_nice,
        "phase": "aligned" if load.aligned else "random",
        **load.pin_report(window, servers, router),
        "replicas": len(servers),
        "routed": router is not None,
    }
    result["target_met"] = _met(total.frames_lost, result["slot_latency_ms_p99"])
    if router is not None:
        rc = _edge_counters(router.admin) if router.admin else {}
        result["router_cpu_percent"] = m.cpu_percent.get(router.name)
        result["router_evicted_calls"] = _sum(rc, "ugvedge_proxy_replica_evicted_calls_total")
        per = []
        for s, c, lt in zip(servers, counters, window.latency or [{}] * len(servers), strict=True):
            fig = _in_edge(lt, c) if lt else {}
            per.append({
                "name": s.name,
                "target": s.grpc,
                "pairs_placed": (placements or {}).get(s.grpc, 0),
                "pairs_seen": int(c.get("ugvedge_edge_pairs", 0)),
                "cpus_requested": None if s.cpus is None else sorted(s.cpus),
                "cpus": (window.affinity or {}).get(s.name),
                **fig,
                "edge_cpu_percent": m.cpu_percent.get(s.name),
            })  # fmt: skip
        # a replica's own target: every lost frame counts against all (the load does not split)
        for p in per:
            p["target_met"] = _met(total.frames_lost, p.get("slot_latency_ms_p99"))
        result["per_replica"] = per
        result["target_met"] = all(p["target_met"] for p in per)
    return result


def _run_echo(load: _Load, servers: list[Server], router: Server | None) -> dict[str, Any]:
    """The echo floor: the same load generator, pairs and pinning against the echo server(s)."""
    spec = load.spec(router.grpc if router else servers[0].grpc)
    pids: dict[str, int | None] = {s.name: s.pid for s in servers}
    if router is not None:
        pids[router.name] = router.pid
    with pinned(load.pin.clients):
        group = ClientGroup(spec, load.clients)
        window = _Window(spec, load.warmup, pids=pids,
                         client_pids=lambda: [p.pid for p in group.procs if p.pid])  # fmt: skip
        time.sleep(max(0.0, window.t_start - time.time()))
        window.poll()
        cpu0 = {n: cpu_seconds(p) if p else None for n, p in pids.items()}
        c0, t0 = group.cpu_seconds(), time.time()
        time.sleep(max(0.0, window.t_end - time.time()))
        cpu1 = {n: cpu_seconds(p) if p else None for n, p in pids.items()}
        c1, t1 = group.cpu_seconds(), time.time()
        total = group.collect(load.duration + 120)
    dt = max(1e-9, t1 - t0)

    def pct(name: str) -> float | None:
        a, b = cpu0.get(name), cpu1.get(name)
        return None if a is None or b is None else round(100 * (b - a) / dt, 1)

    server_cpu = [pct(s.name) for s in servers]
    aff = window.affinity or {}
    out: dict[str, Any] = {
        **lo.frame_counts(total),
        "rtt_ms_p50": lo.ms(quantile(total.rtt_s, 0.5)),
        "rtt_ms_p99": lo.ms(quantile(total.rtt_s, 0.99)),
        "send_lag_ms_p99": lo.ms(quantile(total.send_lag_s, 0.99)) or 0.0,
        "server_cpu_percent": (
            None
            if any(c is None for c in server_cpu)
            else round(sum(c or 0 for c in server_cpu), 1)
        ),
        "client_cpu_percent": round(100 * (c1 - c0) / dt, 1),
        "servers": len(servers),
        "server_cpus": _union({s.name: aff.get(s.name) for s in servers}),
        "client_cpus": _union(window.client_affinity),
        "join_failures": total.join_failures,
        "stream_errors": total.stream_errors[:10],
    }
    if router is not None:
        out["router_cpus"] = aff.get(router.name)
        out["router_cpu_percent"] = pct(router.name)
    return out


def _names(base: str, n: int) -> list[str]:
    return [base] if n == 1 else [f"{base}-{i}" for i in range(n)]


def _placements(pairs: int, targets: list[str]) -> dict[str, int]:
    """How many of the benchmark's pairs the router's rendezvous hashing gives each target."""
    from uplink_proxy.router import rendezvous

    out = dict.fromkeys(targets, 0)
    for i in range(pairs):
        out[rendezvous(f"bench-{i:04d}", targets)] += 1
    return out


def _echo_floor(load: _Load, work: Path, globals_: list[str], routed: bool) -> dict[str, Any]:
    n = len(load.pin.edges)
    with Launcher(load.settings, work / "echo", globals_=globals_) as launcher:
        servers = _start_servers(launcher, "echo", _names("echo", n), load.pin)
        router = _start_router(launcher, "router", servers, load.pin.router) if routed else None
        return _run_echo(load, servers, router)


CpuList = Annotated[
    list[str] | None,
    typer.Option(
        "--edge-cpus",
        help="CPUs of the edge, e.g. 0, 0,2 or 2-3 (default: core 0; with --replicas N one core "
        "each when there are more than N, else all on core 0); repeat once per replica to give "
        "each its own",
    ),
]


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
    edge_cpus: CpuList = None,
    client_cpus: Annotated[
        str | None,
        typer.Option(
            "--client-cpus", help="CPUs of the load generators (default: every other core)"
        ),
    ] = None,
    router_cpus: Annotated[
        str | None,
        typer.Option("--router-cpus", help="CPUs of the router (default: the client CPUs)"),
    ] = None,
    no_pin: Annotated[
        bool, typer.Option("--no-pin", help="pin nothing (edge and load share every core)")
    ] = False,
    replicas: Annotated[
        int,
        typer.Option(
            "--replicas", min=1, help="edge processes behind the proxy's router (2+: routed)"
        ),
    ] = 1,
    router: Annotated[
        bool, typer.Option("--router", help="through the router even with one replica")
    ] = False,
    echo: Annotated[
        bool, typer.Option("--echo/--no-echo", help="measure the bare gRPC echo floor first")
    ] = True,
) -> None:
    """Edge load test, the edge and the load generators on separate cores, with the bare gRPC
    echo floor of the same load measured first and optionally N replicas behind the proxy's
    router: frames sent/answered/lost, in-edge slot latency, client round trip against the
    echo's.

    JSON keys. Load: pairs, rate_hz, duration_s, frames_sent, frames_answered, frames_lost,
    client_rtt_ms_p50/_p99, client_send_lag_ms_p99, client_cpu_percent, client_processes,
    client_nice, join_failures, stream_errors, phase, target_met (0 lost, in-edge p99 <= 20 ms).

    In-edge: slot_latency_ms_p50/_p90/_p99/_max/_mean, slots_measured, measured_window_s,
    throughput_fps(_measured_window), batch_size_mean, inference_ms_per_batch_mean,
    edge_cpu_percent, edge_slots_complete/_deadline/_superseded, edge_frames_late/_rejected.

    Pinning: pinned, pin_note, edge_cpus_requested, edge_cpus (read back from every thread of
    the edge processes), edge_cpus_by_process, client_cpus_requested, client_cpus (read back
    from the load generators), client_cpus_by_process, router_cpus(_requested) when routed.

    Echo floor: echo_rtt_ms_p50, echo_rtt_ms_p99, rtt_vs_echo_p50_ratio, rtt_vs_echo_p99_ratio
    (client_rtt_ms_p99 / echo_rtt_ms_p99), echo (its frames, round trips, server and client
    CPU and CPUs).

    Replicas: replicas, routed, router_cpu_percent, router_evicted_calls, per_replica (name,
    target, pairs_placed, pairs_seen, cpus_requested, cpus, its in-edge keys, target_met);
    routed, the top-level latency percentiles are the worst replica's.

    Run: mode, strategy, policies_trained, models, edge_settings, cpus, loadavg_1m; --compare
    nests the unbatched run under unbatched. Details: ugvedge_cli/bench/edge.py, docs/EDGE.md
    "Benchmark"."""
    exit_cleanly_on_sigterm(ctx)  # a killed benchmark stops its edges and load generators
    edge_set = edge_set or []
    settings = settings_from(ctx)
    logging.getLogger("httpx").setLevel(logging.WARNING)
    if warmup >= duration:
        fail("--warmup must be shorter than --duration")
    routed = replicas > 1 or router
    if target is not None:
        if admin is None:
            fail("--target needs --admin (the edge's admin URL) to read its slot latency")
        if compare or unbatched:
            fail("--compare/--unbatched start their own edge; drop --target")
        if routed:
            fail("--replicas/--router start their own edges and router; drop --target")
    try:
        pin = plan_pinning(
            os.sched_getaffinity(0), edge_cpus=edge_cpus or (), client_cpus=client_cpus,
            router_cpus=router_cpus, replicas=replicas, routed=routed, no_pin=no_pin,
            external_edge=target is not None,
        )  # fmt: skip
    except PinError as exc:
        fail(str(exc))
    if pin.note:
        typer.echo(f"bench edge: {pin.note}", err=True)
    load = _Load(settings, pairs, rate, duration, warmup, clients, seed, aligned, client_nice, pin)
    if target is not None:
        ext = Server("edge", 0, target, (admin or "").rstrip("/"))
        res = _run_edge(load, [ext], None, None)
        res["mode"] = "external"
        _add_floor(res, None)
        res["echo_note"] = "no echo floor with --target (its server would not run beside the edge)"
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
        floor: dict[str, Any] | None = None
        if echo:
            try:
                floor = _echo_floor(load, work, globals_, routed)
            except StackError as exc:
                fail(str(exc))
            typer.echo(
                f"[echo] pairs={pairs} sent={floor['frames_sent']} lost={floor['frames_lost']} "
                f"rtt p50={floor['rtt_ms_p50']}ms p99={floor['rtt_ms_p99']}ms "
                f"cpu={floor['server_cpu_percent']}%",
                err=True,
            )
        for ub in modes:
            base = "edge-unbatched" if ub else "edge"
            names = _names(base, replicas)

            def argv(i: int, ub: bool = ub, names: list[str] = names) -> list[str]:
                a = ["--models-dir", str(mdir), "--db", str(work / f"bench-{names[i]}.sqlite3")]
                return a + ["--strategy", strategy, *(["--unbatched"] if ub else [])]

            with Launcher(settings, work, globals_=globals_) as launcher:
                try:
                    servers = _start_servers(launcher, "edge", names, pin, argv)
                    rt = None
                    if routed:
                        rt = _start_router(launcher, f"router-{base}", servers, pin.router)
                    placements = _placements(pairs, [s.grpc for s in servers]) if rt else None
                    res = _run_edge(load, servers, rt, placements)
                except StackError as exc:
                    fail(str(exc))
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
            _add_floor(res, floor)
            results[res["mode"]] = res
            typer.echo(_line(res), err=True)
    if compare:
        out = dict(results["batched"])
        out["unbatched"] = results["unbatched"]
        b, u = results["batched"], results["unbatched"]
        sp = _ratio(u["slot_latency_ms_p99"], b["slot_latency_ms_p99"])
        if sp is not None:
            out["p99_speedup_batched_vs_unbatched"] = sp
        cr = _ratio(u["edge_cpu_percent"], b["edge_cpu_percent"])
        if cr is not None:
            out["cpu_ratio_unbatched_vs_batched"] = cr
        _report(out, json_path, echo=False)
    else:
        _report(next(iter(results.values())), json_path, echo=False)


def _add_floor(res: dict[str, Any], floor: dict[str, Any] | None) -> None:
    if floor is None:
        res["echo_rtt_ms_p50"] = res["echo_rtt_ms_p99"] = None
        res["rtt_vs_echo_p50_ratio"] = res["rtt_vs_echo_p99_ratio"] = None
        res["echo"] = None
        return
    res["echo_rtt_ms_p50"] = floor["rtt_ms_p50"]
    res["echo_rtt_ms_p99"] = floor["rtt_ms_p99"]
    res["rtt_vs_echo_p50_ratio"] = _ratio(res["client_rtt_ms_p50"], floor["rtt_ms_p50"])
    res["rtt_vs_echo_p99_ratio"] = _ratio(res["client_rtt_ms_p99"], floor["rtt_ms_p99"])
    res["echo"] = floor


def _line(r: dict[str, Any]) -> str:
    mode = str(r.get("mode"))
    if r.get("routed"):
        mode += f" x{r['replicas']} routed"
    echo = f" rtt/echo p99={r['rtt_vs_echo_p99_ratio']}" if r.get("rtt_vs_echo_p99_ratio") else ""
    return (
        f"[{mode}] pairs={r['pairs']} sent={r['frames_sent']} "
        f"answered={r['frames_answered']} lost={r['frames_lost']} "
        f"p50={r['slot_latency_ms_p50']}ms p99={r['slot_latency_ms_p99']}ms "
        f"fps={r['throughput_fps']} cpu={r['edge_cpu_percent']}% "
        f"batch={r['batch_size_mean']} edge_cpus={r.get('edge_cpus')} "
        f"client_cpus={r.get('client_cpus')}{echo}"
    )


def _report(res: dict[str, Any], json_path: str | None, echo: bool = True) -> None:
    if echo:
        typer.echo(_line(res), err=True)
    write_json(res, json_path)
    if json_path is None:
        typer.echo(json.dumps(res, indent=2))
