"""The edge's state and rules, independent of transport: sessions, frame checks, pairs, episodes.

The gRPC servicer and the admin API are thin adapters over this class; everything runs on one
asyncio loop. A Control stream is bound to a session once, by its metadata
(``ugvedge.frames.StreamBinding``); its checks, when the stream opens, in order:

1. a session token                      -> else UNAUTHENTICATED
2. pair, role and dtype well-formed     -> else INVALID_ARGUMENT
3. token known                          -> else UNAUTHENTICATED
4. token bound to the stream's pair and role
                                        -> else PERMISSION_DENIED
5. codec id/version                     -> else FAILED_PRECONDITION

Then every frame, in order:

1. the stream's session is still the live one of its (pair, role) (no newer Join)
                                        -> else UNAUTHENTICATED
2. slot order: repeat of the last slot  -> dropped and counted as duplicate (no error: a resend)
               older than the last slot -> FAILED_PRECONDITION (counted out_of_order)
3. 1 <= k <= 127, payload length, finite values, goal vector (front: 3 finite floats; rear:
   none), finite stamp                  -> else INVALID_ARGUMENT

A refused stream or frame ends *its* stream with that status (``context.abort``): a gRPC status
is the only precise, standard error a stream can carry, and a client that sent a malformed frame
is out of step anyway. Its session stays valid, so the UGV reopens a stream and goes on with the
next slot; the partner's stream and all other pairs are untouched (the partner's slot is
processed at the deadline with the refused side's last latent).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

import grpc
import numpy as np

from edge_service.inference import Batcher
from edge_service.metrics import EdgeMetrics
from edge_service.pairing import PairCoordinator, PairState, RoleFrame
from edge_service.policies import PolicySet
from edge_service.sessions import Session, SessionRegistry, SlotOrder, valid_pair_id
from edge_service.store import EdgeStore, EpisodeRecord
from edge_service.strategies import KStrategy, initial_k, strategy_from_settings
from edge_service.streams import StreamChannel
from ugvedge.codec import LsaCodec, PrefixCodec
from ugvedge.config import ROLES, Settings
from ugvedge.frames import (
    FrameError,
    StreamBinding,
    decode_frame_latent,
    frame_goal,
    role_from_proto,
)
from ugvedge.v1 import edge_pb2

log = logging.getLogger(__name__)

OUTCOMES = ("success", "failure")


class Rejected(Exception):
    """A request the edge refuses with this gRPC status."""

    def __init__(self, code: grpc.StatusCode, message: str) -> None:
        super().__init__(f"{code.name}: {message}")
        self.code = code
        self.message = message


@dataclass
class JoinResult:
    session: Session
    codec_id: str
    codec_version: str
    initial_k: int  # the k of slot 0 of every episode (ugvedge.slot_rules, rule 5)
    strategy: str
    latent_dim: int


class EdgeService:
    """Sessions, validation, pairs, strategies and episodes of one edge server."""

    def __init__(
        self,
        settings: Settings,
        *,
        codecs: dict[str, LsaCodec | PrefixCodec],
        policies: PolicySet,
        store: EdgeStore,
        metrics: EdgeMetrics | None = None,
    ) -> None:
        missing = [r for r in ROLES if r not in codecs]
        if missing:
            raise ValueError(f"no codec for role(s) {missing}")
        self.settings = settings
        self.codecs = codecs
        self.policies = policies
        self.store = store
        self.metrics = metrics or EdgeMetrics()
        self.metrics.latency_ring.resize(settings.edge.latency_samples)
        self.sessions = SessionRegistry()
        self.started_at = time.time()
        self.draining = False
        self._strategies: dict[str, str] = {}  # per-pair overrides, persisted
        self.default_strategy = self.parse_strategy(settings.edge.default_strategy)
        self.batcher = Batcher(
            policies,
            sim=settings.sim,
            channel=settings.channel,
            window_s=settings.edge.batch_window_ms / 1000.0,
            batched=settings.edge.batched,
            max_batch=settings.edge.max_batch,
            on_done=self._on_done,
            metrics=self.metrics,
        )
        self.pairs = PairCoordinator(
            priors={r: np.asarray(c.mean, dtype=np.float32) for r, c in codecs.items()},
            slot_deadline_s=settings.edge.slot_deadline_s,
            dispatch=self.batcher.submit,
            store=store,
            metrics=self.metrics,
            default_strategy=self._strategy_for_new_pair,
            initial_k=lambda s: initial_k(s, settings.codec.k_initial),
            lost_abort_s=settings.edge.ugv_lost_abort_s,
            on_abort=self._on_abort,
        )
        self.channels: set[StreamChannel] = set()
        self._tasks: set[asyncio.Task[Any]] = set()
        # where a pair is served now, when another replica on the shared store serves it
        # (edge_service/fleet.py sets it): (pair id, this replica's last frame time) -> that
        # replica's name, or None
        self.served_elsewhere: Callable[[str, float | None], Awaitable[str | None]] | None = None

    # -- lifecycle -----------------------------------------------------------------------------
    async def start(self) -> None:
        self.store.start()
        self._strategies = await asyncio.to_thread(self.store.load_strategies)
        for pair_id, spec in self._strategies.items():
            try:
                self.parse_strategy(spec)
            except ValueError:
                log.warning("ignoring stored strategy %r of pair %s", spec, pair_id)
        self.batcher.start()

    async def drain(self, timeout_s: float) -> None:
        """Graceful shutdown: refuse new frames, answer pending slots, tell every UGV to stop."""
        self.draining = True
        for p in list(self.pairs.pairs.values()):
            if p.pending_slot is not None:
                self.pairs.end_episode(p)
        await self.batcher.wait_idle(timeout_s)
        for ch in list(self.channels):
            if ch.session is not None and not ch.closed:
                ch.send_stop("edge shutting down")
            ch.close()

    async def close(self) -> None:
        await self.batcher.stop()
        self.store.close()

    # -- strategies ----------------------------------------------------------------------------
    def parse_strategy(self, spec: str) -> KStrategy:
        return strategy_from_settings(spec, self.settings)

    def _strategy_for_new_pair(self, pair_id: str) -> KStrategy:
        spec = self._strategies.get(pair_id)
        if spec is not None:
            try:
                return self.parse_strategy(spec)
            except ValueError:
                pass
        return self.default_strategy

    async def set_strategy(self, pair_id: str, spec: str) -> KStrategy:
        """Switch a pair's k strategy; the next processed slot uses it. ValueError if bad."""
        if not valid_pair_id(pair_id):
            raise ValueError(f"invalid pair id {pair_id!r}")
        strategy = self.parse_strategy(spec)
        self.pairs.pair(pair_id).strategy = strategy
        self._strategies[pair_id] = strategy.spec
        await self.store.save_strategy(pair_id, strategy.spec)
        log.info("pair %s: k strategy -> %s", pair_id, strategy.spec)
        return strategy

    def adopt_strategy(self, pair_id: str, spec: str) -> None:
        """A strategy stored for ``pair_id`` by another replica sharing the store (the fleet
        sync, edge_service/fleet.py): the pair uses it from its next processed slot, and a pair
        that moves here starts with it. A spec this edge cannot parse is logged and ignored."""
        try:
            strategy = self.parse_strategy(spec)
        except ValueError:
            log.warning("ignoring stored strategy %r of pair %s", spec, pair_id)
            return
        self._strategies[pair_id] = strategy.spec
        p = self.pairs.pairs.get(pair_id)
        if p is not None and p.strategy.spec != strategy.spec:
            p.strategy = strategy  # the same spec keeps its instance (and a random one's state)
            log.info("pair %s: k strategy -> %s (stored by another replica)", pair_id, spec)

    # -- Join ----------------------------------------------------------------------------------
    def join(self, request: edge_pb2.JoinRequest) -> JoinResult:
        if self.draining:
            raise Rejected(grpc.StatusCode.UNAVAILABLE, "edge is shutting down")
        if not valid_pair_id(request.pair_id):
            raise Rejected(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"pair_id must be 1-64 characters of [A-Za-z0-9._-], got {request.pair_id!r}",
            )
        role = self._role(request.role)
        sess = self.sessions.join(request.pair_id, role)
        self.metrics.sessions.set(len(self.sessions))
        self.pairs.rejoined(request.pair_id, role)
        p = self.pairs.pair(request.pair_id)
        codec = self.codecs[role]
        log.info(
            "join pair=%s role=%s client=%s encoder=%s",
            request.pair_id,
            role,
            request.client_version or "?",
            request.encoder_version or "?",
        )
        return JoinResult(
            sess,
            codec.codec_id,
            codec.version,
            self.pairs.episode_initial_k(p),  # slot 0's k of every episode, not next_k
            p.strategy.spec,
            codec.latent_dim,
        )

    @staticmethod
    def _role(value: int) -> str:
        try:
            return role_from_proto(value)
        except FrameError as exc:
            raise Rejected(grpc.StatusCode[exc.code], exc.message) from None

    # -- Control frames ------------------------------------------------------------------------
    def open_stream(self, peer: str = "") -> StreamChannel:
        ch = StreamChannel(self.settings.edge.max_pending_downlinks, peer)
        self.channels.add(ch)
        self.metrics.streams.set(len(self.channels))
        return ch

    def close_stream(self, ch: StreamChannel) -> None:
        """``ch`` ended: unless the edge refused it (its UGV reopens at once) or is shutting
        down, its UGV counts as lost (pairing.py)."""
        self.channels.discard(ch)
        self.pairs.detach(ch, lost=not (ch.refused or self.draining))
        self.metrics.streams.set(len(self.channels))

    def bind_stream(self, ch: StreamChannel, metadata: Any) -> None:
        """Bind ``ch`` to the session its metadata names; Rejected on the first failing check
        (module docstring). Its frames are then checked against that binding."""
        sess = None
        try:
            if self.draining:
                raise Rejected(grpc.StatusCode.UNAVAILABLE, "edge is shutting down")
            try:
                binding = StreamBinding.from_metadata(metadata)
            except FrameError as exc:
                raise Rejected(grpc.StatusCode[exc.code], exc.message) from None
            sess = self.sessions.lookup(binding.token)
            if sess is None:
                raise Rejected(
                    grpc.StatusCode.UNAUTHENTICATED,
                    "unknown or expired session token; call Join first",
                )
            if binding.pair_id != sess.pair_id or binding.role != sess.role:
                raise Rejected(
                    grpc.StatusCode.PERMISSION_DENIED,
                    f"session token is bound to pair {sess.pair_id!r} role {sess.role}, the "
                    f"stream claims pair {binding.pair_id!r} role {binding.role}",
                )
            try:
                binding.check_codec(self.codecs[sess.role])
            except FrameError as exc:
                raise Rejected(grpc.StatusCode[exc.code], exc.message) from None
        except Rejected as exc:
            ch.refused = True
            self._count_rejected(sess, exc)
            raise
        ch.bound = sess
        ch.dtype = binding.dtype

    def handle_frame(self, ch: StreamChannel, frame: edge_pb2.UplinkFrame) -> None:
        """Check one frame of a bound stream and hand it to its pair; Rejected on the first
        failing check."""
        t_recv = time.perf_counter()
        sess = ch.bound
        try:
            if self.draining:
                raise Rejected(grpc.StatusCode.UNAVAILABLE, "edge is shutting down")
            if sess is None or self.sessions.lookup(sess.token) is not sess:
                raise Rejected(
                    grpc.StatusCode.UNAUTHENTICATED,
                    "this stream's session was replaced by a newer Join (or expired); open a "
                    "new stream bound to the current session",
                )
        except Rejected as exc:
            self._count_rejected(sess, exc)
            raise
        role = sess.role
        if ch.session is None:
            ch.session = sess
            self.pairs.attach(ch)
        p = self.pairs.pair(sess.pair_id)
        slot = int(frame.slot)
        order = sess.classify(slot)
        if order is SlotOrder.DUPLICATE:
            self.pairs.count(p, role, "duplicate")
            self.metrics.frames_duplicate.inc()
            return
        if order is SlotOrder.OUT_OF_ORDER:
            self.pairs.count(p, role, "out_of_order")
            self.metrics.frames_out_of_order.inc()
            self.metrics.frames_rejected.labels("FAILED_PRECONDITION").inc()
            raise Rejected(
                grpc.StatusCode.FAILED_PRECONDITION,
                f"slot {slot} is older than the last accepted slot {sess.last_slot} of pair "
                f"{sess.pair_id!r} role {role}; slots must strictly increase",
            )
        try:
            rf = self._decode(frame, role, ch.dtype, slot, t_recv)
        except Rejected as exc:
            self._count_rejected(sess, exc)
            raise
        sess.last_slot = slot
        ch.last_frame_slot = slot
        self.metrics.received_by_role[role].inc()
        self.pairs.submit(p, role, rf, restart=order is SlotOrder.RESTART)

    def _decode(
        self, frame: edge_pb2.UplinkFrame, role: str, dtype: str, slot: int, t_recv: float
    ) -> RoleFrame:
        c = self.settings.codec
        try:
            latent = decode_frame_latent(frame, self.codecs[role], dtype, c.k_min, c.k_max)
            goal = frame_goal(frame, role)
        except FrameError as exc:
            raise Rejected(grpc.StatusCode[exc.code], exc.message) from None
        gain_db: float | None = None
        t_up: float | None = None
        if frame.HasField("channel"):
            st = frame.channel
            vals = (st.gain_db, st.rate_bps, st.t_up_s)
            if not all(math.isfinite(v) for v in vals) or st.t_up_s < 0 or st.rate_bps < 0:
                raise Rejected(
                    grpc.StatusCode.INVALID_ARGUMENT,
                    f"channel stamp must be finite and non-negative, got {vals}",
                )
            if st.rate_bps > 0 or st.bits_on_air > 0:
                gain_db, t_up = float(st.gain_db), float(st.t_up_s)
        return RoleFrame(
            slot=slot,
            latent=latent,
            k=int(frame.k),
            goal=goal,
            gain_db=gain_db,
            t_up_s=t_up,
            t_recv=t_recv,
        )

    def count_undecodable(self, ch: StreamChannel) -> None:
        """A frame that is not an UplinkFrame at all: invalid, of this stream's session if any."""
        self._count_rejected(ch.session, Rejected(grpc.StatusCode.INVALID_ARGUMENT, ""))

    def _count_rejected(self, sess: Session | None, exc: Rejected) -> None:
        self.metrics.frames_rejected.labels(exc.code.name).inc()
        if sess is None:
            self.store.record_event("", "", "", "invalid")
            return
        self.pairs.count(self.pairs.pair(sess.pair_id), sess.role, "invalid")

    def _on_done(self, job: Any) -> None:
        self.pairs.finish(job)

    # -- episodes ------------------------------------------------------------------------------
    def _on_abort(self, p: PairState, lost_roles: list[str]) -> None:
        """A UGV stayed lost mid-episode: store the episode as ``aborted`` (timer callback)."""
        if self.draining or p.aborting:
            return
        task = asyncio.get_running_loop().create_task(self._abort_episode(p, lost_roles))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _abort_episode(self, p: PairState, lost_roles: list[str]) -> None:
        reason = "_".join(lost_roles) + "_lost"
        p.aborting = True
        try:
            if self.served_elsewhere is not None:
                # A pair the proxy moved to another replica (this one left its healthy set
                # while alive) goes on there, and the world reports the episode there: storing
                # it as aborted here as well would count it twice.
                elsewhere = await self.served_elsewhere(p.pair_id, p.last_seen)
                if elsewhere is not None:
                    self.pairs.end_episode(p)
                    p.episode = type(p.episode)()
                    log.warning(
                        "pair %s: its UGVs went on at replica %s; the episode in progress "
                        "here is not stored as aborted (it is reported there)",
                        p.pair_id, elsewhere,
                    )  # fmt: skip
                    return
                if not p.lost or not p.episode.frames:
                    return  # the UGV came back while the fleet view was read
            self.pairs.end_episode(p)  # pending slots answered (stop: a UGV is lost)
            ep, p.episode = p.episode, type(p.episode)()
            now = time.time()
            rec = EpisodeRecord(
                pair_id=p.pair_id,
                seed=-1,  # the world's seed reaches the edge only with ReportEpisode
                strategy=p.strategy.spec,
                weights=self.policies.weights(),
                policy_versions=dict(self.policies.versions),
                outcome="aborted",
                reason=reason,
                slots=ep.slots,
                edge_slots=ep.slots,
                mean_k_front=ep.mean_k("front"),
                mean_k_rear=ep.mean_k("rear"),
                mean_t_up_s=ep.mean_t_up(),
                sim_time_s=0.0,  # unknown: the world never reported this episode
                started_at=ep.started_at or now,
                ended_at=now,
            )
            episode_id, _ = await self.store.add_episode(rec, retry_check=False)
            p.aborted_episode_id = episode_id
            self.metrics.episodes.labels("aborted").inc()
            log.warning(
                "episode %d pair=%s aborted (%s) after %d slots",
                episode_id, p.pair_id, reason, ep.slots,
            )  # fmt: skip
        finally:
            p.aborting = False

    async def report_episode(self, req: edge_pb2.EpisodeReport) -> tuple[int, bool]:
        sess = self.sessions.lookup(req.session_token)
        if sess is None:
            raise Rejected(
                grpc.StatusCode.UNAUTHENTICATED, "unknown or expired session token; call Join first"
            )
        if req.pair_id != sess.pair_id:
            raise Rejected(
                grpc.StatusCode.PERMISSION_DENIED,
                f"session token is bound to pair {sess.pair_id!r}, not {req.pair_id!r}",
            )
        if req.outcome not in OUTCOMES:
            raise Rejected(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"outcome must be one of {OUTCOMES}, got {req.outcome!r}",
            )
        reason = req.reason or ("success" if req.outcome == "success" else "")
        if not reason or len(reason) > 64 or not reason.replace("_", "").isalnum():
            raise Rejected(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"reason must be 1-64 characters of [A-Za-z0-9_], got {req.reason!r}",
            )
        if (req.outcome == "success") != (reason == "success"):
            raise Rejected(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"outcome {req.outcome!r} does not agree with reason {reason!r}",
            )
        if not math.isfinite(req.sim_time_s) or req.sim_time_s < 0:
            raise Rejected(grpc.StatusCode.INVALID_ARGUMENT, "sim_time_s must be finite, >= 0")
        p = self.pairs.pair(sess.pair_id)
        self.pairs.end_episode(p)
        for s in self.sessions.for_pair(sess.pair_id).values():
            s.last_slot = None
        if p.aborted_episode_id is not None:
            # the world finished the episode the edge already stored as aborted: once is enough
            episode_id, p.aborted_episode_id = p.aborted_episode_id, None
            p.episode = type(p.episode)()
            log.info(
                "episode %d pair=%s (aborted) reported %s/%s by the world: not stored again",
                episode_id, p.pair_id, req.outcome, reason,
            )  # fmt: skip
            return episode_id, False
        ep = p.episode
        now = time.time()
        rec = EpisodeRecord(
            pair_id=p.pair_id,
            seed=int(req.seed),
            strategy=p.strategy.spec,
            weights=self.policies.weights(),  # pi3's training weights; {} if not recorded
            policy_versions=dict(self.policies.versions),
            outcome=req.outcome,
            reason=reason,
            slots=int(req.slots),
            edge_slots=ep.slots,
            mean_k_front=ep.mean_k("front"),
            mean_k_rear=ep.mean_k("rear"),
            mean_t_up_s=ep.mean_t_up(),
            sim_time_s=float(req.sim_time_s),
            started_at=ep.started_at or now,
            ended_at=now,
        )
        retry = ep.frames == 0
        p.episode = type(ep)()
        episode_id, stored = await self.store.add_episode(rec, retry_check=retry)
        if stored:
            self.metrics.episodes.labels(req.outcome).inc()
        log.info(
            "episode %d pair=%s seed=%d %s/%s slots=%d%s",
            episode_id,
            p.pair_id,
            rec.seed,
            rec.outcome,
            rec.reason,
            rec.slots,
            "" if stored else " (retry, not stored)",
        )
        return episode_id, stored

    # -- views for the admin API ---------------------------------------------------------------
    def pair_view(self, p: PairState) -> dict[str, Any]:
        sessions = self.sessions.for_pair(p.pair_id)
        return {
            "pair_id": p.pair_id,
            "strategy": p.strategy.spec,
            "roles": {
                r: {
                    "joined": r in sessions,
                    "connected": p.channels.get(r) is not None,
                    "last_slot": sessions[r].last_slot if r in sessions else None,
                    "next_k": p.next_k.get(r),
                }
                for r in ROLES
            },
            "last_processed_slot": p.last_done if p.last_done >= 0 else None,
            "pending_slot": p.pending_slot,
            "counts": dict(p.counts),
            "episode": {
                "slots": p.episode.slots,
                "mean_k_front": p.episode.mean_k("front"),
                "mean_k_rear": p.episode.mean_k("rear"),
                "mean_t_up_s": p.episode.mean_t_up(),
            },
            "last_seen": p.last_seen,
        }
