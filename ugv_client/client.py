"""The UGV client loop: one robot, one on-board stack, one link to the edge (through the proxy).

Per slot: wait for slot t -> scan -> PointNet++ latent -> LSA with the current k -> UplinkFrame
-> the downlink answering t -> drive with apply_delay = the stamped T_up it echoes; its next_k is
the k of slot t + 1. Slot 0 of every episode uses ``JoinReply.initial_k`` (the pair's strategy's
initial k); a rejoin mid-episode keeps the k of the last downlink (ugvedge.slot_rules, rule 5).
Every frame carries the episode's layout seed (``episode_seed``), which both
UGVs read from the world's status with the slot (the front sets it with Reset; the rear learns a
new episode, and its seed, from World.Status), so the proxy keys its channel by the episode.

Fail-safe: a link failure of any kind (Join refused/unreachable, stream broken or ended, no
downlink within ``service.ugv_downlink_deadline_s``, an edge ``stop``) commands zero velocity at
once; then the client rejoins with capped exponential backoff and continues with the world's
current slot. The lock-step world does not advance while no UGV drives, so an outage freezes
sim time rather than spending the episode.

Episodes (``EpisodePlan``, the front UGV only): Reset(seed), run until the world reports the
episode over, ReportEpisode with the world's ground-truth outcome, next seed. The rear follows
whatever episode the world is in.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

from ugv_client.link import EdgeLink, LinkDown
from ugv_client.onboard import OnboardStack
from ugv_client.robot import Command, RobotError, SimRobot, SlotInfo
from ugvedge.config import Settings
from ugvedge.frames import frame_bits
from ugvedge.stage_clock import StageClock

log = logging.getLogger(__name__)

# Called once per driven slot with that slot's timing record (``UgvClient`` docstring).
SlotHook = Callable[[dict[str, Any]], None]


@dataclass
class EpisodePlan:
    """Seeds the front UGV runs: ``episodes`` of them from ``seed_start`` in ``seed_step``s
    (``episodes`` 0 = forever)."""

    seed_start: int
    seed_step: int = 1
    episodes: int = 0

    def seed(self, i: int) -> int | None:
        if self.episodes and i >= self.episodes:
            return None
        return self.seed_start + i * self.seed_step


@dataclass
class ClientStats:
    slots: int = 0  # slots driven with an edge command
    frames_sent: int = 0
    failsafe_stops: int = 0  # link failures handled (zero velocity for any open slot)
    edge_stops: int = 0  # downlinks with stop=True
    reconnects: int = 0
    joins: int = 0
    episodes_reported: int = 0
    last_failure: str = ""
    failsafe_slots: list[tuple[int, int]] = field(default_factory=list)  # (episode, slot)
    episode_results: list[dict] = field(default_factory=list)
    rtt_s: list[float] = field(default_factory=list)  # frame written -> its downlink
    awaiting_downlink: bool = False  # a frame is in flight (e.g. when the client was stopped)


class UgvClient:
    """Runs one UGV until its episode plan is done (front) or it is stopped.

    ``slot_hook`` (`ugvedge bench slot`, ``ugvedge ugv --slot-timings``): after each driven slot
    it gets a dict with the slot's identity (episode, seed, slot, role, k, bits, points), the
    ``time.perf_counter`` stamps of scan start (``t_scan``), scan done (``t_scanned``), frame
    built and handed to the link (``t_framed``), its downlink in (``t_downlink``) and drive
    done (``t_driven``), the stamped ``t_up_s`` the downlink echoes, and the on-board stages'
    seconds (``stages``: preprocess, encode, codec, frame; ugvedge.stage_clock). On Linux
    perf_counter is CLOCK_MONOTONIC, one clock for every process of the host, so the stamps
    line up with the world's. Without a hook nothing is recorded."""

    def __init__(
        self,
        settings: Settings,
        *,
        robot: SimRobot,
        stack: OnboardStack,
        link: EdgeLink,
        plan: EpisodePlan | None = None,
        slot_hook: SlotHook | None = None,
    ) -> None:
        if plan is not None and robot.role != "front":
            raise ValueError("only the front UGV drives episodes (it reports them to the edge)")
        self.settings = settings
        self.robot = robot
        self.stack = stack
        self.link = link
        self.plan = plan
        self.role = robot.role
        self.stats = ClientStats()
        self.k = settings.codec.k_initial
        self.episode_k = settings.codec.k_initial  # slot 0's k of every episode (JoinReply)
        self._k_episode: int | None = None  # the world episode ``k`` belongs to
        self._next_episode = 0
        self._pending_report: SlotInfo | None = None
        self._episode_active = False
        self.slot_hook = slot_hook
        if slot_hook is not None:
            stack.stage_clock = StageClock()

    async def run(self) -> ClientStats:
        """Until the plan is done (front) or cancelled; a cancel still commands zero velocity."""
        svc = self.settings.service
        backoff = svc.ugv_backoff_initial_s
        try:
            while True:
                try:
                    if not self.link.connected:
                        reply = await self.link.connect()
                        self.stats.joins += 1
                        self.episode_k = self._valid_k(reply.initial_k, self.episode_k)
                    backoff = svc.ugv_backoff_initial_s
                    await self._loop()
                    return self.stats
                except (LinkDown, RobotError) as exc:
                    await self._fail_safe(str(exc))
                    self.stats.reconnects += 1
                    log.info("%s: reconnecting in %.2f s", self.role, backoff)
                    await asyncio.sleep(backoff)
                    backoff = min(backoff * 2.0, svc.ugv_backoff_max_s)
        finally:
            await self.robot.stop()
            await self.link.close()
            await self.robot.close()

    async def _fail_safe(self, why: str) -> None:
        log.warning("%s: link failure (%s): zero velocity", self.role, why)
        self.stats.last_failure = why
        cur = self.robot.current
        await self.robot.stop()
        self.stats.failsafe_stops += 1
        if cur is not None:
            self.stats.failsafe_slots.append((cur.episode, cur.slot))
        await self.link.disconnect()

    async def _loop(self) -> None:
        svc = self.settings.service
        while True:
            if self.plan is not None:
                if self._pending_report is not None:
                    await self._report(self._pending_report)
                    self._pending_report = None
                if not self._episode_active:
                    seed = self.plan.seed(self._next_episode)
                    if seed is None:
                        log.info("%s: episode plan done", self.role)
                        return
                    await self.robot.reset(seed)
                    self._next_episode += 1
                    self._episode_active = True
                    log.info("%s: episode %d, seed %d", self.role, self._next_episode, seed)
            try:
                info = await self.robot.begin_slot(timeout_s=30.0)
            except TimeoutError:
                continue  # the world waits (for the partner, or for a reset)
            if info.done:
                if self.plan is not None and self._episode_active:
                    self._episode_active = False
                    self._pending_report = info
                continue
            if info.episode != self._k_episode:  # a new episode: its slot 0 at the initial k
                self._k_episode, self.k = info.episode, self.episode_k
            await self._slot(info, svc.ugv_downlink_deadline_s)

    async def _slot(self, info: SlotInfo, deadline_s: float) -> None:
        t0 = time.perf_counter()
        scan = await self.robot.scan()
        t1 = time.perf_counter()
        step = await asyncio.to_thread(
            self.stack.step,
            scan.points,
            k=self.k,
            slot=info.slot,
            goal=scan.goal,
            episode_seed=info.seed,  # the world's (WorldStatus) seed: the front's and the rear's
            position_xy=scan.position_xy,
        )
        t2 = time.perf_counter()
        clock = self.stack.stage_clock if self.slot_hook is not None else None
        onboard = clock.take() if clock is not None else {}  # this step's stages only
        await self.link.send(step.frame)
        self.stats.frames_sent += 1
        self.stats.awaiting_downlink = True
        try:
            dl = await self.link.answer(info.slot, deadline_s)
        except LinkDown:
            self.stats.awaiting_downlink = False  # lost (or the link died): not in flight
            raise
        self.stats.awaiting_downlink = False
        t3 = time.perf_counter()
        if len(self.stats.rtt_s) < 1_000_000:
            self.stats.rtt_s.append(t3 - t2)
        if dl.stop:
            self.stats.edge_stops += 1
            log.warning("%s: edge says stop at slot %d: %s", self.role, dl.slot, dl.stop_reason)
            await self.robot.stop()
            self.k = self._valid_k(dl.next_k, self.k)
            return
        cmd = Command(dl.command.linear_mps, dl.command.angular_radps)
        await self.robot.drive(cmd, dl.t_up_s)
        t4 = time.perf_counter()
        self.stats.slots += 1
        if self.slot_hook is not None:
            self.slot_hook(
                {
                    "role": self.role,
                    "episode": info.episode,
                    "seed": info.seed,
                    "slot": info.slot,
                    "k": self.k,
                    "bits": frame_bits(step.frame),
                    "points": len(scan.points),
                    "t_scan": t0,
                    "t_scanned": t1,
                    "t_framed": t2,
                    "t_downlink": t3,
                    "t_driven": t4,
                    "t_up_s": dl.t_up_s,
                    "stages": onboard,
                }
            )
        log.debug(
            "%s slot %d: scan %.1f ms (%d pts), encode %.1f ms, lsa+frame %.2f ms, k %d, "
            "%d bits, round trip %.1f ms (T_up %.1f ms), drive %.1f ms",
            self.role,
            info.slot,
            (t1 - t0) * 1e3,
            len(scan.points),
            step.encode_s * 1e3,
            step.compress_s * 1e3,
            self.k,
            step.frame.ByteSize() * 8,
            (t3 - t2) * 1e3,
            dl.t_up_s * 1e3,
            (t4 - t3) * 1e3,
        )
        self.k = self._valid_k(dl.next_k, self.k)

    async def _report(self, info: SlotInfo) -> None:
        episode_id = await self.link.report_episode(info, slots=info.slot)
        self.stats.episodes_reported += 1
        result = {
            "episode_id": episode_id,
            "seed": info.seed,
            "outcome": info.outcome,
            "reason": info.reason,
            "slots": info.slot,
        }
        self.stats.episode_results.append(result)
        log.info(
            "%s: episode seed %d -> %s (%s) after %d slots [edge episode %d]",
            self.link.pair_id,
            info.seed,
            info.outcome,
            info.reason,
            info.slot,
            episode_id,
        )

    def _valid_k(self, k: int, fallback: int) -> int:
        c = self.settings.codec
        if c.k_min <= int(k) <= min(c.k_max, self.stack.codec.latent_dim):
            return int(k)
        log.warning("%s: edge sent k=%d outside %d..%d; keeping %d", self.role, k, c.k_min,
                    c.k_max, fallback)  # fmt: skip
        return fallback


def stats_dict(stats: ClientStats) -> dict:
    return asdict(stats)
