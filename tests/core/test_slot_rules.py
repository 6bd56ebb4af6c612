"""The slot rules the edge and the in-process pair share (ugvedge.slot_rules), tested once here;
tests/training/test_pair_loop.py checks that both callers build the same slots from them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ugvedge.slot_rules import (
    FAILSAFE_COMMAND,
    FAILSAFE_DELAY_S,
    NO_GOAL,
    EdgeMemory,
    Received,
    command_apply_time,
    k_after_slot,
    missing_t_up_s,
    observed_gain_db,
    slot_view,
    uplink_drop,
)

PRIORS = {"front": np.full(3, -1.0, np.float32), "rear": np.full(3, -2.0, np.float32)}


def front(value: float, goal=(5.0, 0.1, 0.2), gain: float | None = 10.0, t_up=0.02) -> Received:
    return Received(np.full(3, value, np.float32), goal, gain, t_up)


def rear(value: float, gain: float | None = -20.0, t_up: float | None = 0.05) -> Received:
    return Received(np.full(3, value, np.float32), None, gain, t_up)


def test_complete_slot_uses_each_frame_as_it_is() -> None:
    view = slot_view({"front": front(0.1), "rear": rear(0.2)}, EdgeMemory(), PRIORS)
    assert view.answered and view.present == ("front", "rear")
    assert view.latent["front"][0] == pytest.approx(0.1)
    assert view.latent["rear"][0] == pytest.approx(0.2)
    assert view.goal == (5.0, 0.1, 0.2)
    assert view.gain_db == {"front": 10.0, "rear": -20.0}
    assert view.t_up_s == {"front": 0.02, "rear": 0.05}


def test_missing_role_before_any_frame_gets_prior_unknown_gain_and_no_goal() -> None:
    """Slot 0 of an episode without the front's frame: the edge knows nothing of the front."""
    view = slot_view({"rear": rear(0.2)}, EdgeMemory(), PRIORS)
    assert view.present == ("rear",)
    np.testing.assert_array_equal(view.latent["front"], PRIORS["front"])
    assert view.gain_db["front"] is None
    assert view.goal == NO_GOAL
    # the front's command exists once the rear's frame is in: the rear's T_up
    assert view.t_up_s == {"front": 0.05, "rear": 0.05}


def test_missing_role_reuses_what_the_edge_last_received() -> None:
    memory = EdgeMemory()
    memory.remember("front", front(0.3, goal=(4.0, 0.0, 0.0), gain=20.0))
    memory.remember("rear", rear(0.4, gain=-10.0))
    view = slot_view({"rear": rear(0.5, gain=-30.0, t_up=0.15)}, memory, PRIORS)
    assert view.latent["front"][0] == pytest.approx(0.3)
    assert view.latent["rear"][0] == pytest.approx(0.5)  # present: its own frame
    assert view.goal == (4.0, 0.0, 0.0)  # the last goal received, not the true one
    assert view.gain_db == {"front": 20.0, "rear": -30.0}
    assert view.t_up_s["front"] == 0.15
    # a missing rear: its last latent and gain; the front frame's goal
    view = slot_view({"front": front(0.6, goal=(3.0, 0.0, 0.0), t_up=0.01)}, memory, PRIORS)
    assert view.latent["rear"][0] == pytest.approx(0.4)
    assert view.gain_db["rear"] == -10.0
    assert view.goal == (3.0, 0.0, 0.0)
    assert view.t_up_s == {"front": 0.01, "rear": 0.01}


def test_view_does_not_change_the_memory() -> None:
    memory = EdgeMemory()
    slot_view({"front": front(0.1), "rear": rear(0.2)}, memory, PRIORS)
    assert memory.latent == {} and memory.gain_db == {} and memory.goal is None


def test_unstamped_frames_report_no_gain_and_zero_t_up() -> None:
    """Frames that passed no proxy (no stamp): gain unknown, T_up 0, for the missing role too."""
    view = slot_view({"front": front(0.1, gain=None, t_up=None)}, EdgeMemory(), PRIORS)
    assert view.gain_db == {"front": None, "rear": None}
    assert view.t_up_s == {"front": 0.0, "rear": 0.0}
    assert observed_gain_db(None) == 0.0 and observed_gain_db(-12.5) == -12.5


def test_slot_without_frames_is_not_answered_and_shows_what_the_edge_holds() -> None:
    memory = EdgeMemory()
    memory.remember("rear", rear(0.7))
    view = slot_view({}, memory, PRIORS)
    assert not view.answered and view.present == ()
    np.testing.assert_array_equal(view.latent["front"], PRIORS["front"])
    assert view.latent["rear"][0] == pytest.approx(0.7)
    # rule 3: the UGVs fail safe at once and keep their k
    assert FAILSAFE_COMMAND == (0.0, 0.0) and FAILSAFE_DELAY_S == 0.0
    assert k_after_slot((7, 9), None) == (7, 9)
    assert k_after_slot((7, 9), (3, 127)) == (3, 127)


def test_memory_keeps_the_newest_and_clears_per_episode() -> None:
    memory = EdgeMemory()
    memory.remember("front", front(0.1, goal=(1.0, 0.0, 0.0), gain=5.0))
    memory.remember("front", front(0.2, goal=(2.0, 0.0, 0.0), gain=None))  # unstamped
    memory.remember("rear", Received(None, None, None, None))  # nothing to keep
    assert memory.latent["front"][0] == pytest.approx(0.2)
    assert memory.goal == (2.0, 0.0, 0.0)
    assert memory.gain_db == {"front": 5.0}  # the last *stamped* gain
    assert "rear" not in memory.latent
    memory.clear()
    assert memory.latent == {} and memory.gain_db == {} and memory.goal is None


def test_unknown_role_is_refused() -> None:
    with pytest.raises(ValueError, match="roles"):
        slot_view({"middle": rear(0.1)}, EdgeMemory(), PRIORS)


def test_missing_t_up_is_the_largest_present_one() -> None:
    assert missing_t_up_s([0.01, 0.3]) == 0.3
    assert missing_t_up_s([]) == 0.0


def test_uplink_drop_loss_outage_or_delivered() -> None:
    assert uplink_drop(True, 0.01, 5.0) == "loss"
    assert uplink_drop(False, 5.5, 5.0) == "outage"
    assert uplink_drop(False, math.inf, 5.0) == "outage"
    assert uplink_drop(False, 5.0, 5.0) is None


def test_command_apply_time_is_scan_time_plus_t_up() -> None:
    assert command_apply_time(1.2, 0.05) == pytest.approx(1.25)
    for bad in (math.inf, math.nan, -0.01):
        with pytest.raises(ValueError):
            command_apply_time(1.2, bad)
