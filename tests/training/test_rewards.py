"""Rewards r1, r2, r3 and terminal terms on hand-built states."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from simulator.world import Outcome
from training.rewards import (
    control_rewards,
    k_reward,
    nominal_box_to_rear_m,
    terminal_reward,
)
from ugvedge.config import RewardSettings, SimSettings

SIM = SimSettings()
RW = RewardSettings()


def _state(
    *, goal=(4.0, 0.0, 0.0), gap=None, yaw_f=0.0, yaw_r=0.0, box_to_rear=None, box_to_zone=2.0
):
    d = nominal_box_to_rear_m(SIM) if box_to_rear is None else box_to_rear
    return SimpleNamespace(
        goal=goal,
        plate_gap_m=SIM.box_size_m[0] if gap is None else gap,
        clamp_length_m=SIM.box_size_m[0],
        front=SimpleNamespace(x=2 * d, y=0.0, yaw=yaw_f),
        rear=SimpleNamespace(x=0.0, y=0.0, yaw=yaw_r),
        box=SimpleNamespace(pos=(d, 0.0, 0.2)),
        box_to_zone_m=box_to_zone,
    )


def test_r1_distance_and_heading() -> None:
    t = control_rewards(_state(goal=(4.0, 0.1, 0.0)), RW, SIM)
    assert t.r1 == pytest.approx(-RW.w1 * 4.0 / SIM.goal_distance_scale_m)
    t2 = control_rewards(_state(goal=(4.0, 0.0, math.pi / 2)), RW, SIM)
    assert t2.r1 == pytest.approx(t.r1 - RW.w2 * 0.5)
    far = control_rewards(_state(goal=(100.0, 0.0, 0.0)), RW, SIM)
    assert far.r1 == pytest.approx(-RW.w1)  # clipped to 1


def test_r2_zero_when_clamped_straight() -> None:
    t = control_rewards(_state(), RW, SIM)
    assert t.r2 == pytest.approx(0.0, abs=1e-9)
    assert t.p_m == 0.0


def test_r2_spacing_and_misalignment() -> None:
    gap = control_rewards(_state(gap=SIM.box_size_m[0] + 0.05), RW, SIM)
    assert gap.e_fr == pytest.approx(0.5)
    assert gap.r2 == pytest.approx(-RW.w3 * 0.5)
    off = control_rewards(_state(box_to_rear=nominal_box_to_rear_m(SIM) + 0.5), RW, SIM)
    assert off.e_cr == 1.0  # clipped
    mis = control_rewards(_state(yaw_f=math.radians(RW.phi_t_deg + 1)), RW, SIM)
    assert mis.p_m == 1.0 and mis.r2 == pytest.approx(-RW.w5)
    ok = control_rewards(_state(yaw_f=math.radians(RW.phi_t_deg - 1)), RW, SIM)
    assert ok.p_m == 0.0


def test_r3_weights_and_normalization() -> None:
    r, d, t = k_reward(_state(box_to_zone=2.0), (0.05, 0.1), RW, SIM)
    assert d == pytest.approx(0.1) and t == pytest.approx(0.1 / RW.t_up_scale_s)
    assert r == pytest.approx(-(RW.w6 * 0.1 + RW.w7 * 0.5))
    r_inf, _, t_inf = k_reward(_state(), (math.inf, 0.0), RW, SIM)
    assert t_inf == 1.0 and math.isfinite(r_inf)
    # more latency never pays
    assert (
        k_reward(_state(), (0.01, 0.01), RW, SIM)[0] > k_reward(_state(), (0.1, 0.01), RW, SIM)[0]
    )


def test_terminal_terms() -> None:
    assert terminal_reward(None, RW) == 0.0
    assert terminal_reward(Outcome(True, "success"), RW) == RW.success_bonus
    for reason in ("box_dropped", "collision", "timeout"):
        assert terminal_reward(Outcome(False, reason), RW) == -RW.failure_penalty


def test_phase2_terminal_uses_its_own_success_bonus() -> None:
    assert RW.k_success_bonus == 0.0
    ok, bad = Outcome(True, "success"), Outcome(False, "box_dropped")
    assert terminal_reward(ok, RW, success_bonus=RW.k_success_bonus) == 0.0
    assert terminal_reward(bad, RW, success_bonus=RW.k_success_bonus) == -RW.failure_penalty
