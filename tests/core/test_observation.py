"""Observations (shapes, bounds, normalization) and normalized-action -> velocity mapping."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from ugvedge.config import ChannelSettings, SimSettings
from ugvedge.observation import (
    CONTROL_OBS_DIM,
    K_OBS_DIM,
    control_observation,
    front_command,
    front_speed_mps,
    k_observation,
    normalize_gain_db,
    normalize_goal,
    observation_bounds,
    rear_action01,
    rear_command,
)

SIM = SimSettings()


def _x(seed: int, lo: float = 0.0, hi: float = 1.0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(lo, hi, 128).astype(np.float32)


def test_shapes_and_layout() -> None:
    xf, xr = _x(0), _x(1)
    s1 = control_observation(xf, xr, (10.0, math.pi / 2, -math.pi / 4))
    assert s1.shape == (CONTROL_OBS_DIM,) == (259,) and s1.dtype == np.float32
    np.testing.assert_array_equal(s1[:128], xf)
    np.testing.assert_array_equal(s1[128:256], xr)
    np.testing.assert_allclose(s1[256:], [0.5, 0.5, -0.25], atol=1e-7)
    s3 = k_observation(xf, xr, -30.0, 30.0)
    assert s3.shape == (K_OBS_DIM,) == (258,) and s3.dtype == np.float32
    np.testing.assert_allclose(s3[256:], [0.0, 1.0])


def test_batched_inputs() -> None:
    xf = np.stack([_x(i) for i in range(4)])
    xr = np.stack([_x(10 + i) for i in range(4)])
    goals = np.array([[1.0, 0.0, 0.0]] * 4)
    assert control_observation(xf, xr, goals).shape == (4, 259)
    s3 = k_observation(xf, xr, np.array([-30, -10, 10, 30.0]), np.zeros(4))
    assert s3.shape == (4, 258)
    np.testing.assert_allclose(s3[:, 256], [0, 1 / 3, 2 / 3, 1], atol=1e-6)
    with pytest.raises(ValueError, match="batch"):
        control_observation(xf, xr, goals[:2])


@given(
    d=st.floats(0, 1e3),
    b=st.floats(-50, 50),
    h=st.floats(-50, 50),
    gf=st.floats(-200, 200),
    gr=st.floats(-200, 200),
    lo=st.floats(-2, 0.5),
    hi=st.floats(0.5, 3),
)
def test_everything_inside_the_bounds(d, b, h, gf, gr, lo, hi) -> None:
    xf, xr = _x(2, lo, hi), _x(3, lo, hi)  # reconstructions may leave [0, 1]: clipped
    for kind, obs in (
        ("control", control_observation(xf, xr, (d, b, h))),
        ("k", k_observation(xf, xr, gf, gr)),
    ):
        low, high = observation_bounds(kind)
        assert obs.shape == low.shape and np.all(obs >= low) and np.all(obs <= high)


def test_goal_normalization() -> None:
    g = normalize_goal((40.0, 3 * math.pi, -math.pi / 2))
    np.testing.assert_allclose(g, [1.0, -1.0, -0.5], atol=1e-6)  # 3 pi wraps to -pi
    scaled = normalize_goal((5.0, 0.0, 0.0), SIM.model_copy(update={"goal_distance_scale_m": 10.0}))
    assert scaled[0] == pytest.approx(0.5)
    with pytest.raises(ValueError):
        normalize_goal((1.0, 2.0))
    with pytest.raises(ValueError):
        normalize_goal((float("nan"), 0.0, 0.0))


def test_gain_normalization_both_modes() -> None:
    np.testing.assert_allclose(
        normalize_gain_db(np.array([-30, 0, 30, -80, 45.0])), [0, 0.5, 1, 0, 1]
    )
    narrow = ChannelSettings(levels_db=(-10.0, 10.0))
    assert normalize_gain_db(0.0, narrow) == pytest.approx(0.5)
    with pytest.raises(ValueError):
        normalize_gain_db(float("nan"))


def test_front_command_endpoints() -> None:
    assert front_command(0.0, SIM) == (SIM.v_front_mps, -SIM.w_max_radps)
    assert front_command(1.0, SIM) == (SIM.v_front_mps, SIM.w_max_radps)
    assert front_command(np.array([0.5]), SIM) == (SIM.v_front_mps, 0.0)
    assert front_command(7.0, SIM) == front_command(1.0, SIM)  # clipped
    assert front_command(0.5, SIM, slot=SIM.front_ramp_slots - 1) == (SIM.v_front_mps, 0.0)
    assert front_command(-3.0, SIM) == front_command(0.0, SIM)


def test_rear_command_endpoints() -> None:
    # action = [angular, linear]; result = (linear, angular)
    v, dv = SIM.v_front_mps, SIM.rear_dv_max_mps
    assert rear_command([0.5, 0.5], SIM) == (v, 0.0)  # no correction: the convoy speed
    assert rear_command([0.0, 0.0], SIM) == (max(v - dv, 0.0), -SIM.w_max_radps)
    assert rear_command(np.array([1.0, 1.0]), SIM) == (min(v + dv, SIM.v_max_mps), SIM.w_max_radps)
    assert rear_command([0.5, 0.75], SIM) == pytest.approx((v + dv / 2, 0.0))
    assert rear_command([2.0, -1.0], SIM) == (max(v - dv, 0.0), SIM.w_max_radps)
    # during the soft start the correction is around the front's ramped speed
    assert rear_command([0.5, 0.5], SIM, slot=0) == (front_speed_mps(0, SIM), 0.0)
    assert rear_command([0.5, 0.0], SIM, slot=0) == (0.0, 0.0)  # clipped at standstill
    for slot in (0, 5, None):
        for lin, ang in ((0.3, 0.2), (0.45, -0.5)):  # within +-dv of the convoy speed
            a = rear_action01(lin, ang, SIM, slot)
            assert rear_command(a, SIM, slot) == pytest.approx((lin, ang))


def test_bad_actions_refused() -> None:
    with pytest.raises(ValueError, match="NaN"):
        front_command(float("nan"), SIM)
    with pytest.raises(ValueError, match="2 normalized"):
        rear_command([0.5], SIM)
    with pytest.raises(ValueError, match="1 normalized"):
        front_command([0.1, 0.2], SIM)
    with pytest.raises(ValueError, match="x_front and x_rear"):
        control_observation(np.zeros(128), np.zeros(127), (1.0, 0.0, 0.0))


def test_front_soft_start_ramps_to_cruise() -> None:
    n = SIM.front_ramp_slots
    speeds = [front_speed_mps(s, SIM) for s in range(n + 5)]
    assert speeds[0] == pytest.approx(SIM.v_front_mps / n)
    assert all(b >= a for a, b in zip(speeds, speeds[1:], strict=False))  # never slows down
    assert speeds[n - 1 :] == [SIM.v_front_mps] * 6
    assert front_speed_mps(None, SIM) == SIM.v_front_mps
    assert front_speed_mps(0, SIM.model_copy(update={"front_ramp_slots": 0})) == SIM.v_front_mps
    with pytest.raises(ValueError, match="slot"):
        front_speed_mps(-1, SIM)


def test_batch_commands_equal_the_per_slot_ones() -> None:
    from ugvedge.observation import front_commands, rear_commands

    rng = np.random.default_rng(3)
    a1 = rng.uniform(-0.2, 1.2, 40)
    a2 = rng.uniform(-0.2, 1.2, (40, 2))
    slots = rng.integers(0, 3 * SIM.front_ramp_slots, 40)
    f_lin, f_ang = front_commands(a1, SIM, slots)
    r_lin, r_ang = rear_commands(a2, SIM, slots)
    for i in range(40):
        assert (f_lin[i], f_ang[i]) == front_command(a1[i], SIM, int(slots[i]))
        assert (r_lin[i], r_ang[i]) == rear_command(a2[i], SIM, int(slots[i]))
    with pytest.raises(ValueError):
        rear_commands(np.array([[np.nan, 0.5]]), SIM, np.array([0]))
