"""PairCoordinator rules, deterministically (no sockets): which slots are processed, when, with
which latents, and what is counted."""

from __future__ import annotations

import asyncio

import numpy as np

from edge_service.metrics import EdgeMetrics
from edge_service.pairing import PairCoordinator, RoleFrame
from edge_service.store import EdgeStore
from edge_service.strategies import parse_strategy

PRIOR = {"front": np.full(4, -1.0, np.float32), "rear": np.full(4, -2.0, np.float32)}


def make(tmp_path, deadline=0.05):
    jobs = []
    store = EdgeStore(tmp_path / "p.sqlite3", flush_s=3600)
    c = PairCoordinator(
        priors=PRIOR,
        slot_deadline_s=deadline,
        dispatch=jobs.append,
        store=store,
        metrics=EdgeMetrics(),
        default_strategy=lambda _p: parse_strategy("fixed:3", k_min=1, k_max=127),
        initial_k=lambda _s: 3,
    )
    return c, jobs


def rf(slot, value, k=5):
    return RoleFrame(
        slot=slot,
        latent=np.full(4, value, np.float32),
        k=k,
        goal=(1.0, 0.0, 0.0),
        gain_db=None,
        t_up_s=None,
        t_recv=0.0,
    )


def summary(jobs):
    return [
        (j.slot, j.path, j.present, round(float(j.x_front[0]), 4), round(float(j.x_rear[0]), 4))
        for j in jobs
    ]


def run(coro):
    return asyncio.run(coro)


def test_complete_overtaken_superseded_and_late(tmp_path) -> None:
    async def go():
        c, jobs = make(tmp_path, deadline=10)
        p = c.pair("a")
        c.submit(p, "front", rf(0, 0.1), restart=False)
        c.submit(p, "rear", rf(0, 0.2), restart=False)  # complete
        c.submit(p, "rear", rf(2, 0.4), restart=False)  # rear ahead: rear's 1 was lost
        c.submit(p, "front", rf(1, 0.3), restart=False)  # so slot 1 is answered at once
        c.submit(p, "front", rf(2, 0.5), restart=False)  # completes 2
        c.submit(p, "front", rf(3, 0.6), restart=False)
        c.submit(p, "front", rf(4, 0.7), restart=False)  # front runs ahead: 3 and 4 wait
        first = len(jobs)
        c.submit(p, "rear", rf(3, 0.8), restart=False)  # rear merely slow: 3 completes
        c.submit(p, "front", rf(5, 0.0), restart=False)
        c.submit(p, "rear", rf(5, 0.9), restart=False)  # rear's 4 lost: 4 superseded, 5 done
        c.submit(p, "rear", rf(4, 1.0), restart=False)  # arrives after 5: dropped late
        return c, p, jobs, first

    c, p, jobs, first = run(go())
    assert first == 3
    assert summary(jobs) == [
        (0, "complete", ("front", "rear"), 0.1, 0.2),
        (1, "superseded", ("front",), 0.3, 0.4),  # the rear's newest latent
        (2, "complete", ("front", "rear"), 0.5, 0.4),
        (3, "complete", ("front", "rear"), 0.6, 0.8),
        (4, "superseded", ("front",), 0.7, 0.9),
        (5, "complete", ("front", "rear"), 0.0, 0.9),
    ]
    assert p.counts["late"] == 2 and p.counts["dropped_late"] == 1 and p.counts["slots"] == 6
    assert round(float(p.memory.latent["rear"][0]), 4) == 1.0
    assert not p.pending and c.deadlines.live() == 0
    c.store.close()


def test_deadline_uses_prior_then_last_latent(tmp_path, virtual_time) -> None:
    async def go():
        c, jobs = make(tmp_path, deadline=0.05)
        p = c.pair("d")
        c.submit(p, "front", rf(0, 0.1), restart=False)  # rear never heard from: prior
        await asyncio.sleep(0.15)
        c.submit(p, "rear", rf(1, 0.2), restart=False)
        c.submit(p, "front", rf(1, 0.3), restart=False)
        c.submit(p, "front", rf(2, 0.4), restart=False)  # rear silent: its slot-1 latent
        await asyncio.sleep(0.15)
        return c, p, jobs

    c, p, jobs = virtual_time(go())  # the 0.05 s deadlines on a virtual clock
    assert summary(jobs) == [
        (0, "deadline", ("front",), 0.1, -2.0),
        (1, "complete", ("front", "rear"), 0.3, 0.2),
        (2, "deadline", ("front",), 0.4, 0.2),
    ]
    assert p.counts["late"] == 2 and c.deadlines.live() == 0 and not p.pending


def test_restart_and_end_episode(tmp_path) -> None:
    async def go():
        c, jobs = make(tmp_path, deadline=10)
        p = c.pair("r")
        for s in (0, 1):
            c.submit(p, "front", rf(s, 0.1), restart=False)
            c.submit(p, "rear", rf(s, 0.2), restart=False)
        c.submit(p, "front", rf(2, 0.3), restart=False)
        c.submit(p, "rear", rf(0, 0.4), restart=True)  # rear's world reset: 2 flushed first
        c.submit(p, "front", rf(0, 0.5), restart=True)
        c.submit(p, "front", rf(1, 0.6), restart=False)
        c.end_episode(p)  # report arrives with slot 1 half filled: answered now
        c.submit(p, "front", rf(0, 0.7), restart=False)  # numbering starts afresh
        c.submit(p, "rear", rf(0, 0.8), restart=False)
        return jobs

    jobs = run(go())
    assert [(j.slot, j.path) for j in jobs] == [
        (0, "complete"),
        (1, "complete"),
        (2, "superseded"),
        (0, "complete"),
        (1, "superseded"),
        (0, "complete"),
    ]


def stamped(slot, value, *, gain, t_up, goal=None):
    return RoleFrame(slot=slot, latent=np.full(4, value, np.float32), k=5, goal=goal,
                     gain_db=gain, t_up_s=t_up, t_recv=0.0)  # fmt: skip


def test_missing_frame_reuses_last_goal_and_gain_with_the_present_t_up(tmp_path) -> None:
    """ugvedge.slot_rules at the coordinator: a lost front frame -> the last goal and gain the
    edge received, and the front's downlink reports the rear's T_up (its command's delay)."""

    async def go():
        c, jobs = make(tmp_path, deadline=10)
        p = c.pair("g")
        c.submit(p, "front", stamped(0, 0.1, gain=20.0, t_up=0.01, goal=(4.0, 0.1, 0.0)),
                 restart=False)  # fmt: skip
        c.submit(p, "rear", stamped(0, 0.2, gain=-10.0, t_up=0.03), restart=False)
        c.submit(p, "rear", stamped(1, 0.3, gain=-30.0, t_up=0.12), restart=False)
        c.flush(p)  # the front's slot-1 frame was lost
        return c, jobs

    c, jobs = run(go())
    j = jobs[1]
    assert (j.slot, j.present) == (1, ("rear",))
    assert j.goal == (4.0, 0.1, 0.0) and j.gains_db == (20.0, -30.0)
    assert j.t_up_s == {"front": 0.12, "rear": 0.12}
    assert round(float(j.x_front[0]), 4) == 0.1
    c.store.close()


def test_episode_end_forgets_reused_state_and_resets_next_k(tmp_path) -> None:
    """Episodes are independent: after end_episode a missing role gets the prior again, no goal
    or gain, and the pair's next_k (and JoinReply.initial_k) is the strategy's initial k; a
    slot of the old episode that finishes later does not set the new episode's k."""

    async def go():
        c, jobs = make(tmp_path, deadline=10)
        p = c.pair("e")
        c.submit(p, "front", stamped(0, 0.1, gain=20.0, t_up=0.01, goal=(4.0, 0.0, 0.0)),
                 restart=False)  # fmt: skip
        c.submit(p, "rear", stamped(0, 0.2, gain=-10.0, t_up=0.03), restart=False)
        old = jobs[-1]
        old.commands = {"front": (0.5, 0.0), "rear": (0.5, 0.0)}
        old.next_k = (40, 50)
        c.finish(old)
        assert p.next_k == {"front": 40, "rear": 50}
        c.submit(p, "front", stamped(1, 0.3, gain=20.0, t_up=0.01, goal=(3.0, 0.0, 0.0)),
                 restart=False)  # fmt: skip
        c.end_episode(p)  # ReportEpisode with slot 1 half filled: answered now
        flushed = jobs[-1]
        assert p.next_k == {"front": 3, "rear": 3} and c.episode_initial_k(p) == 3
        flushed.commands = {"front": (0.5, 0.0), "rear": (0.5, 0.0)}
        flushed.next_k = (60, 70)
        c.finish(flushed)  # the old episode's slot, inferred after the episode ended
        assert p.next_k == {"front": 3, "rear": 3}
        c.submit(p, "rear", stamped(0, 0.4, gain=-20.0, t_up=0.02), restart=False)
        c.flush(p)  # the new episode's front frame of slot 0 was lost
        return c, jobs

    c, jobs = run(go())
    j = jobs[-1]
    assert (j.slot, j.present) == (0, ("rear",))
    np.testing.assert_array_equal(j.x_front, PRIOR["front"])
    assert j.goal == (0.0, 0.0, 0.0) and j.gains_db == (None, -20.0)
    c.store.close()
