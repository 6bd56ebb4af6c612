"""What `ugvedge bench edge` and `ugvedge loadtest` share: their load options (defaults from
``ugv_client.loadgen.DEFAULTS``), the load spec built from the settings, the figures of a run."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from ugv_client.loadgen import DEFAULTS, LoadResult, LoadSpec
from ugv_client.loadgen.driver import start_time
from ugvedge.artifacts import ArtifactStore, codec_artifact_name
from ugvedge.config import ROLES, Settings
from ugvedge.stats import quantiles

Rate = Annotated[float, typer.Option("--rate", min=0.1, help="frames per second per UGV")]
Duration = Annotated[float, typer.Option("--duration", min=1.0, help="seconds of load")]
Warmup = Annotated[float, typer.Option("--warmup", min=0.0, help="seconds not measured")]
Clients = Annotated[int, typer.Option("--clients", min=1, help="load-generator processes")]
ClientNice = Annotated[
    int,
    typer.Option(
        "--client-nice",
        min=0,
        max=19,
        help="niceness of the load-generator processes (they share the edge's cores)",
    ),
]
Seed = Annotated[int, typer.Option("--seed")]

RATE, DURATION, WARMUP = DEFAULTS.rate_hz, DEFAULTS.duration_s, DEFAULTS.warmup_s
CLIENTS, CLIENT_NICE = DEFAULTS.clients, DEFAULTS.client_nice


def load_spec(
    settings: Settings,
    target: str,
    *,
    pairs: int,
    prefix: str,
    rate: float,
    duration: float,
    seed: int,
    nice: int,
    **kw: Any,
) -> LoadSpec:
    """``pairs`` pairs named ``<prefix>-0000``.. at the codec settings of ``settings``."""
    return LoadSpec(
        target=target,
        pair_ids=[f"{prefix}-{i:04d}" for i in range(pairs)],
        rate_hz=rate,
        duration_s=duration,
        start_at=start_time(pairs),
        seed=seed,
        k_min=settings.codec.k_min,
        k_max=settings.codec.k_max,
        dtype=settings.codec.dtype,
        max_message_bytes=settings.service.max_message_bytes,
        nice=nice,
        **kw,
    )


def codec_paths(settings: Settings, models_dir: str | Path) -> dict[str, str]:
    """Role -> the codec basis file the edge serves from ``models_dir``."""
    store = ArtifactStore(models_dir)
    return {r: str(store.path(codec_artifact_name(settings, r))) for r in ROLES}


def ms(v: float | None) -> float | None:
    """Seconds -> milliseconds, rounded to the microsecond."""
    return None if v is None else round(v * 1e3, 3)


def rtt_ms(result: LoadResult, qs: tuple[float, ...] = (0.5, 0.95, 0.99)) -> dict[str, Any]:
    """``{"rtt_ms_p50": ...}``: the round trips' nearest-rank percentiles in ms."""
    return {f"rtt_ms_{k}": v for k, v in quantiles(result.rtt_s, qs, scale=1e3).items()}


def frame_counts(result: LoadResult) -> dict[str, int]:
    return {
        "frames_sent": result.frames_sent,
        "frames_answered": result.frames_answered,
        "frames_lost": result.frames_lost,
    }
