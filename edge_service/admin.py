"""Admin REST API (FastAPI), served by uvicorn inside the edge's own event loop.

It reads the same in-memory state as the gRPC side (no locks needed: one loop) and the SQLite
store (flushed first, queried in a worker thread). Routes: /healthz, /v1/stats, /v1/pairs,
/v1/pairs/{id}, /v1/episodes, PUT /v1/pairs/{id}/strategy (bearer token), /v1/latency (the
edge-internal slot latency the load benchmark reads), /metrics (Prometheus). OpenAPI at /docs.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from datetime import datetime
from typing import Annotated, Literal

from fastapi import Depends, FastAPI, HTTPException, Path, Query, Request, Response
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel, Field

from edge_service.service import EdgeService
from edge_service.sessions import PAIR_ID_RE
from edge_service.store import episode_dict
from edge_service.strategies import StrategyError
from ugvedge import __version__

log = logging.getLogger(__name__)

# module level: the route annotations are strings (postponed), FastAPI resolves them here
_bearer = HTTPBearer(auto_error=False)
PairId = Annotated[str, Path(pattern=PAIR_ID_RE.pattern, description="pair id")]


# -- response models ---------------------------------------------------------------------------
class Health(BaseModel):
    status: Literal["ok", "draining"]
    version: str
    uptime_s: float
    pairs: int
    sessions: int
    streams: int
    policies_trained: bool
    policy_versions: dict[str, str]
    codecs: dict[str, str] = Field(description="role -> codec_id@version")
    batched: bool


class KStats(BaseModel):
    frames: int
    mean: float | None
    p50: int | None
    p95: int | None
    histogram: dict[str, int] = Field(description="k -> frames (non-zero bins only)")


class TUpStats(BaseModel):
    frames: int = Field(description="frames that carried a proxy stamp")
    mean: float | None = Field(description="seconds")
    p95: float | None = Field(description="seconds, from a log-binned histogram (~26% bins)")


class FrameCounts(BaseModel):
    late: int = Field(description="slots processed without this frame (last latent reused)")
    duplicate: int
    invalid: int
    out_of_order: int
    dropped_late: int = Field(description="frames arriving after their slot was processed")


class Stats(BaseModel):
    episodes: int
    successes: int
    success_rate: float | None
    success_rate_ci95: tuple[float, float] = Field(description="Wilson score interval")
    failure_reasons: dict[str, int]
    aborted: int = Field(description="episodes stored as aborted (a UGV lost mid-episode); "
                         "not in episodes or the success rate")  # fmt: skip
    aborted_reasons: dict[str, int]
    k: dict[str, KStats]
    t_up_s: TUpStats
    frames: FrameCounts
    filters: dict[str, str | float | None]


class RoleView(BaseModel):
    joined: bool
    connected: bool
    last_slot: int | None
    next_k: int | None


class EpisodeProgress(BaseModel):
    slots: int
    mean_k_front: float | None
    mean_k_rear: float | None
    mean_t_up_s: float | None


class PairView(BaseModel):
    pair_id: str
    strategy: str
    roles: dict[str, RoleView]
    last_processed_slot: int | None
    pending_slot: int | None
    counts: dict[str, int]
    episode: EpisodeProgress
    last_seen: float | None


class PairList(BaseModel):
    pairs: list[PairView]


class Episode(BaseModel):
    id: int
    pair_id: str
    seed: int
    strategy: str
    weights: dict[str, float]
    policy_versions: dict[str, str]
    outcome: str
    reason: str
    slots: int
    edge_slots: int
    mean_k_front: float | None
    mean_k_rear: float | None
    mean_t_up_s: float | None
    sim_time_s: float
    started_at: float
    ended_at: float


class EpisodeList(BaseModel):
    episodes: list[Episode]


class StrategyIn(BaseModel):
    strategy: str = Field(
        min_length=1, max_length=32, description="drl, fixed:K, random[:SEED], greedy[:DB], full"
    )


class Latency(BaseModel):
    seq: int = Field(description="slots measured so far; pass as after_seq for a window")
    count: int
    truncated: bool
    mean_s: float | None
    p50_s: float | None
    p90_s: float | None
    p99_s: float | None
    max_s: float | None


def _parse_since(since: str | None) -> float | None:
    if since is None:
        return None
    try:
        return float(since)
    except ValueError:
        pass
    try:
        return datetime.fromisoformat(since).timestamp()
    except ValueError:
        raise HTTPException(
            422, f"since must be unix seconds or an ISO 8601 time, got {since!r}"
        ) from None


def _printable(value: object) -> object:
    """``value`` with every bytes object decoded (undecodable bytes replaced)."""
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, dict):
        return {k: _printable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_printable(v) for v in value]
    return value


def create_admin_app(service: EdgeService, admin_token: str) -> FastAPI:
    """The admin app bound to one running ``EdgeService``."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        log.info("admin API up")
        yield
        log.info("admin API down")

    app = FastAPI(
        title="ugvedge edge admin",
        version=__version__,
        description="Statistics, pairs, episodes and k strategies of one edge server.",
        lifespan=lifespan,
    )

    @app.exception_handler(RequestValidationError)
    async def invalid_request(_request: Request, exc: RequestValidationError) -> JSONResponse:
        """422 with the validation errors. FastAPI's own handler echoes the raw input and
        fails (500) on a body that is not UTF-8 (found by tests/edge_service/test_admin_fuzz.py);
        bytes are shown with their undecodable parts replaced instead."""
        return JSONResponse(
            status_code=422,
            content={"detail": jsonable_encoder(_printable(exc.errors()))},
        )

    def require_token(
        cred: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    ) -> None:
        if cred is None or not hmac.compare_digest(cred.credentials.encode(), admin_token.encode()):
            raise HTTPException(
                401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"}
            )

    @app.get("/healthz", response_model=Health)
    async def healthz() -> Health:
        import time

        return Health(
            status="draining" if service.draining else "ok",
            version=__version__,
            uptime_s=time.time() - service.started_at,
            pairs=len(service.pairs.pairs),
            sessions=len(service.sessions),
            streams=len(service.channels),
            policies_trained=service.policies.trained,
            policy_versions=service.policies.versions,
            codecs={r: f"{c.codec_id}@{c.version}" for r, c in service.codecs.items()},
            batched=service.settings.edge.batched,
        )

    @app.get("/v1/stats", response_model=Stats)
    async def stats(
        pair: Annotated[str | None, Query(max_length=64)] = None,
        strategy: Annotated[str | None, Query(max_length=32)] = None,
        since: Annotated[str | None, Query(description="unix seconds or ISO 8601")] = None,
    ) -> Stats:
        t = _parse_since(since)
        await service.store.flush()
        data = await asyncio.to_thread(service.store.stats, pair, strategy, t)
        data["filters"] = {"pair": pair, "strategy": strategy, "since": t}
        return Stats.model_validate(data)

    @app.get("/v1/pairs", response_model=PairList)
    async def pairs() -> PairList:
        views = [service.pair_view(p) for _, p in sorted(service.pairs.pairs.items())]
        return PairList.model_validate({"pairs": views})

    @app.get("/v1/pairs/{pair_id}", response_model=PairView)
    async def pair(pair_id: PairId) -> PairView:
        p = service.pairs.pairs.get(pair_id)
        if p is None:
            raise HTTPException(404, f"unknown pair {pair_id!r}")
        return PairView.model_validate(service.pair_view(p))

    @app.put(
        "/v1/pairs/{pair_id}/strategy",
        response_model=PairView,
        dependencies=[Depends(require_token)],
        responses={
            401: {"description": "missing or wrong bearer token"},
            422: {"description": "invalid strategy"},
        },
    )
    async def set_strategy(pair_id: PairId, body: StrategyIn) -> PairView:
        try:
            await service.set_strategy(pair_id, body.strategy)
        except StrategyError as exc:
            raise HTTPException(422, str(exc)) from None
        return PairView.model_validate(service.pair_view(service.pairs.pair(pair_id)))

    @app.get("/v1/episodes", response_model=EpisodeList)
    async def episodes(
        pair: Annotated[str | None, Query(max_length=64)] = None,
        limit: Annotated[int, Query(ge=1, le=1000)] = 50,
    ) -> EpisodeList:
        await service.store.flush()
        recs = await asyncio.to_thread(service.store.episodes, pair, limit)
        return EpisodeList.model_validate({"episodes": [episode_dict(r) for r in recs]})

    @app.get("/v1/latency", response_model=Latency)
    async def latency(after_seq: Annotated[int, Query(ge=0)] = 0) -> Latency:
        return Latency.model_validate(service.metrics.latency_ring.summary(after_seq))

    @app.get("/metrics", response_class=Response)
    async def metrics() -> Response:
        return Response(generate_latest(service.metrics.registry), media_type=CONTENT_TYPE_LATEST)

    return app
