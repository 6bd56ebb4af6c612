"""Admin REST API (FastAPI), served by uvicorn inside the edge's own event loop.

It reads the same in-memory state as the gRPC side (no locks needed: one loop) and the SQLite
store (flushed first, queried in a worker thread). Routes: /healthz, /v1/stats, /v1/pairs,
/v1/pairs/{id}, /v1/episodes, PUT /v1/pairs/{id}/strategy (bearer token), /v1/latency (the
edge-internal slot latency the load benchmark reads), /metrics (Prometheus). OpenAPI at /docs.

The OpenAPI schema is the contract: every status a route answers is listed with its body model
(422 always in FastAPI's validation-error shape, other errors as ``ErrorBody``), and every
parameter is constrained there exactly as the server checks it, so a client generated from the
schema (or schemathesis, tests/edge_service/test_admin_contract.py) never sends a request the
schema allows and the server refuses.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from fastapi import Depends, FastAPI, HTTPException, Path, Query, Request, Response
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel, Field, create_model

from edge_service.episode_schema import Episode  # derived from store.EpisodeRecord
from edge_service.fleet import FleetPairs
from edge_service.service import EdgeService
from edge_service.sessions import PAIR_ID_RE
from edge_service.store import episode_dict
from edge_service.strategies import StrategyError
from ugvedge import __version__

log = logging.getLogger(__name__)

# module level: the route annotations are strings (postponed), FastAPI resolves them here
_bearer = HTTPBearer(auto_error=False)
PairId = Annotated[str, Path(pattern=PAIR_ID_RE.pattern, description="pair id")]
STRATEGY_MAX_LEN = 32


# -- response models ---------------------------------------------------------------------------
class ErrorBody(BaseModel):
    """Every error other than a 422: what went wrong, for a person to read."""

    detail: str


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


class EpisodeList(BaseModel):
    episodes: list[Episode]


class StrategyIn(BaseModel):
    """The body of ``PUT /v1/pairs/{id}/strategy``; each app narrows ``strategy`` to its own k
    range with ``strategy_body`` (the pattern depends on settings.codec.k_min/k_max)."""

    strategy: str = Field(min_length=1, max_length=STRATEGY_MAX_LEN)


class Latency(BaseModel):
    seq: int = Field(description="slots measured so far; pass as after_seq for a window")
    count: int
    truncated: bool
    mean_s: float | None
    p50_s: float | None
    p90_s: float | None
    p99_s: float | None
    max_s: float | None


# -- request parameters ------------------------------------------------------------------------
def int_range_pattern(lo: int, hi: int) -> str:
    """A regex alternation matching exactly the decimal integers lo..hi (0 <= lo <= hi), written
    without sign or leading zeros: the ``K`` of ``fixed:K`` in the schema."""
    if not 0 <= lo <= hi:
        raise ValueError(f"need 0 <= lo <= hi, got {lo}..{hi}")
    parts: list[str] = []
    for width in range(len(str(lo)), len(str(hi)) + 1):
        a = max(lo, 10 ** (width - 1) if width > 1 else 0)
        b = min(hi, 10**width - 1)
        parts += _same_width(str(a), str(b))
    return "|".join(parts)


def _same_width(a: str, b: str) -> list[str]:
    """Alternatives matching every digit string from ``a`` to ``b`` (same width, a <= b)."""
    if a == b:
        return [a]
    if len(a) == 1:
        return [f"[{a}-{b}]"]
    if a[0] == b[0]:
        return [a[0] + p for p in _same_width(a[1:], b[1:])]
    rest = len(a) - 1
    low_full, high_full = a[1:] == "0" * rest, b[1:] == "9" * rest
    out: list[str] = []
    if not low_full:  # a[0] followed by a[1:]..99..9
        out += [a[0] + p for p in _same_width(a[1:], "9" * rest)]
    first = int(a[0]) + (0 if low_full else 1)
    last = int(b[0]) - (0 if high_full else 1)
    if first <= last:  # whole blocks: any digits after the first
        lead = str(first) if first == last else f"[{first}-{last}]"
        out.append(lead + "[0-9]" * rest)
    if not high_full:  # b[0] followed by 00..0..b[1:]
        out += [b[0] + p for p in _same_width("0" * rest, b[1:])]
    return out


def strategy_pattern(k_min: int, k_max: int) -> str:
    """The regex of the k strategy specs the admin API takes: the canonical spelling (lower
    case, no spaces, decimals with at most a two-digit exponent) of what
    ``edge_service.strategies.parse_strategy`` accepts with this k range. ``fixed:K`` is held to
    k_min..k_max, ``budget:MS[:KMIN]`` to MS > 0 and KMIN in k_min..k_max here, as the parser
    holds them, and no number can overflow, so every string the schema allows is a strategy the
    edge takes; the spec the edge reports back (``PairView.strategy``) matches it too unless the
    edge prints its number with a three-digit exponent (tests/edge_service/test_admin_contract.py
    checks both)."""
    exp = r"([eE][-+]?[0-9]{1,2})?"
    number = rf"-?[0-9]+(\.[0-9]+)?{exp}"
    positive = rf"([0-9]*[1-9][0-9]*(\.[0-9]+)?|[0-9]+\.[0-9]*[1-9][0-9]*){exp}"  # a nonzero digit
    k_range = int_range_pattern(k_min, k_max)
    return (
        rf"^(drl|full|fixed:({k_range})|random(:-?[0-9]+)?"
        rf"|greedy(:{number})?|budget:{positive}(:({k_range}))?)$"
    )


def strategy_body(k_min: int, k_max: int) -> type[StrategyIn]:
    """``StrategyIn`` with ``strategy`` constrained to ``strategy_pattern(k_min, k_max)``."""
    return create_model(
        "StrategyIn",
        __base__=StrategyIn,
        strategy=(
            str,
            Field(
                min_length=1,
                max_length=STRATEGY_MAX_LEN,
                pattern=strategy_pattern(k_min, k_max),
                description=f"drl, full, fixed:K ({k_min} <= K <= {k_max}), random[:SEED], "
                "greedy[:DB], budget:MS[:KMIN] (MS > 0, KMIN in the k range)",
            ),
        ),
    )


def _without_null(schema: dict[str, Any]) -> None:
    """Drop ``null`` from an optional query parameter's schema: a query string cannot carry a
    null (absent is how a client says "no filter"), so the schema must not offer one."""
    schema["anyOf"] = [s for s in schema.get("anyOf", []) if s.get("type") != "null"]


# unix seconds (finite) or an RFC 3339 date-time (a naive one is read as local time)
SinceValue = Annotated[float, Field(allow_inf_nan=False)] | datetime


def _since_seconds(since: float | datetime | None) -> float | None:
    """Epoch seconds of ``since``; a date-time without an offset is UTC. Computed as a
    difference of aware date-times, so any year the schema allows (0001-9999) works, where
    ``datetime.timestamp`` on a naive value goes through local time and fails near year 1."""
    if isinstance(since, datetime):
        aware = since if since.tzinfo is not None else since.replace(tzinfo=UTC)
        return (aware - _EPOCH).total_seconds()
    return since


_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)


def _printable(value: object) -> object:
    """``value`` with every bytes object decoded (undecodable bytes replaced)."""
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, dict):
        return {k: _printable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_printable(v) for v in value]
    return value


def create_admin_app(
    service: EdgeService, admin_token: str, fleet: FleetPairs | None = None
) -> FastAPI:
    """The admin app bound to one running ``EdgeService``; with ``fleet`` (replicas sharing a
    PostgreSQL store) the pair routes answer for every replica's pairs (edge_service/fleet.py)."""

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

    codec = service.settings.codec
    strategy_in = strategy_body(codec.k_min, codec.k_max)
    error = {"model": ErrorBody}
    unauthorized = {
        **error,
        "description": "missing or wrong bearer token",
        "headers": {"WWW-Authenticate": {"schema": {"type": "string", "const": "Bearer"}}},
    }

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
        since: Annotated[
            SinceValue | None,
            Query(
                description="only episodes ended at or after this time: unix seconds or an "
                "RFC 3339 date-time (without an offset: local time)",
                json_schema_extra=_without_null,
            ),
        ] = None,
    ) -> Stats:
        t = _since_seconds(since)
        await service.store.flush()
        data = await asyncio.to_thread(service.store.stats, pair, strategy, t)
        data["filters"] = {"pair": pair, "strategy": strategy, "since": t}
        return Stats.model_validate(data)

    @app.get("/v1/pairs", response_model=PairList)
    async def pairs() -> PairList:
        if fleet is not None:
            views = fleet.views()
        else:
            views = [service.pair_view(p) for _, p in sorted(service.pairs.pairs.items())]
        return PairList.model_validate({"pairs": views})

    @app.get(
        "/v1/pairs/{pair_id}",
        response_model=PairView,
        responses={404: {**error, "description": "no edge sharing this store knows the pair"}},
    )
    async def pair(pair_id: PairId) -> PairView:
        p = service.pairs.pairs.get(pair_id)
        view = fleet.view(pair_id) if fleet is not None else p and service.pair_view(p)
        if view is None:
            raise HTTPException(404, f"unknown pair {pair_id!r}")
        return PairView.model_validate(view)

    async def set_strategy(pair_id: PairId, body: StrategyIn) -> PairView:
        """Switch the pair's k strategy from its next processed slot (an unknown pair is
        created with it, so a strategy can be set before the UGVs join)."""
        try:
            await service.set_strategy(pair_id, body.strategy)
        except StrategyError as exc:  # the parser's own check, behind the schema's pattern
            problem = {"type": "value_error", "loc": ("body", "strategy"), "msg": str(exc)}
            raise RequestValidationError([{**problem, "input": body.strategy}]) from None
        return PairView.model_validate(service.pair_view(service.pairs.pair(pair_id)))

    # the body model is this app's own (its pattern carries the k range); the annotations are
    # strings FastAPI resolves in this module's globals, so the class is set before registering
    set_strategy.__annotations__["body"] = strategy_in
    app.put(
        "/v1/pairs/{pair_id}/strategy",
        response_model=PairView,
        dependencies=[Depends(require_token)],
        responses={
            400: {**error, "description": "the body is not JSON text (e.g. not UTF-8)"},
            401: unauthorized,
            404: {**error, "description": "the path names no route (a pair id with a '/')"},
        },  # 422 (bad pair id, strategy or JSON): FastAPI's validation error, added by FastAPI
    )(set_strategy)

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

    @app.get(
        "/metrics",
        response_class=Response,
        responses={
            200: {
                "description": "Prometheus text exposition format",
                "content": {"text/plain": {"schema": {"type": "string"}}},
            }
        },
    )
    async def metrics() -> Response:
        return Response(generate_latest(service.metrics.registry), media_type=CONTENT_TYPE_LATEST)

    return app
