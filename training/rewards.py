"""The paper's rewards r1, r2, r3 as costs (negative), normalized, plus terminal terms.

All terms are computed on the privileged state AFTER the slot's commands ran (s_{t+1}), weights
from ``settings.reward``. Normalizations (each term is about 0..1 per slot before its weight):

r1 (pi1, front navigation) = -(w1 * d_route / D + w2 * |heading error| / pi)
    d_route: route distance left from the front UGV to the zone centre (its goal vector's first
    entry; the paper's straight-line distance goes through shelves in our layouts, see
    docs/DECISIONS.md), D = ``sim.goal_distance_scale_m`` (20 m), clipped to 1; heading error =
    the goal vector's heading error to the route direction (the paper's |phi - phi_tar|).
r2 (pi2, rear conveyance) = -(w3 * e_fr + w4 * e_cr + w5 * p_m)
    e_fr = |plate gap - clamp length| / S: front-rear spacing measured at the plates against the
    box length they must hold (DESIGN.md section 8), S = ``reward.spacing_scale_m`` (0.1 m),
    clipped to 1; e_cr = |dist(box centre, rear centre) - nominal| / S, nominal = that distance
    when clamped straight (hinge offset + plate thickness + half the box), clipped to 1;
    p_m = 1 when |yaw_front - yaw_rear| >= phi_T (the paper's misalignment penalty; the paper
    writes it as -1 inside a cost sum, we keep the sign of a cost: it lowers the reward).
r3 (pi3, k selection) = -(w6 * d_box / D + w7 * max(T_up^f, T_up^r) / T_ref)
    d_box: straight distance box centre - zone centre (the paper's term), D as above, clipped
    to 1; T_ref = ``reward.t_up_scale_s`` (0.2 s, above the worst T_up of a 127-value float32
    frame at -30 dB, about 0.17 s), clipped to 1.

Terminal terms (added, not in the paper, needed because failing early would otherwise end the
stream of per-slot costs and look *better* than finishing): on success +``reward.success_bonus``,
on box_dropped / collision / timeout -``reward.failure_penalty`` (both in settings.reward).
Phase 2 (pi3) uses ``reward.k_success_bonus`` (0) instead of the success bonus: with pi1*, pi2*
frozen nearly every episode succeeds whatever k is chosen, and s3 carries no goal distance, so a
+10 at an unpredictable last slot is pure critic variance that, after PPO's advantage
normalization, drowns r3's per-slot latency term (the first pi3 runs, docs/TRAINING.md); the
failure penalty stays, since failing early must not look cheaper than finishing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from simulator.robot import HINGE_OFFSET_M, PLATE_THICKNESS_M
from simulator.world import Outcome, PrivilegedState
from ugvedge.config import RewardSettings, SimSettings


def wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def nominal_box_to_rear_m(sim: SimSettings) -> float:
    """Box centre to rear chassis centre when clamped straight."""
    return HINGE_OFFSET_M + PLATE_THICKNESS_M + sim.box_size_m[0] / 2.0


@dataclass(frozen=True)
class RewardTerms:
    """The unweighted, normalized terms (for logging) and the weighted totals."""

    d_route: float
    heading: float
    e_fr: float
    e_cr: float
    p_m: float
    r1: float
    r2: float


def control_rewards(st: PrivilegedState, rw: RewardSettings, sim: SimSettings) -> RewardTerms:
    """r1 and r2 on the state after the slot (module docstring)."""
    d_route = min(st.goal[0] / sim.goal_distance_scale_m, 1.0)
    heading = abs(wrap(st.goal[2])) / math.pi
    s = rw.spacing_scale_m
    e_fr = min(abs(st.plate_gap_m - st.clamp_length_m) / s, 1.0)
    d_cr = math.hypot(st.box.pos[0] - st.rear.x, st.box.pos[1] - st.rear.y)
    e_cr = min(abs(d_cr - nominal_box_to_rear_m(sim)) / s, 1.0)
    p_m = 1.0 if abs(wrap(st.front.yaw - st.rear.yaw)) >= math.radians(rw.phi_t_deg) else 0.0
    r1 = -(rw.w1 * d_route + rw.w2 * heading)
    r2 = -(rw.w3 * e_fr + rw.w4 * e_cr + rw.w5 * p_m)
    return RewardTerms(d_route, heading, e_fr, e_cr, p_m, r1, r2)


def k_reward(
    st: PrivilegedState, t_up_s: tuple[float, float], rw: RewardSettings, sim: SimSettings
) -> tuple[float, float, float]:
    """(r3, normalized box distance, normalized max T_up) on the state after the slot."""
    d_box = min(st.box_to_zone_m / sim.goal_distance_scale_m, 1.0)
    t = max(t_up_s)
    t_norm = min(t / rw.t_up_scale_s, 1.0) if math.isfinite(t) else 1.0
    return -(rw.w6 * d_box + rw.w7 * t_norm), d_box, t_norm


def terminal_reward(
    outcome: Outcome | None, rw: RewardSettings, *, success_bonus: float | None = None
) -> float:
    """+success_bonus (``rw.success_bonus`` unless given) on success, -failure_penalty on any
    failure, 0 while running."""
    if outcome is None:
        return 0.0
    bonus = rw.success_bonus if success_bonus is None else success_bonus
    return bonus if outcome.success else -rw.failure_penalty
