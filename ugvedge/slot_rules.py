"""What a pair slot is made of when frames are missing: the rules the edge and the in-process
pair share (DESIGN.md sections 3 and 7; docs/EDGE.md "Slot rules").

``edge_service.pairing.PairCoordinator`` (the served edge) and ``training.pair_loop.InProcessPair``
(training and evaluation) both build every slot through ``slot_view`` and keep what they reuse in
an ``EdgeMemory``, so training sees exactly what the served edge gets. The rules:

1. **Which frames reach the edge** (``uplink_drop``): a frame is dropped on the uplink when the
   channel loses it (``channel.loss_prob``) or its T_up is not finite or longer than the longest
   hold the proxy emulates (``service.proxy_max_hold_s``: an outage). The in-process pair calls
   it, and so does the proxy (``uplink_proxy.link.UplinkModel.admit``).
2. **A slot the edge answers** (at least one of its frames reached the edge). A present role
   uses its own frame: its decompressed latent, its stamped gain (None when the frame passed no
   proxy) and its stamped T_up (0 when unstamped). A *missing* role uses
   - latent: its newest decompressed latent of the episode, the codec mean (``priors``) before
     its first frame;
   - gain: its last stamped gain of the episode, None ("unknown", as an unstamped frame) before
     any; consumers read None as an unstamped frame (``observed_gain_db``: 0 dB, the middle of
     the paper's levels, in the policies' observation; a good channel for ``greedy``);
   - T_up: the largest T_up among the slot's present frames (``missing_t_up_s``). The slot's
     commands exist only once the edge holds the frames it computed them from (the downlink is
     neglected, DESIGN.md section 2), so the missing role's command takes effect then. It is
     neither 0 (losing a frame would then make a command arrive sooner than sending it) nor the
     lost frame's own T_up (the proxy dropped that frame with its stamp: the edge cannot know it).
   The goal vector is the front frame's when present, else the last goal the edge received this
   episode, else ``NO_GOAL``: the edge cannot know the true goal of a frame it never got.
3. **A slot none of whose frames reached the edge**: the edge never hears of it, so no downlink
   comes; each UGV's downlink deadline passes and it fails safe: ``FAILSAFE_COMMAND`` (zero
   velocity) effective at once (``FAILSAFE_DELAY_S`` after the scan), and it keeps the slot's k
   for the next slot (``k_after_slot``). The memory is unchanged (nothing arrived).
4. **When a command takes effect**: at scan time + the T_up its downlink reports
   (``command_apply_time``); until then the previous command holds. A command for an older slot
   than the command already in force is discarded and counted (``simulator.world``).
5. **Episodes are independent**: the memory starts empty every episode (``EdgeMemory.clear``),
   and slot 0 of every episode uses the strategy's initial k (``edge_service.strategies.
   initial_k``), which the edge returns as ``JoinReply.initial_k``; the k of slot t + 1 is the
   ``next_k`` answering slot t. So an episode's result does not depend on the episodes run
   before it, which paired evaluation by seed needs.

The core imports only the core (DESIGN.md section 11): these are pure functions and plain data.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from ugvedge.config import ROLES

Goal = tuple[float, float, float]
Ks = tuple[int, int]
DropReason = Literal["loss", "outage"]

NO_GOAL: Goal = (0.0, 0.0, 0.0)  # the goal vector before the edge received any front frame
UNKNOWN_GAIN_DB = 0.0  # how the policies' observation reads an unknown gain: mid-level
FAILSAFE_COMMAND: tuple[float, float] = (0.0, 0.0)  # (linear m/s, angular rad/s)
FAILSAFE_DELAY_S = 0.0  # a fail-safe stop takes effect at once


class Arrival(Protocol):
    """One frame as the edge received it (``edge_service.pairing.RoleFrame`` is one)."""

    @property
    def latent(self) -> np.ndarray | None: ...
    @property
    def goal(self) -> Goal | None: ...
    @property
    def gain_db(self) -> float | None: ...
    @property
    def t_up_s(self) -> float | None: ...


@dataclass(frozen=True, slots=True)
class Received:
    """A frame that reached the edge, as the in-process pair builds it (no transport)."""

    latent: np.ndarray | None  # None: the caller does not encode (nobody reads latents)
    goal: Goal | None  # the front's goal vector; None for the rear
    gain_db: float | None  # the proxy's stamp; None: the frame passed no proxy
    t_up_s: float | None


@dataclass(slots=True)
class EdgeMemory:
    """What the edge reuses for a missing frame, per pair and episode (rule 2)."""

    latent: dict[str, np.ndarray] = field(default_factory=dict)
    gain_db: dict[str, float] = field(default_factory=dict)
    goal: Goal | None = None

    def remember(self, role: str, frame: Arrival) -> None:
        """``frame`` of ``role`` reached the edge (also a frame for a slot already answered:
        its latent is still the role's newest)."""
        if frame.latent is not None:
            self.latent[role] = frame.latent
        if frame.goal is not None:
            self.goal = frame.goal
        if frame.gain_db is not None:
            self.gain_db[role] = frame.gain_db

    def clear(self) -> None:
        """A new episode starts: nothing of the previous one is reused (rule 5)."""
        self.latent.clear()
        self.gain_db.clear()
        self.goal = None


@dataclass(frozen=True, slots=True)
class SlotView:
    """What the edge computes one slot's commands and next k from, per role."""

    latent: dict[str, np.ndarray]
    goal: Goal
    gain_db: dict[str, float | None]
    t_up_s: dict[str, float]  # the T_up each role's downlink reports: its command's delay
    present: tuple[str, ...]  # roles whose frame reached the edge, in ROLES order

    @property
    def answered(self) -> bool:
        """Whether the edge answers the slot (a frame of it reached the edge, rules 2 and 3)."""
        return bool(self.present)


def uplink_drop(lost: bool, t_up_s: float, max_hold_s: float) -> DropReason | None:
    """Why the uplink drops a frame (rule 1), or None when it reaches the edge."""
    if lost:
        return "loss"
    if not math.isfinite(t_up_s) or t_up_s > max_hold_s:
        return "outage"
    return None


def missing_t_up_s(present_t_up_s: list[float]) -> float:
    """The T_up reported for a role missing from an answered slot (rule 2): the largest of the
    present frames' T_up (0 when none of them was stamped)."""
    return max(present_t_up_s, default=0.0)


def slot_view(
    frames: Mapping[str, Arrival],
    memory: EdgeMemory,
    priors: Mapping[str, np.ndarray],
) -> SlotView:
    """The slot as the edge sees it (rule 2): ``frames`` are the roles whose frame reached the
    edge, ``memory`` what arrived before, ``priors`` the codec means. ``memory`` is read, not
    changed: a caller remembers each arrival itself, when it arrives. With no frame at all the
    edge never answers the slot (rule 3: ``present`` is empty); the view then says what the edge
    holds for each role, nothing more."""
    # (on the edge's slot path: one pass over the frames, then one over the roles)
    present_t_up: list[float] = []
    for role, arrived in frames.items():
        if role not in ROLES:
            raise ValueError(f"roles must be among {ROLES}, got {role!r}")
        present_t_up.append(arrived.t_up_s or 0.0)
    t_up_missing = missing_t_up_s(present_t_up)
    latent: dict[str, np.ndarray] = {}
    gain: dict[str, float | None] = {}
    t_up: dict[str, float] = {}
    present: list[str] = []
    for role in ROLES:
        f = frames.get(role)
        if f is None:
            latent[role] = memory.latent.get(role, priors[role])
            gain[role] = memory.gain_db.get(role)
            t_up[role] = t_up_missing
            continue
        present.append(role)
        lat = f.latent
        latent[role] = lat if lat is not None else memory.latent.get(role, priors[role])
        gain[role] = f.gain_db
        t_up[role] = f.t_up_s or 0.0
    front = frames.get("front")
    goal = front.goal if front is not None else None
    if goal is None:
        goal = memory.goal if memory.goal is not None else NO_GOAL
    return SlotView(latent, goal, gain, t_up, tuple(present))


def observed_gain_db(gain_db: float | None) -> float:
    """A gain as the policies' observation reads it: an unknown one (None) as mid-level."""
    return UNKNOWN_GAIN_DB if gain_db is None else gain_db


def k_after_slot(k: Ks, next_k: Ks | None) -> Ks:
    """The (front, rear) k of the slot after one sent with ``k``: the edge's ``next_k`` when it
    answered the slot, else (no frame reached it, rule 3) the same k."""
    return k if next_k is None else (int(next_k[0]), int(next_k[1]))


def command_apply_time(scan_time_s: float, t_up_s: float) -> float:
    """Sim time a slot's command takes effect (rule 4): its scan time + the reported T_up."""
    if not (math.isfinite(scan_time_s) and math.isfinite(t_up_s) and t_up_s >= 0):
        raise ValueError(f"scan time and T_up must be finite, T_up >= 0; got {scan_time_s}, "
                         f"{t_up_s}")  # fmt: skip
    return scan_time_s + t_up_s
