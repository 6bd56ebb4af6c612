"""Pair coordination: turns each UGV's frames into processable pair slots.

Frames wait per slot. Slots are processed in increasing order, each exactly once:

- *complete*: as soon as both roles' frames for it arrived;
- *superseded*: at once, when every role missing from it has already sent a newer slot (each
  role's slots increase, so the missing frame was lost or skipped), when a newer slot gets
  processed, or when the episode is reported over;
- *deadline*: ``slot_deadline_s`` after its first frame, if the partner's frame is still
  missing and the partner has not moved on (its frame may just be held longer by the uplink).

What a slot processed without a role's frame uses for it (latent, gain, goal, the T_up its
downlink reports) is ``ugvedge.slot_rules``, the rules the in-process pair runs too: the role's
newest decompressed latent of the episode (the codec mean before any frame), its last stamped
gain, the last goal received, the largest T_up of the slot's present frames; the slot counts a
*late* frame for it. A frame for a slot already processed is *dropped late* (counted; its
latent still becomes the role's newest). Both roles get a downlink for every processed slot, so
a UGV whose frame was late still gets a command in lock-step; a client therefore takes the
downlink with the newest slot >= its own as its answer. An episode's end (``end_episode``:
ReportEpisode, or a role's slot clock back at 0) forgets what is reused and sets the pair's
``next_k`` back to the strategy's initial k, so an episode does not depend on the one before.
A stream that had not attached when that downlink was made (streams attach with their first
frame) gets the role's newest downlink when its dropped-late frame comes, instead of nothing.

A role whose Control stream is gone (the UGV died, or its link did; not a stream the edge ended
itself for a refused frame, whose UGV reopens at once) is *lost* until its UGV attaches a new
stream: from then on its partner's slots are answered with ``stop`` downlinks (the partner
commands zero velocity instead of driving beside a robot that is not there) — at the slot
deadline while the loss is younger than ``slot_deadline_s`` (both UGVs of a pair reconnect
after a proxy or edge outage, one a little before the other: the first one's slot waits for the
second as usual), at once after that. If it stays lost ``lost_abort_s`` mid-episode,
``on_abort`` is called (the service stores the episode as aborted).

The coordinator does no inference: it hands ``SlotJob``s to the batcher and turns the batcher's
results into downlinks (``finish``).
"""

from __future__ import annotations

import asyncio
import functools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import grpc
import numpy as np

from edge_service.deadlines import DeadlineQueue
from edge_service.metrics import EdgeMetrics
from edge_service.store import EdgeStore
from edge_service.strategies import KStrategy
from edge_service.streams import Outbound, StreamChannel
from ugvedge.config import ROLES
from ugvedge.slot_rules import EdgeMemory, slot_view
from ugvedge.v1 import edge_pb2

log = logging.getLogger(__name__)


@dataclass(slots=True)
class RoleFrame:
    """What the edge keeps of one accepted frame (an ``ugvedge.slot_rules.Arrival``)."""

    slot: int
    latent: np.ndarray  # decompressed x~, (latent_dim,)
    k: int
    goal: tuple[float, float, float] | None
    gain_db: float | None  # None: the frame passed no proxy
    t_up_s: float | None
    t_recv: float  # perf_counter


@dataclass(slots=True)
class SlotJob:
    """One pair slot ready for inference, and its result once inferred."""

    pair: PairState
    slot: int
    x_front: np.ndarray
    x_rear: np.ndarray
    goal: tuple[float, float, float]
    gains_db: tuple[float | None, float | None]
    t_up_s: dict[str, float]
    present: tuple[str, ...]
    strategy: KStrategy
    path: str
    t_ready: float
    episode: int = 0  # PairState.episode_no when the slot was processed
    commands: dict[str, tuple[float, float]] = field(default_factory=dict)
    next_k: tuple[int, int] | None = None
    error: str | None = None
    _writes_left: int = 0


@dataclass
class EpisodeAcc:
    """Running sums of the current episode of a pair (reset by ReportEpisode)."""

    started_at: float | None = None
    slots: int = 0
    k_sum: dict[str, int] = field(default_factory=lambda: dict.fromkeys(ROLES, 0))
    k_n: dict[str, int] = field(default_factory=lambda: dict.fromkeys(ROLES, 0))
    t_up_sum: float = 0.0
    t_up_n: int = 0
    frames: int = 0

    def mean_k(self, role: str) -> float | None:
        return self.k_sum[role] / self.k_n[role] if self.k_n[role] else None

    def mean_t_up(self) -> float | None:
        return self.t_up_sum / self.t_up_n if self.t_up_n else None


@dataclass
class PairState:
    pair_id: str
    strategy: KStrategy
    channels: dict[str, StreamChannel | None] = field(default_factory=lambda: dict.fromkeys(ROLES))
    pending: dict[int, dict[str, RoleFrame]] = field(default_factory=dict)  # slot -> frames
    last_slot: dict[str, int] = field(default_factory=lambda: dict.fromkeys(ROLES, -1))
    restarted: set[str] = field(default_factory=set)  # roles that reset to slot 0 this episode
    memory: EdgeMemory = field(default_factory=EdgeMemory)  # reused for missing frames
    last_done: int = -1
    next_k: dict[str, int] = field(default_factory=dict)
    episode_no: int = 0  # episodes ended on this pair (end_episode)
    episode: EpisodeAcc = field(default_factory=EpisodeAcc)
    counts: dict[str, int] = field(
        default_factory=lambda: {
            "slots": 0,
            "frames": 0,
            "late": 0,
            "duplicate": 0,
            "invalid": 0,
            "out_of_order": 0,
            "dropped_late": 0,
        }
    )
    last_seen: float | None = None
    lost: dict[str, float] = field(default_factory=dict)  # role -> monotonic time its stream went
    abort_timers: dict[str, asyncio.TimerHandle] = field(default_factory=dict)
    aborted_episode_id: int | None = None  # this episode was stored as aborted (no restart since)
    aborting: bool = False
    last_downlink: dict[str, edge_pb2.Downlink] = field(default_factory=dict)  # this episode's

    @property
    def pending_slot(self) -> int | None:
        """The oldest slot still waiting for a frame."""
        return min(self.pending) if self.pending else None


def _slot_waiting(entry: tuple[PairState, int, dict[str, RoleFrame]]) -> bool:
    p, slot, frames = entry
    return p.pending.get(slot) is frames


class PairCoordinator:
    """All pairs' slot state; every method runs on the event loop."""

    def __init__(
        self,
        *,
        priors: dict[str, np.ndarray],
        slot_deadline_s: float,
        dispatch: Callable[[SlotJob], None],
        store: EdgeStore,
        metrics: EdgeMetrics,
        default_strategy: Callable[[str], KStrategy],
        initial_k: Callable[[KStrategy], int],
        lost_abort_s: float = 10.0,
        on_abort: Callable[[PairState, list[str]], None] | None = None,
    ) -> None:
        self.priors = priors
        self.slot_deadline_s = slot_deadline_s
        self.dispatch = dispatch
        self.store = store
        self.metrics = metrics
        self.default_strategy = default_strategy
        self.initial_k = initial_k
        self.lost_abort_s = lost_abort_s
        self.on_abort = on_abort
        self.pairs: dict[str, PairState] = {}
        # (pair, slot, that slot's frames dict): the dict's identity tells a slot number reused
        # by a later episode from the one the deadline was set for
        self.deadlines: DeadlineQueue[tuple[PairState, int, dict[str, RoleFrame]]] = DeadlineQueue(
            slot_deadline_s, is_live=_slot_waiting, on_due=self._on_deadline
        )

    # -- pairs and streams ---------------------------------------------------------------------
    def pair(self, pair_id: str) -> PairState:
        p = self.pairs.get(pair_id)
        if p is None:
            strategy = self.default_strategy(pair_id)
            k0 = self.initial_k(strategy)
            p = self.pairs[pair_id] = PairState(pair_id, strategy, next_k=dict.fromkeys(ROLES, k0))
            self.metrics.pairs.set(len(self.pairs))
        return p

    def episode_initial_k(self, p: PairState) -> int:
        """The k both UGVs of ``p`` use in slot 0 of every episode (``JoinReply.initial_k``):
        the pair's strategy's initial k. A UGV keeps its own k, the last ``next_k`` it got,
        when it rejoins mid-episode (ugvedge.slot_rules, rule 5)."""
        return self.initial_k(p.strategy)

    def attach(self, ch: StreamChannel) -> None:
        """Make ``ch`` the stream of its session's role; an older stream of it is ended."""
        assert ch.session is not None
        p = self.pair(ch.session.pair_id)
        old = p.channels.get(ch.session.role)
        if old is not None and old is not ch:
            old.abort(
                grpc.StatusCode.ABORTED, "superseded by a newer Control stream for this session"
            )
        role = ch.session.role
        p.channels[role] = ch
        if p.lost.pop(role, None) is not None:
            log.info("pair %s: %s UGV is back", p.pair_id, role)
        timer = p.abort_timers.pop(role, None)
        if timer is not None:
            timer.cancel()

    def rejoined(self, pair_id: str, role: str) -> None:
        """A lost role's UGV joined again: its stream follows, so its partner's slots wait for
        it (slot deadline) again instead of being stopped at once."""
        p = self.pairs.get(pair_id)
        if p is not None and role in p.lost:
            p.lost[role] = time.monotonic()

    def detach(self, ch: StreamChannel, *, lost: bool = True) -> None:
        """``ch`` ended. ``lost``: its UGV is gone (not a stream the edge refused itself)."""
        if ch.session is None:
            return
        role = ch.session.role
        p = self.pairs.get(ch.session.pair_id)
        if p is None or p.channels.get(role) is not ch:
            return
        p.channels[role] = None
        if not lost:
            return
        p.lost[role] = time.monotonic()
        if p.episode.frames:
            log.warning(
                "pair %s: the %s UGV's stream is gone mid-episode; its partner is told to stop",
                p.pair_id,
                role,
            )
            self._arm_abort(p, role)
        self._advance(p)  # slots waiting for the lost role: answered now (stop)

    def _arm_abort(self, p: PairState, role: str) -> None:
        old = p.abort_timers.pop(role, None)
        if old is not None:
            old.cancel()
        p.abort_timers[role] = asyncio.get_running_loop().call_later(
            self.lost_abort_s, self._lost_timeout, p, role
        )

    def _lost_timeout(self, p: PairState, role: str) -> None:
        p.abort_timers.pop(role, None)
        if p.aborting or p.aborted_episode_id is not None:
            return  # this episode is already stored as aborted (until the next one starts)
        if role in p.lost and p.episode.frames and self.on_abort is not None:
            self.on_abort(p, sorted(p.lost))

    def count(self, p: PairState, role: str, kind: str) -> None:
        p.counts[kind] += 1
        self.store.record_event(p.pair_id, p.strategy.spec, role, kind)

    # -- slots ---------------------------------------------------------------------------------
    def submit(self, p: PairState, role: str, rf: RoleFrame, *, restart: bool) -> None:
        """Take one accepted frame of ``role`` (see the module docstring for the rules)."""
        p.last_seen = time.time()
        p.counts["frames"] += 1
        p.episode.frames += 1
        for lost in p.lost:  # a UGV left between episodes (or before its partner's frame came)
            if lost not in p.abort_timers:
                self._arm_abort(p, lost)
        if restart:  # the role's slot clock went back to 0: a new episode ...
            if role in p.restarted or not p.restarted:
                self.end_episode(p)  # ... unless the partner already started it
                p.aborted_episode_id = None
            p.restarted.add(role)
            p.last_slot[role] = rf.slot
        p.last_slot[role] = max(p.last_slot[role], rf.slot)
        self._refresh_last(p, role, rf)
        if rf.slot <= p.last_done:
            self.count(p, role, "dropped_late")
            self.metrics.frames_dropped_late.inc()
            self._answer_dropped(p, role, rf.slot)
            return
        frames = p.pending.get(rf.slot)
        if frames is None:
            frames = p.pending[rf.slot] = {}
            self.deadlines.add((p, rf.slot, frames))
        frames[role] = rf
        self._advance(p)

    def _answer_dropped(self, p: PairState, role: str, slot: int) -> None:
        """A dropped-late frame on a stream that never got a downlink answering it (the slot
        was processed before this stream attached) gets the role's newest downlink now: the UGV
        would otherwise wait for the next processed slot, which in lock-step may come only after
        its own downlink deadline (fail-safe)."""
        ch = p.channels.get(role)
        dl = p.last_downlink.get(role)
        if ch is None or dl is None or dl.slot < slot:
            return
        if ch.last_answered_slot is not None and ch.last_answered_slot >= slot:
            return  # the usual late frame: its stream already has the slot's downlink
        if ch.send(Outbound(dl)):
            self.metrics.downlinks_resent.inc()

    def _advance(self, p: PairState) -> None:
        """Process pending slots, oldest first, while the oldest can be answered now."""
        pending = p.pending
        while pending:
            slot = min(pending) if len(pending) > 1 else next(iter(pending))
            frames = pending[slot]
            if len(frames) == len(ROLES):
                self._pop_and_process(p, slot, "complete")
                continue
            # every missing role has moved past this slot (its frame is lost) or is long gone
            for r in ROLES:
                if r not in frames and p.last_slot[r] <= slot and not self._long_lost(p, r):
                    break
            else:
                missing_lost = any(r not in frames and r in p.lost for r in ROLES)
                self._pop_and_process(p, slot, "lost" if missing_lost else "superseded")
                continue
            # the oldest waits for its partner; a newer complete slot would supersede it, but
            # roles' slots increase, so a complete newer slot implies the loop above went on
            return

    def _long_lost(self, p: PairState, role: str) -> bool:
        since = p.lost.get(role)
        return since is not None and time.monotonic() - since >= self.slot_deadline_s

    def flush(self, p: PairState) -> None:
        """Answer every pending slot now (episode over, restart, shutdown)."""
        for slot in sorted(p.pending):
            self._pop_and_process(p, slot, "superseded")

    def end_episode(self, p: PairState) -> None:
        """Process what is pending and start the next episode afresh (ReportEpisode, restart):
        slot numbering from 0, nothing reused, k back at the strategy's initial k (the k
        ``JoinReply.initial_k`` gives and every UGV uses in slot 0, ugvedge.slot_rules)."""
        self.flush(p)
        p.last_downlink.clear()
        p.last_done = -1
        p.last_slot = dict.fromkeys(ROLES, -1)
        p.restarted = set()
        p.memory.clear()
        p.next_k = dict.fromkeys(ROLES, self.initial_k(p.strategy))
        p.episode_no += 1

    def _refresh_last(self, p: PairState, role: str, rf: RoleFrame) -> None:
        p.memory.remember(role, rf)

    def _on_deadline(self, entry: tuple[PairState, int, dict[str, RoleFrame]]) -> None:
        p, slot, _frames = entry
        self._process_upto(p, slot, "deadline")
        self._pop_and_process(p, slot, "deadline")
        self._advance(p)

    def _process_upto(self, p: PairState, slot: int, path: str) -> None:
        """Process every pending slot older than ``slot``."""
        for older in sorted(s for s in p.pending if s < slot):
            self._pop_and_process(p, older, path)

    def _pop_and_process(self, p: PairState, slot: int, path: str) -> None:
        frames = p.pending.pop(slot)
        self._process(p, slot, frames, path)

    def _process(self, p: PairState, slot: int, frames: dict[str, RoleFrame], path: str) -> None:
        """Turn one slot's frames into a SlotJob: missing roles per ``ugvedge.slot_rules``
        (counted late)."""
        if slot > p.last_done:
            p.last_done = slot
        view = slot_view(frames, p.memory, self.priors)
        for role in ROLES:
            rf = frames.get(role)
            if rf is None:
                self._missing(p, role)
            else:
                self._record_frame(p, role, rf)
        if path == "complete":
            ff, fr = frames["front"], frames["rear"]
            t_ready = ff.t_recv if ff.t_recv > fr.t_recv else fr.t_recv
        else:
            t_ready = time.perf_counter()
        job = SlotJob(
            pair=p,
            slot=slot,
            x_front=view.latent["front"],
            x_rear=view.latent["rear"],
            goal=view.goal,
            gains_db=(view.gain_db["front"], view.gain_db["rear"]),
            t_up_s=view.t_up_s,
            present=view.present,
            strategy=p.strategy,
            path=path,
            t_ready=t_ready,
            episode=p.episode_no,
        )
        p.counts["slots"] += 1
        ep = p.episode
        if ep.started_at is None:
            ep.started_at = time.time()
        ep.slots += 1
        self.metrics.slots_by_path[path].inc()
        if p.lost:  # a UGV of this pair is gone: nobody drives beside it
            job.error = f"partner lost: the {'+'.join(sorted(p.lost))} UGV has no Control stream"
            self.finish(job)
            return
        self.dispatch(job)

    def _missing(self, p: PairState, role: str) -> None:
        """Count a role without a frame in a processed slot (what stands in for it:
        ``ugvedge.slot_rules.slot_view``)."""
        self.count(p, role, "late")
        self.metrics.late_by_role[role].inc()

    def _record_frame(self, p: PairState, role: str, rf: RoleFrame) -> None:
        ep = p.episode
        ep.k_sum[role] += rf.k
        ep.k_n[role] += 1
        if rf.t_up_s is not None:
            ep.t_up_sum += rf.t_up_s
            ep.t_up_n += 1
            self.metrics.t_up_by_role[role].observe(rf.t_up_s)
        self.metrics.k_by_role[role].observe(rf.k)
        self.store.record_slot(p.pair_id, p.strategy.spec, role, rf.k, rf.t_up_s)

    # -- results -> downlinks ------------------------------------------------------------------
    def finish(self, job: SlotJob) -> None:
        """Send both roles the job's downlinks (or a stop when inference failed)."""
        p = job.pair
        if job.next_k is not None and job.episode == p.episode_no:
            # (a slot flushed by end_episode may finish after it: its k is not the new one's)
            p.next_k = {"front": job.next_k[0], "rear": job.next_k[1]}
        outs: list[tuple[str, StreamChannel, edge_pb2.Downlink]] = []
        for role in ROLES:
            if job.error is not None:
                dl = edge_pb2.Downlink(
                    slot=job.slot,
                    stop=True,
                    stop_reason=job.error,
                    t_up_s=job.t_up_s[role],
                    next_k=p.next_k[role],
                )
            else:
                # field by field: half the cost of nested keyword construction (upb)
                dl = edge_pb2.Downlink()
                dl.slot = job.slot
                cmd = dl.command
                cmd.linear_mps, cmd.angular_radps = job.commands[role]
                dl.next_k = p.next_k[role]
                dl.t_up_s = job.t_up_s[role]
            p.last_downlink[role] = dl
            ch = p.channels.get(role)
            if ch is None or ch.closed:
                self.metrics.downlinks_undeliverable.inc()
                continue
            outs.append((role, ch, dl))
        job._writes_left = len(outs)
        for role, ch, dl in outs:
            if not ch.send(Outbound(dl, functools.partial(self._written, job, role))):
                self._written(job, role, sent=False)

    def _written(self, job: SlotJob, role: str, sent: bool = True) -> None:
        if sent:
            self.metrics.sent_by_role[role].inc()
        job._writes_left -= 1
        if job._writes_left == 0 and sent:
            dt = time.perf_counter() - job.t_ready
            self.metrics.slot_latency.observe(dt)
            self.metrics.latency_ring.add(dt)
