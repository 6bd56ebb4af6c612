"""InProcessPair: the service classes' slot pipeline, deterministic per seed."""

from __future__ import annotations

import numpy as np
import pytest

from edge_service.strategies import parse_strategy
from training.pair_loop import InProcessPair, summarize_episodes, untrained_pair
from ugvedge.config import Settings
from ugvedge.frames import paper_bits


@pytest.fixture(scope="module")
def pair(tiny_settings: Settings) -> InProcessPair:
    p = untrained_pair(tiny_settings, lidar_preset="tiny", corpus_slots=10)
    yield p
    p.close()


def _trajectory(pair: InProcessPair, seed: int, spec: str) -> list[tuple]:
    from simulator.expert import ExpertController

    strat = parse_strategy(spec, k_min=1, k_max=127, seed=3)
    ex = ExpertController(pair.sim)
    fr = pair.reset(seed, k_initial=127)
    out = []
    while True:
        out.append(
            (
                fr.slot,
                fr.k["front"],
                fr.k["rear"],
                fr.t_up_s["front"],
                fr.t_up_s["rear"],
                fr.x_tilde["front"].copy(),
                fr.goal,
                fr.state.box.pos,
            )
        )
        cmd = pair.expert_commands(fr, ex)
        o = pair.apply(fr, cmd)
        pair.set_k(
            *strat.choose(
                pair_id=pair.pair_id,
                slot=fr.slot,
                gains_db=(fr.gain_db["front"], fr.gain_db["rear"]),
                pi3_k=None,
            )
        )
        if o is not None:
            return out
        fr = pair.sense()


def test_same_seed_same_trajectory(pair: InProcessPair) -> None:
    a = _trajectory(pair, 100_001, "random")
    b = _trajectory(pair, 100_001, "random")
    assert len(a) == len(b) > 3
    for ra, rb in zip(a, b, strict=True):
        assert ra[:5] == rb[:5] and ra[6] == rb[6] and ra[7] == rb[7]
        np.testing.assert_array_equal(ra[5], rb[5])
    ks = {r[1] for r in a}
    assert len(ks) > 1  # random k really varied


def test_frames_bits_and_latency_follow_k(pair: InProcessPair) -> None:
    fr = pair.reset(100_002, k_initial=(1, 127))
    assert fr.k == {"front": 1, "rear": 127}
    # the real frame is bigger than the paper's payload count, and grows with k
    assert fr.bits["rear"] > fr.bits["front"]
    assert fr.bits["rear"] > paper_bits(127, "float32")
    assert fr.bits["front"] > paper_bits(1, "float32") + 3 * 32  # + the goal vector
    # T_up = bits / Shannon rate at this slot's gain
    for role in ("front", "rear"):
        assert fr.t_up_s[role] == pytest.approx(
            fr.bits[role] / pair.channel.rate_bps(fr.gain_db[role])
        )
    # LSA at k = 127 of 128 reconstructs the latent closely; k = 1 does not
    err_full = np.abs(fr.x_tilde["rear"] - fr.x["rear"]).max()
    err_one = np.abs(fr.x_tilde["front"] - fr.x["front"]).max()
    assert err_full < err_one


def test_commands_apply_after_t_up(pair: InProcessPair) -> None:
    fr = pair.reset(100_003, k_initial=127)
    before = pair.world.state().front.command
    pair.apply(fr, {"front": (0.5, 0.3), "rear": (0.7, 0.3)})
    after = pair.world.state().front.command
    assert after == (0.5, 0.3) and before != after
    assert pair.world._pending["front"] == []  # applied at scan time + T_up inside the slot


def test_run_episode_and_summary(pair: InProcessPair) -> None:
    strat = parse_strategy("fixed:7", k_min=1, k_max=127)
    st = pair.run_episode(100_004, controller="expert", strategy=strat)
    assert st.mean_k_front == st.mean_k_rear == 7.0
    s = summarize_episodes([st])
    for key in (
        "episodes",
        "success_rate",
        "ci95",
        "mean_k_front",
        "mean_k_rear",
        "mean_t_up_ms",
        "bits_per_slot",
        "compression_ratio",
        "reasons",
    ):
        assert key in s
    assert 0 < s["compression_ratio"] < 0.01
    with pytest.raises(ValueError):
        pair.set_k(0, 5)


@pytest.mark.parametrize("mode", ["markov", "levels", "rayleigh"])
def test_frames_carry_the_episode_seed_and_the_proxy_samples_the_same_channel(
    pair: InProcessPair, monkeypatch: pytest.MonkeyPatch, mode: str
) -> None:
    """The frames the in-process pair builds carry the episode's layout seed; fed to the
    proxy's UplinkModel they get exactly the pair's bits, g(t) and T_up, episode after episode
    (both run ugvedge.channel.episode_channel), and two episodes get different gains."""
    import math

    import training.pair_loop as pl
    import ugv_client.onboard as onboard
    from simulator.expert import ExpertController
    from ugvedge import channel as core_channel
    from uplink_proxy.link import UplinkModel

    assert pl.episode_channel is core_channel.episode_channel  # one function for both paths
    built: list = []
    real = onboard.build_uplink_frame  # the pair frames through the UGV's OnboardStack

    def recording(**kw):
        built.append(real(**kw))
        return built[-1]

    monkeypatch.setattr(onboard, "build_uplink_frame", recording)
    channel = pair.settings.channel.model_copy(update={"mode": mode})
    monkeypatch.setattr(pair, "settings", pair.settings.model_copy(update={"channel": channel}))
    proxy = UplinkModel(channel, max_hold_s=math.inf)
    ex = ExpertController(pair.sim)
    gains = {}
    for seed in (100_005, 100_006):
        fr, seq = pair.reset(seed, k_initial=(9, 40)), []
        for _ in range(4):
            for role, frame in zip(("front", "rear"), built[-2:], strict=True):
                adm = proxy.admit(frame, pair.pair_id, role)
                assert frame.emulation.episode_seed == seed and adm.episode_seed == seed
                assert (adm.slot, adm.role) == (fr.slot, role)
                assert adm.bits == fr.bits[role]
                assert adm.gain_db == fr.gain_db[role]
                assert adm.t_up_s == fr.t_up_s[role]
                seq.append(adm.gain_db)
            if pair.apply(fr, pair.expert_commands(fr, ex)) is not None:
                break
            fr = pair.sense()
        gains[seed] = seq
    assert gains[100_005] != gains[100_006]


def test_dropped_frames_are_filled_in_as_the_pair_coordinator_does(
    pair: InProcessPair, monkeypatch: pytest.MonkeyPatch, tmp_path
) -> None:
    """One set of slot rules, used twice (ugvedge.slot_rules): two in-process episodes under
    40% uplink loss, every frame that reached the edge fed to the served edge's PairCoordinator,
    give the same latents, goal, gains, downlink T_up and present roles as the in-process edge
    view, slot by slot; a slot that lost both frames is processed by neither (in-process: not
    answered, both UGVs fail safe). Nothing carries over from one episode to the next."""
    import asyncio

    from edge_service.metrics import EdgeMetrics
    from edge_service.pairing import PairCoordinator, RoleFrame
    from edge_service.store import EdgeStore
    from simulator.expert import ExpertController
    from ugvedge.config import ROLES

    channel = pair.settings.channel.model_copy(update={"loss_prob": 0.4})
    monkeypatch.setattr(pair, "settings", pair.settings.model_copy(update={"channel": channel}))
    strat = parse_strategy("fixed:12", k_min=1, k_max=127)
    ex = ExpertController(pair.sim)
    seen = {"complete": 0, "one_lost": 0, "both_lost": 0}

    async def go() -> None:
        jobs: list = []
        store = EdgeStore(tmp_path / "rules.sqlite3", flush_s=3600)
        c = PairCoordinator(
            priors=pair.priors, slot_deadline_s=3600, dispatch=jobs.append, store=store,
            metrics=EdgeMetrics(), default_strategy=lambda _p: strat, initial_k=lambda _s: 12,
        )  # fmt: skip
        p = c.pair(pair.pair_id)
        try:
            for seed in (100_007, 100_008):
                c.end_episode(p)  # ReportEpisode of the previous episode
                fr = pair.reset(seed, k_initial=12)
                while True:
                    n = len(jobs)
                    for role in ROLES:
                        if fr.lost[role]:
                            continue
                        c.submit(p, role, RoleFrame(
                            slot=fr.slot, latent=fr.x_tilde[role], k=fr.k[role],
                            goal=fr.goal if role == "front" else None,
                            gain_db=fr.channel_gain_db[role], t_up_s=fr.t_up_s[role],
                            t_recv=0.0,
                        ), restart=False)  # fmt: skip
                    c.flush(p)  # a half slot: processed at once (the deadline, superseded)
                    if not fr.answered:
                        assert len(jobs) == n and all(fr.lost.values())
                        assert fr.apply_delay_s == {"front": 0.0, "rear": 0.0}
                        seen["both_lost"] += 1
                    else:
                        (job,) = jobs[n:]
                        assert job.present == tuple(r for r in ROLES if not fr.lost[r])
                        np.testing.assert_array_equal(job.x_front, fr.x_tilde["front"])
                        np.testing.assert_array_equal(job.x_rear, fr.x_tilde["rear"])
                        assert job.goal == fr.goal
                        assert job.gains_db == (fr.gain_db["front"], fr.gain_db["rear"])
                        assert job.t_up_s == fr.apply_delay_s
                        seen["one_lost" if len(job.present) == 1 else "complete"] += 1
                    o = pair.apply(fr, pair.expert_commands(fr, ex))
                    pair.set_k(*pair.k_after(fr, (12, 12)))
                    if o is not None:
                        break
                    fr = pair.sense()
        finally:
            store.close()

    asyncio.run(go())
    assert seen["complete"] and seen["one_lost"] and seen["both_lost"], seen
    print(f"slots under 40% loss: {seen}")
