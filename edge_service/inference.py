"""Batched inference: every pair slot ready at the same moment goes through one forward per policy.

The batcher waits ``batch_window_ms`` after the first ready slot for more to arrive, then runs
pi1 and pi2 on all of them and pi3 on those whose strategy is ``drl``, and hands the results back
(``on_done``). Slots that become ready while a batch runs form the next one. With
``batched=False`` every ready slot gets its own forward, without the window (same scheduling
otherwise): the benchmark's comparison then measures batching alone.

Inference runs inline on the event loop: a small MLP forward on a batch is a few hundred
microseconds, less than a thread hand-off costs under the GIL, and it keeps the slot path free
of cross-thread races. Observations and actions are built only by ugvedge.observation.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable

import numpy as np

from edge_service.metrics import EdgeMetrics
from edge_service.pairing import SlotJob
from edge_service.policies import PolicySet
from ugvedge.config import ChannelSettings, SimSettings
from ugvedge.observation import front_commands, policy_observations, rear_commands
from ugvedge.slot_rules import observed_gain_db

log = logging.getLogger(__name__)


def infer_batch(
    jobs: list[SlotJob], policies: PolicySet, sim: SimSettings, channel: ChannelSettings
) -> None:
    """Fill ``commands`` and ``next_k`` of every job with one forward per policy."""
    xf = np.stack([j.x_front for j in jobs])
    xr = np.stack([j.x_rear for j in jobs])
    goals = np.asarray([j.goal for j in jobs], dtype=np.float64)
    gains = np.asarray(
        [(observed_gain_db(j.gains_db[0]), observed_gain_db(j.gains_db[1])) for j in jobs],
        dtype=np.float64,
    )
    s12, s3 = policy_observations(xf, xr, goals, gains[:, 0], gains[:, 1], sim, channel)
    a1, a2 = policies.control(s12)
    drl = [i for i, j in enumerate(jobs) if j.strategy.needs_pi3]
    pi3_k: dict[int, tuple[int, int]] = {}
    if drl:
        ks = policies.k(s3 if len(drl) == len(jobs) else s3[drl]).tolist()
        pi3_k = {i: (k[0], k[1]) for i, k in zip(drl, ks, strict=True)}
    slots = np.fromiter((j.slot for j in jobs), dtype=np.int64, count=len(jobs))
    f_lin, f_ang = front_commands(a1, sim, slots)
    r_lin, r_ang = rear_commands(a2, sim, slots)
    for i, job, fl, fa, rl, ra in zip(
        range(len(jobs)),
        jobs,
        f_lin.tolist(),
        f_ang.tolist(),
        r_lin.tolist(),
        r_ang.tolist(),
        strict=True,
    ):
        job.commands = {"front": (fl, fa), "rear": (rl, ra)}
        job.next_k = job.strategy.choose(
            pair_id=job.pair.pair_id, slot=job.slot, gains_db=job.gains_db, pi3_k=pi3_k.get(i)
        )


class Batcher:
    """Collects ready slots and runs them through the policies; see the module docstring."""

    def __init__(
        self,
        policies: PolicySet,
        *,
        sim: SimSettings,
        channel: ChannelSettings,
        window_s: float,
        batched: bool,
        max_batch: int,
        on_done: Callable[[SlotJob], None],
        metrics: EdgeMetrics,
    ) -> None:
        self.policies = policies
        self.sim = sim
        self.channel = channel
        self.window_s = window_s
        self.batched = batched
        self.max_batch = max_batch
        self.on_done = on_done
        self.metrics = metrics
        self._pending: list[SlotJob] = []
        self._wake = asyncio.Event()
        self._idle = asyncio.Event()
        self._idle.set()
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="edge-batcher")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    def submit(self, job: SlotJob) -> None:
        self._pending.append(job)
        self._idle.clear()
        self._wake.set()

    async def wait_idle(self, timeout: float) -> bool:
        """Wait until every submitted slot has been answered (graceful shutdown)."""
        try:
            await asyncio.wait_for(self._idle.wait(), timeout)
            return True
        except TimeoutError:
            return False

    async def _run(self) -> None:
        while True:
            await self._wake.wait()
            if self.batched:
                # window 0: one loop pass, so frames already read this pass join the batch
                await asyncio.sleep(self.window_s)
            batch = self._pending[: self.max_batch]
            del self._pending[: len(batch)]
            if not self._pending:
                self._wake.clear()
            if self.batched:
                self._process(batch)
            else:  # same scheduling, one forward per slot: the comparison isolates batching
                for job in batch:
                    self._process([job])
            if not self._pending:
                self._idle.set()
            await asyncio.sleep(0)  # let the streams read and write between batches

    def _process(self, batch: list[SlotJob]) -> None:
        t0 = time.perf_counter()
        try:
            infer_batch(batch, self.policies, self.sim, self.channel)
        except Exception as exc:  # never let one bad batch take the server down
            log.exception("inference failed for a batch of %d slots", len(batch))
            self.metrics.inference_errors.inc()
            for job in batch:
                job.error = f"edge inference error: {type(exc).__name__}"
        self.metrics.inference_seconds.observe(time.perf_counter() - t0)
        self.metrics.batch_size.observe(len(batch))
        for job in batch:
            try:
                self.on_done(job)
            except Exception:
                log.exception("answering slot %d of pair %s failed", job.slot, job.pair.pair_id)
