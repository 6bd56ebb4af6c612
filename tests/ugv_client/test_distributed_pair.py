"""The distributed pair against the in-process pair, and the UGVs' fail-safe when the edge dies.

Stand-in models (untrained policies, synthetic codecs, seeded untrained encoders) on both sides:
these tests check that two implementations of one pipeline agree and that the link failure path
works, not what the policies do.
"""

from __future__ import annotations

import asyncio
import json
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import pytest

from edge_service.background import EdgeInThread
from edge_service.loading import load_models
from edge_service.strategies import parse_strategy
from ugvedge.config import ROLES
from ugvedge_cli.stack import Launcher
from ugvedge_cli.supervisor import Child
from uplink_proxy.server import start_proxy_server

SEED = 200_003
EPISODES = 8  # of the loss test (stand-in policies drop the box within a few slots)
# distributed == in-process under loss: channel seed 5 drops, in these episodes from SEED, one
# frame of 3 slots and both frames of 2 (stand-in episodes last 2-3 slots)
LOSS_CHANNEL_SEED = 5
LOSS_EPISODES = 3


async def _run_distributed(dist, s, seed: int, episodes: int = 1):
    """Run ``episodes`` episodes from ``seed`` on a full loopback stack; the proxy's admissions
    (every frame's pair, role, slot, episode seed, bits, g and T_up) are recorded."""
    world, rec = await dist.start_world(s)
    admitted: list = []
    proxy = await start_proxy_server(
        s, serve_metrics=False, on_forward=lambda f: admitted.append(f.admission),
        on_drop=admitted.append,
    )  # fmt: skip
    codecs, policies = load_models(s)
    edge = EdgeInThread(s, codecs=codecs, policies=policies).start()
    clients = dist.start_clients(s, episodes=episodes, seed_start=seed)
    try:
        await asyncio.wait_for(clients.tasks[0], 120 * episodes)  # the front ends after them
    finally:
        await clients.stop()
        await proxy.stop(0.2)
        edge.stop()
        await world.stop()
    return clients, rec, admitted


@dataclass
class LocalRun:
    """What ``_run_in_process`` records: per-episode stats; every command the world receives as
    (episode, slot, role, v, w) and as (episode, slot, role, apply time, slot it answers); every
    frame's channel as (episode seed, slot, role) -> (bits, g, T_up) and whether the uplink
    dropped it."""

    stats: list
    cmds: list
    applies: list
    channel: dict
    dropped: dict


def _run_in_process(dist, s, seeds: list[int]) -> LocalRun:
    """The same episodes through InProcessPair (the UGV processes' own encoders and codecs)."""
    from training.pair_loop import InProcessPair

    stacks = dist.onboard_stacks(s)
    codecs, policies = load_models(s)
    pair = InProcessPair(
        s,
        {r: stacks[r].encoder for r in ROLES},
        {r: stacks[r].codec for r in ROLES},
        lidar_preset="tiny",
    )
    run = LocalRun([], [], [], {}, {})
    original_set, original_apply = pair.world.set_command, pair.apply
    episode = 0

    def recording_set(role, linear, angular, apply_at, *, slot=None):
        run.cmds.append((episode, pair.world.slot, role, float(linear), float(angular)))
        run.applies.append((episode, pair.world.slot, role, float(apply_at), slot))
        return original_set(role, linear, angular, apply_at, slot=slot)

    def recording_apply(frames, commands):
        for r in ROLES:
            key = (pair.seed, frames.slot, r)
            run.channel[key] = (frames.bits[r], frames.channel_gain_db[r], frames.t_up_s[r])
            run.dropped[key] = frames.lost[r]
        return original_apply(frames, commands)

    pair.world.set_command = recording_set  # type: ignore[method-assign]
    pair.apply = recording_apply  # type: ignore[method-assign]
    strategy = parse_strategy(s.edge.default_strategy, k_min=s.codec.k_min, k_max=s.codec.k_max)
    try:
        for seed in seeds:
            episode += 1
            run.stats.append(
                pair.run_episode(seed, controller="policies", policies=policies, strategy=strategy)
            )
    finally:
        pair.close()
    return run


def _failsafe_slots(clients) -> dict[str, list]:
    """(episode, slot) of every fail-safe stop per UGV in a distributed run."""
    return {
        r: list(c.stats.failsafe_slots)
        for r, c in (("front", clients.front), ("rear", clients.rear))
        if c is not None and c.stats.failsafe_stops
    }


def _assert_same_commands(dist_cmds: list, local_cmds: list) -> None:
    assert len(dist_cmds) == len(local_cmds)
    for a, b in zip(sorted(dist_cmds), sorted(local_cmds), strict=True):
        assert a[:3] == b[:3]
        assert a[3:] == pytest.approx(b[3:], abs=1e-6), (a, b)


def _assert_same_apply_times(dist_applies: list, local_applies: list) -> None:
    """Every command takes effect at the same sim time, tagged with the same slot."""
    assert len(dist_applies) == len(local_applies)
    for a, b in zip(sorted(dist_applies), sorted(local_applies), strict=True):
        assert (a[:3], a[4]) == (b[:3], b[4]), (a, b)
        assert a[3] == pytest.approx(b[3], abs=1e-9), (a, b)


def _shipped_models() -> Path | None:
    """models/ when it holds every trained artifact a run needs, else None."""
    from ugvedge.config import load_settings
    from ugvedge_cli.stack import missing_artifacts

    s = load_settings()
    return None if missing_artifacts(s) else Path(s.paths.models_dir).resolve()


@pytest.mark.slow
@pytest.mark.parametrize(
    "models",
    ["stand-in", "shipped"],
)
def test_distributed_run_equals_in_process_pair(
    tmp_path: Path, stand_in_models: Path, dist, models: str
):
    """Same seed -> same outcome, slot count, k and every command the world receives. The
    proxy runs the configured channel settings: it keys the channel by the frames' episode
    seed, as the in-process pair does."""
    models_dir = stand_in_models if models == "stand-in" else _shipped_models()
    if models_dir is None:
        pytest.skip("no trained artifacts shipped in models/ yet")
    s = dist.stack_settings(tmp_path, models_dir)
    clients, rec, admitted = asyncio.run(_run_distributed(dist, s, SEED))
    # the comparison presumes lock-step: no UGV fell back to its fail-safe
    assert not _failsafe_slots(clients), _failsafe_slots(clients)
    result = clients.front.stats.episode_results[0]
    dist_cmds = [c for c in rec.commands if c[0] == 1]

    local = _run_in_process(dist, s, [SEED])
    (st,) = local.stats

    assert result["outcome"] == ("success" if st.success else "failure")
    assert result["reason"] == st.reason
    assert result["slots"] == st.slots > 0
    assert len(dist_cmds) == 2 * st.slots
    _assert_same_commands(dist_cmds, local.cmds)
    _assert_same_apply_times([a for a in rec.apply_times if a[0] == 1], local.applies)
    assert {(a.episode_seed, a.slot, a.role) for a in admitted} == set(local.channel)


@pytest.mark.slow
def test_back_to_back_episodes_distributed_equal_in_process(
    tmp_path: Path, stand_in_models: Path, dist
):
    """Two episodes in a row: every episode has its own channel realization (slots restart at
    0, the channel is keyed by the episode's layout seed), and the distributed run equals the
    in-process one in both: outcomes, slot counts, commands and every frame's bits, g and T_up.
    The drl strategy (k varies per slot): both paths start every episode at the strategy's
    initial k (ugvedge.slot_rules, rule 5), so the second episode does not inherit the first's
    last next_k."""
    s = dist.stack_settings(tmp_path, stand_in_models, edge={"default_strategy": "drl"})
    seeds = [SEED, SEED + 1]
    clients, rec, admitted = asyncio.run(_run_distributed(dist, s, SEED, episodes=2))
    results = clients.front.stats.episode_results
    local = _run_in_process(dist, s, seeds)
    stats, local_cmds, channel = local.stats, local.cmds, local.channel

    assert [r["seed"] for r in results] == seeds
    for r, st in zip(results, stats, strict=True):
        assert (r["outcome"], r["reason"], r["slots"]) == (
            "success" if st.success else "failure",
            st.reason,
            st.slots,
        )
        assert st.slots > 0
    _assert_same_commands([c for c in rec.commands if c[0] in (1, 2)], local_cmds)
    _assert_same_apply_times([a for a in rec.apply_times if a[0] in (1, 2)], local.applies)
    assert all(a.drop is None for a in admitted)
    dist_channel = {(a.episode_seed, a.slot, a.role): (a.bits, a.gain_db, a.t_up_s)
                    for a in admitted}  # fmt: skip
    assert len(dist_channel) == len(admitted) == 2 * sum(st.slots for st in stats)
    assert dist_channel.keys() == channel.keys()
    for key, (bits, g, t_up) in channel.items():
        got = dist_channel[key]
        assert got[:2] == (bits, g), key
        assert got[2] == pytest.approx(t_up, rel=1e-12), key
    # the two episodes' slots 0.. see different gains (the channel is keyed by the episode seed)
    n = min(st.slots for st in stats)
    per_episode = [[channel[(seed, t, r)][1] for t in range(n) for r in ROLES] for seed in seeds]
    assert per_episode[0] != per_episode[1]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_distributed_run_equals_in_process_pair_under_20pct_uplink_loss(
    tmp_path: Path, stand_in_models: Path, dist
):
    """20% uplink loss: the proxy drops frames, and the edge (PairCoordinator) and the
    in-process pair fill them in by the same rules (ugvedge.slot_rules). Same seeds -> same
    outcomes and slot counts; the same frames dropped; every frame's bits (so its k), g and
    T_up; every command the world receives, when it takes effect and the slot it answers; the
    stale commands the world discarded. A slot with one frame dropped is answered at the edge's
    slot deadline (the dropped role's command at the present frame's T_up); a slot with both
    dropped is never answered, and both UGVs fail safe (zero velocity at once, k kept) in
    exactly those slots. The drl strategy: k varies, every episode starts at its initial k."""
    # the edge's slot deadline answers a half slot; each UGV's downlink deadline (longer) ends a
    # slot nobody answers; both far beyond any hold here, so timing never decides the outcome
    s = dist.stack_settings(
        tmp_path, stand_in_models, channel={"loss_prob": 0.2, "seed": LOSS_CHANNEL_SEED},
        service={"ugv_downlink_deadline_s": 4.0}, edge={"slot_deadline_s": 1.5,
                                                        "default_strategy": "drl"},
    )  # fmt: skip
    seeds = [SEED + i for i in range(LOSS_EPISODES)]
    clients, rec, admitted = asyncio.run(_run_distributed(dist, s, SEED, episodes=LOSS_EPISODES))
    local = _run_in_process(dist, s, seeds)

    results = clients.front.stats.episode_results
    assert [r["seed"] for r in results] == seeds
    for r, st in zip(results, local.stats, strict=True):
        assert (r["outcome"], r["reason"], r["slots"]) == (
            "success" if st.success else "failure",
            st.reason,
            st.slots,
        )
    # the same frames, the same channel, the same drops
    dist_channel = {(a.episode_seed, a.slot, a.role): (a.bits, a.gain_db, a.t_up_s)
                    for a in admitted}  # fmt: skip
    assert len(dist_channel) == len(admitted) == 2 * sum(st.slots for st in local.stats)
    assert dist_channel.keys() == local.channel.keys()
    for key, (bits, g, t_up) in local.channel.items():
        got = dist_channel[key]
        assert got[:2] == (bits, g), key
        assert got[2] == pytest.approx(t_up, rel=1e-12), key
    dist_dropped = {(a.episode_seed, a.slot, a.role): a.drop is not None for a in admitted}
    assert dist_dropped == local.dropped
    per_slot: dict[tuple[int, int], int] = {}
    for (seed, slot, _role), dropped in local.dropped.items():
        per_slot[(seed, slot)] = per_slot.get((seed, slot), 0) + dropped
    one = sorted(k for k, n in per_slot.items() if n == 1)
    both = sorted(k for k, n in per_slot.items() if n == 2)
    assert one and both, (one, both)  # both paths of the rules are exercised
    # fail-safe exactly where no frame reached the edge (world episode i = seeds[i - 1])
    for c in (clients.front, clients.rear):
        assert sorted((seeds[ep - 1], slot) for ep, slot in c.stats.failsafe_slots) == both
    n = LOSS_EPISODES
    _assert_same_commands([c for c in rec.commands if 1 <= c[0] <= n], local.cmds)
    _assert_same_apply_times([a for a in rec.apply_times if 1 <= a[0] <= n], local.applies)
    assert rec.episode_stale()[:n] == [st.stale_commands for st in local.stats]
    print(
        f"loss 20%: {len(admitted)} frames, one dropped in slots {one}, both in {both}; "
        f"distributed == in-process over {n} episodes"
    )


def _globals(s) -> list[str]:
    """`--set` options giving a child process this test stack's settings."""
    sv = s.service
    sets = {
        "paths.models_dir": s.paths.models_dir, "paths.db_path": s.paths.db_path,
        "service.edge_port": sv.edge_port, "service.admin_port": sv.admin_port,
        "service.proxy_port": sv.proxy_port, "service.world_port": sv.world_port,
        "sim.lidar_preset": s.sim.lidar_preset, "sim.max_slots": s.sim.max_slots,
        "service.ugv_downlink_deadline_s": sv.ugv_downlink_deadline_s,
        "service.ugv_backoff_initial_s": sv.ugv_backoff_initial_s,
        "service.ugv_backoff_max_s": sv.ugv_backoff_max_s,
        "edge.slot_deadline_s": s.edge.slot_deadline_s,
        "edge.store_flush_s": s.edge.store_flush_s,
        "edge.ugv_lost_abort_s": s.edge.ugv_lost_abort_s,
    }  # fmt: skip
    return [a for k, v in sets.items() for a in ("--set", f"{k}={v}")]


def _launcher(s, tmp_path: Path) -> Launcher:
    """The stack launcher, its children on this test stack's settings."""
    return Launcher(s, tmp_path / "logs", globals_=_globals(s))


def _start_edge_process(launcher: Launcher, tag: str) -> Child:
    child, info = launcher.start_edge(f"edge-{tag}", timeout_s=90)
    assert info["grpc_port"] == launcher.settings.service.edge_port
    return child


def _start_proxy_process(launcher: Launcher, tag: str) -> Child:
    child = launcher.start_service(f"proxy-{tag}", ["proxy", "--no-metrics"])
    launcher.wait_healthy(["proxy"], timeout_s=90)
    return child


def _rest(s, path: str):
    with urllib.request.urlopen(f"http://127.0.0.1:{s.service.admin_port}{path}", timeout=10) as r:
        return json.loads(r.read())


async def _wait(pred, timeout_s: float, what: str) -> None:
    t0 = time.monotonic()
    while not pred():
        assert time.monotonic() - t0 < timeout_s, what
        await asyncio.sleep(0.02)


def _check_stopped_within_two_slots(rec, n_before: int, kill_ep: int, kill_slot: int, roles):
    """After the kill: each role's first zero command is for the slot in flight or the next
    (the downlink in flight may have beaten the kill); nothing but zero after that."""
    during = rec.commands[n_before:]
    for role in roles:
        mine = [c for c in during if c[2] == role]
        late = [c for c in mine if c[0] != kill_ep or c[1] > kill_slot + 1]
        assert all(c[3] == 0.0 and c[4] == 0.0 for c in late), late
        zero = [c for c in mine if c[3] == 0.0 and c[4] == 0.0]
        assert zero and zero[0][0] == kill_ep, (kill_slot, mine)
        assert zero[0][1] <= kill_slot + 1, (kill_slot, mine)


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("victim", ["edge", "proxy"])
def test_killing_edge_or_proxy_stops_both_ugvs_they_rejoin_nothing_stored_lost(
    tmp_path, stand_in_models, dist, victim
):
    """SIGKILL the edge (or the proxy) mid-episode, after some episodes are stored: both UGVs
    command zero velocity within 2 slots and nothing else while it is gone; once it is back
    they rejoin and drive again; every episode and stat stored before the kill is still in
    SQLite, and no episode is counted twice."""
    # an outage shorter than the lost-UGV abort timeout aborts nothing; a loaded machine can
    # take over 10 s (the default) to restart a process, so the timeout is out of reach here
    s = dist.stack_settings(
        tmp_path, stand_in_models, sim={"max_slots": 12}, edge={"ugv_lost_abort_s": 300.0}
    )

    async def scenario():
        world, rec = await dist.start_world(s)
        edge_t = proxy = None
        launcher = _launcher(s, tmp_path)
        if victim == "edge":
            proc = _start_edge_process(launcher, "a")
            proxy = await start_proxy_server(s, serve_metrics=False)
        else:
            codecs, policies = load_models(s)
            edge_t = EdgeInThread(s, codecs=codecs, policies=policies).start()
            proc = await asyncio.to_thread(_start_proxy_process, launcher, "a")
        clients = dist.start_clients(s, episodes=1000, seed_start=SEED)
        front, rear = clients.front, clients.rear
        try:
            await _wait(lambda: front.stats.episodes_reported >= 2, 180, "no episodes stored")
            # kill while both UGVs have a frame in flight (mid-slot, mid-episode)
            await _wait(
                lambda: front.stats.awaiting_downlink and rear.stats.awaiting_downlink
                and world.clock.snapshot().slot <= 1 and not world.clock.snapshot().done,
                60, "the pair never got going",
            )  # fmt: skip
            before_eps = (await asyncio.to_thread(_rest, s, "/v1/episodes?limit=1000"))["episodes"]
            before_stats = await asyncio.to_thread(_rest, s, "/v1/stats")
            kill_ep, kill_slot = rec.episode, world.clock.snapshot().slot
            n_before = len(rec.commands)
            launcher.kill(proc)
            t_kill = time.monotonic()
            await _wait(lambda: min(front.stats.failsafe_stops, rear.stats.failsafe_stops) >= 1,
                        10, "no fail-safe within 10 s")  # fmt: skip
            fail_s = time.monotonic() - t_kill
            await asyncio.sleep(1.0)  # the UGVs are retrying Join now
            _check_stopped_within_two_slots(rec, n_before, kill_ep, kill_slot, ROLES)
            # it comes back on the same ports: both UGVs rejoin and drive again
            # (counted before the restart: a UGV may rejoin before the restart call returns)
            joins = {c: c.stats.joins for c in (front, rear)}
            start = _start_edge_process if victim == "edge" else _start_proxy_process
            await asyncio.to_thread(start, launcher, "b")
            slots, reported = front.stats.slots, front.stats.episodes_reported
            await _wait(lambda: front.stats.slots >= slots + 3 and rear.stats.slots >= 3, 60,
                        "UGVs did not resume")  # fmt: skip
            for c, j in joins.items():
                assert c.stats.joins >= j + 1 and c.stats.reconnects >= 1
            await _wait(lambda: front.stats.episodes_reported >= reported + 2, 180,
                        "no episodes after the restart")  # fmt: skip
            after_eps = (await asyncio.to_thread(_rest, s, "/v1/episodes?limit=1000"))["episodes"]
            after_stats = await asyncio.to_thread(_rest, s, "/v1/stats")
            n_reported = front.stats.episodes_reported
        finally:
            await clients.stop()
            if proxy is not None:
                await proxy.stop(0.2)
            await world.stop()
            launcher.stop_all()
            if edge_t is not None:
                edge_t.stop()
        return before_eps, before_stats, after_eps, after_stats, n_reported, fail_s

    before_eps, before_stats, after_eps, after_stats, n_reported, fail_s = asyncio.run(scenario())
    by_id = {e["id"]: e for e in after_eps}
    assert len(before_eps) >= 2
    for e in before_eps:  # every episode stored before the kill, unchanged
        assert by_id[e["id"]] == e
    seeds = [e["seed"] for e in after_eps]
    assert len(set(seeds)) == len(seeds) == len(after_eps) == n_reported  # none twice
    assert after_stats["episodes"] == len(after_eps) and after_stats["aborted"] == 0
    for role in ROLES:
        assert after_stats["k"][role]["frames"] > before_stats["k"][role]["frames"]
    print(
        f"{victim} killed: fail-safe after {fail_s * 1e3:.0f} ms; episodes before "
        f"{len(before_eps)}, after {len(after_eps)} (all {len(seeds)} seeds distinct)"
    )


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_killing_a_ugv_stops_its_partner_and_aborts_the_episode(tmp_path, stand_in_models, dist):
    """SIGKILL the front UGV's process mid-episode: the rear commands zero velocity within 2
    slots (the edge answers its slots with stop at once), the edge stores the episode as
    `aborted` with reason front_lost, and another pair on the same edge keeps being served."""
    s = dist.stack_settings(
        tmp_path, stand_in_models, service={"world_slot_deadline_s": 1.0},
        edge={"ugv_lost_abort_s": 1.0},
    )  # fmt: skip
    s1 = s.model_copy(deep=True)  # the other pair: its own world
    s1.service.world_port = dist.free_port()

    async def scenario():
        world, rec = await dist.start_world(s)
        world1, _ = await dist.start_world(s1)
        codecs, policies = load_models(s)
        edge = EdgeInThread(s, codecs=codecs, policies=policies).start()
        proxy = await start_proxy_server(s, serve_metrics=False)
        launcher = _launcher(s, tmp_path)
        front_proc = launcher.start_service("ugv-front", [
            "ugv", "--role", "front", "--pair", "0", "--allow-untrained-encoder",
            "--episodes", "0", "--seed-start", str(SEED),
        ])  # fmt: skip
        rear = dist.start_clients(s, episodes=0, seed_start=SEED, roles=("rear",))
        other = dist.start_clients(s1, episodes=1000, seed_start=SEED + 1, pair_id="pair-1")
        try:
            r = rear.rear
            # (stand-in policies drop the box within 2-3 slots: kill in an episode's first, so
            # that a slot after the one in flight still comes)
            await _wait(lambda: r.stats.slots >= 3 and r.stats.awaiting_downlink
                        and world.clock.snapshot().slot == 0 and not world.clock.snapshot().done,
                        180, "pair-0 never got going")  # fmt: skip
            kill_ep, kill_slot = rec.episode, world.clock.snapshot().slot
            n_before = len(rec.commands)
            launcher.kill(front_proc)
            t_kill = time.monotonic()
            # the rear's next slots come (world deadline) and are answered with stop, until the
            # episode ends (the front's last command holds: the box may drop a slot later)
            await _wait(lambda: world.clock.snapshot().done
                        or any(c[2] == "rear" and c[1] >= kill_slot + 2
                               for c in rec.commands[n_before:]), 30,
                        "the world did not move on")  # fmt: skip
            _check_stopped_within_two_slots(rec, n_before, kill_ep, kill_slot, ["rear"])
            assert r.stats.edge_stops >= 1
            eps: list = []

            def aborted() -> bool:
                eps[:] = [e for e in _rest(s, "/v1/episodes?pair=pair-0")["episodes"]
                          if e["outcome"] == "aborted"]  # fmt: skip
                return bool(eps)

            await _wait_thread(aborted, 30, "no aborted episode")
            abort_s = time.monotonic() - t_kill
            other_slots = other.front.stats.slots
            await _wait(lambda: other.front.stats.slots >= other_slots + 5, 60,
                        "the other pair is not served")  # fmt: skip
            return eps, abort_s, other.front.stats.failsafe_stops
        finally:
            launcher.stop_all()
            await rear.stop()
            await other.stop()
            await proxy.stop(0.2)
            edge.stop()
            await world.stop()
            await world1.stop()

    eps, abort_s, other_failsafes = asyncio.run(scenario())
    assert len(eps) == 1 and eps[0]["reason"] == "front_lost" and eps[0]["edge_slots"] >= 1
    assert other_failsafes == 0
    print(f"front UGV killed: episode aborted after {abort_s:.2f} s ({eps[0]['reason']})")


async def _wait_thread(pred, timeout_s: float, what: str) -> None:
    t0 = time.monotonic()
    while not await asyncio.to_thread(pred):
        assert time.monotonic() - t0 < timeout_s, what
        await asyncio.sleep(0.1)


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("channel_seed", [11, 21])
def test_uplink_loss_20pct_reuses_latents_and_late_counts_match_drops(
    tmp_path, stand_in_models, dist, channel_seed
):
    """The proxy drops 20% of frames: the episode goes on (a slot missing a frame is processed
    with that role's last latent at the slot deadline), and the edge's late-frame counters
    equal the drops, less the frames of slots where both frames were dropped (no frame of
    those reaches the edge; both UGVs fail safe and go on with the next slot).

    The proxy's loss is keyed by (channel seed, pair, episode seed, role, slot)
    (ugvedge.channel.episode_channel), so each channel seed gives one loss pattern per episode:
    seed 21 drops single frames only here, seed 11 also both frames of some slots."""
    s = dist.stack_settings(
        tmp_path, stand_in_models, sim={"max_slots": 60},
        channel={"loss_prob": 0.2, "seed": channel_seed},
        service={"ugv_downlink_deadline_s": 2.0}, edge={"slot_deadline_s": 1.0},
    )  # fmt: skip
    admitted: list = []  # (episode seed, role, slot, dropped) as the proxy admitted them

    async def scenario():
        world, rec = await dist.start_world(s)
        proxy = await start_proxy_server(
            s, serve_metrics=False,
            on_drop=lambda a: admitted.append((a.episode_seed, a.role, a.slot, True)),
            on_forward=lambda f: admitted.append(
                (f.admission.episode_seed, f.admission.role, f.admission.slot, False)
            ),
        )  # fmt: skip
        codecs, policies = load_models(s)
        edge = EdgeInThread(s, codecs=codecs, policies=policies).start()
        clients = dist.start_clients(s, episodes=EPISODES, seed_start=SEED)
        try:
            await asyncio.wait_for(clients.tasks[0], 400)
            stats = await asyncio.to_thread(_rest, s, "/v1/stats")
            pair = await asyncio.to_thread(_rest, s, "/v1/pairs/pair-0")
            metrics = await asyncio.to_thread(
                lambda: (
                    urllib.request.urlopen(
                        f"http://127.0.0.1:{s.service.admin_port}/metrics", timeout=10
                    )
                    .read()
                    .decode()
                )
            )
            name = "ugvedge_proxy_frames_dropped_total"
            dropped = {r: proxy.metrics.value(name, {"role": r, "reason": "loss"})
                       for r in ROLES}  # fmt: skip
            return clients, stats, pair, metrics, dropped
        finally:
            await clients.stop()
            await proxy.stop(0.2)
            edge.stop()
            await world.stop()

    clients, stats, pair, metrics, dropped = asyncio.run(scenario())
    results = clients.front.stats.episode_results
    assert len(results) == EPISODES  # every episode went on to its end and was reported
    assert all(r["outcome"] in ("success", "failure") and r["slots"] > 0 for r in results)
    # key each admitted frame by (episode seed, slot): a role's slots restart at 0 per episode
    drops: dict[tuple[int, int], set[str]] = {}
    for seed, role, slot, was_dropped in admitted:
        if was_dropped:
            drops.setdefault((seed, slot), set()).add(role)
    assert {a[0] for a in admitted} == {r["seed"] for r in results}
    n_drop = {r: sum(r in v for v in drops.values()) for r in ROLES}
    both = sum(len(v) == 2 for v in drops.values())
    assert {r: float(n) for r, n in n_drop.items()} == dropped  # the proxy's own counters
    assert sum(n_drop.values()) >= 5, n_drop
    expected_late = sum(n_drop.values()) - 2 * both
    assert stats["frames"]["late"] == pair["counts"]["late"] == expected_late, (stats, both)
    for role in ROLES:
        n = n_drop[role] - both
        assert f'ugvedge_edge_frames_late_total{{role="{role}"}} {float(n)}' in metrics
    assert stats["frames"]["dropped_late"] == 0 and stats["aborted"] == 0
    assert stats["episodes"] == EPISODES
    if channel_seed == 11:
        assert both > 0  # the both-lost path is exercised
    print(
        f"loss 20% (seed {channel_seed}): {len(admitted)} frames, "
        f"{sum(n_drop.values())} dropped {n_drop} "
        f"({both} slots lost both); edge late {stats['frames']['late']} = expected "
        f"{expected_late}; {EPISODES} episodes all reported"
    )
