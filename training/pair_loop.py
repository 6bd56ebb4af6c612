"""InProcessPair: the whole slot pipeline of one UGV pair in one process, from the service classes.

One slot, exactly as the distributed run does it (DESIGN.md sections 3, 5, 6, 7):

1. each UGV scans (``WarehouseWorld.scan``) and encodes (``OnboardEncoder``, the UGV client's
   class) to x in [0, 1]^128;
2. LSA-encodes x with this slot's k and builds a real ``UplinkFrame`` through the UGV client's
   own ``OnboardStack`` (``latent`` + ``frame``, what the UGV's ``step`` runs: the front UGV's
   goal vector from its route tracker; the episode's layout seed and the UGV's true position
   as emulator bookkeeping; the session binding is per stream, not per frame);
3. the frame's serialized size (``frame_bits``) and the pair's ``ShannonChannel`` gain for
   (pair, episode seed, role, slot) give T_up, as the proxy stamps it;
4. the edge side decodes the frame (``decode_frame_latent``, ``frame_goal``) and either runs the
   served policies through ``edge_service.inference.infer_batch`` on a real ``SlotJob`` with a k
   strategy from ``edge_service.strategies.parse_strategy``, or a training env supplies actions;
5. commands take effect at scan_time + T_up in sim time (``world.set_command``), then the world
   advances one slot. The strategy's k is used for the NEXT slot's frames, as the edge answers.

A frame the uplink drops (``channel.loss_prob``, or an outage: T_up beyond
``service.proxy_max_hold_s``) is filled in by ``ugvedge.slot_rules``, the rules the pair
coordinator runs: that role's newest decompressed latent, last stamped gain and the last goal
received, its command taking effect at the largest T_up of the slot's present frames; a slot
that lost both frames is never answered and both UGVs fail safe (zero velocity at once, k kept).
Each episode starts with nothing to reuse and the strategy's initial k. The channel realization
is keyed by the episode's layout seed too
(``ugvedge.channel.episode_channel``: channel seed = ``channel.seed * 1_000_003 + layout seed``),
so episodes do not all share one gain sequence; the distributed proxy runs the same function on
the ``episode_seed`` every frame carries, so both see the same channel every episode.
``coherence_slots`` (training-side experiment, default 1 = DESIGN.md) holds the
channel gain for N slots (g of slot t = the channel's gain of block t // N), so that the stamped
g(t) predicts g(t + 1); the distributed proxy knows only N = 1.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from simulator.quiet import import_pybullet_quietly, quiet_stdout
from ugvedge.channel import ShannonChannel, episode_channel
from ugvedge.codec import LsaCodec, PrefixCodec
from ugvedge.config import ROLES, Settings
from ugvedge.frames import decode_frame_latent, frame_bits, frame_goal
from ugvedge.observation import control_observation, k_observation
from ugvedge.slot_rules import (
    FAILSAFE_COMMAND,
    FAILSAFE_DELAY_S,
    EdgeMemory,
    Received,
    command_apply_time,
    k_after_slot,
    observed_gain_db,
    slot_view,
    uplink_drop,
)
from ugvedge.stage_clock import StageClock, stage

import_pybullet_quietly()
from simulator.world import Outcome, PrivilegedState, WarehouseWorld  # noqa: E402

RAW_SCAN_BITS = 20_000 * 3 * 32  # DESIGN.md section 5: compression ratio denominator


@dataclass
class SlotFrames:
    """What the edge has for one slot (a dropped frame's role filled in by
    ``ugvedge.slot_rules``), what the channel did to each frame, and the privileged state at
    scan time (rewards only)."""

    slot: int
    scan_time_s: float
    k: dict[str, int]
    x: dict[str, np.ndarray]  # the UGVs' own latents (before LSA)
    x_tilde: dict[str, np.ndarray]  # at the edge: decompressed, or reused for a dropped frame
    goal: tuple[float, float, float]  # at the edge: a dropped front frame's is the last received
    gain_db: dict[str, float | None]  # at the edge: a dropped frame's role's last stamped gain
    t_up_s: dict[str, float]  # each frame's T_up on the air, dropped ones too (the r3 cost)
    bits: dict[str, int]
    lost: dict[str, bool]  # the uplink dropped the frame (loss or outage)
    state: PrivilegedState
    scans: dict[str, np.ndarray] | None = None  # raw scans, kept only when not encoded
    channel_gain_db: dict[str, float] = field(default_factory=dict)  # g(t) drawn per frame
    apply_delay_s: dict[str, float] = field(default_factory=dict)  # T_up each downlink reports
    answered: bool = True  # False: no frame reached the edge, both UGVs fail safe

    def control_obs(self, settings: Settings) -> np.ndarray:
        return control_observation(
            self.x_tilde["front"], self.x_tilde["rear"], self.goal, settings.sim
        )

    def k_obs(self, settings: Settings) -> np.ndarray:
        return k_observation(
            self.x_tilde["front"],
            self.x_tilde["rear"],
            observed_gain_db(self.gain_db["front"]),
            observed_gain_db(self.gain_db["rear"]),
            settings.channel,
        )


@dataclass
class EpisodeStats:
    """One episode run through the pair loop (what eval and the training CSV report)."""

    seed: int
    success: bool
    reason: str
    slots: int
    mean_k_front: float
    mean_k_rear: float
    mean_t_up_ms: float
    max_t_up_ms: float
    bits_per_slot: float  # both UGVs' frame bits per slot (real serialized size)
    paper_bits_per_slot: float  # n_b * (k_f + k_r)
    final_box_to_zone_m: float
    wall_s: float
    # mean over the episode's slots of the paper's r3 (training.rewards.k_reward: this slot's
    # frames' max T_up and the box-to-zone distance after its commands ran), without terminal
    # bonuses or shaping: the per-episode figure the frontier compares strategies on
    r3_per_step: float
    # per-slot traces (``run_episode(record_k=True)``), per role: the k each slot was sent with,
    # and the gain the edge read for that slot's frame (``observed_gain_db``: what pi3 saw when
    # it chose the next slot's k, so k_trace[t + 1] answers gain_trace[t])
    k_trace: dict[str, list[int]] = field(default_factory=dict)
    gain_trace: dict[str, list[float]] = field(default_factory=dict)
    stale_commands: int = 0  # commands the world discarded: older slot than the one in force

    def summary(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d.pop("k_trace")
        d.pop("gain_trace")
        return d


class InProcessPair:
    """One pair's world, encoders, codecs and channel; see the module docstring."""

    def __init__(
        self,
        settings: Settings,
        encoders: dict[str, Any],
        codecs: dict[str, LsaCodec | PrefixCodec],
        *,
        pair_id: str = "pair-0",
        lidar_preset: str | None = None,
        coherence_slots: int = 1,
    ) -> None:
        if set(encoders) != set(ROLES) or set(codecs) != set(ROLES):
            raise ValueError(f"need an encoder and a codec for each of {ROLES}")
        if coherence_slots < 1:
            raise ValueError(f"coherence_slots must be >= 1, got {coherence_slots}")
        sim = settings.sim
        if lidar_preset is not None:
            sim.preset(lidar_preset)  # ValueError on an unknown preset
            sim = sim.model_copy(update={"lidar_preset": lidar_preset})
            settings = settings.model_copy(update={"sim": sim})
        self.settings = settings
        self.encoders = encoders
        self._stage_clock: StageClock | None = None  # set before the stacks that share it
        self.codecs = codecs  # builds self.stacks: the UGV client's OnboardStack per role
        self.pair_id = pair_id
        self.coherence_slots = int(coherence_slots)
        self.channel = ShannonChannel(settings.channel, pair_id)  # re-keyed per episode
        with quiet_stdout():
            self.world = WarehouseWorld(sim)
        self.seed: int | None = None
        self._k = dict.fromkeys(ROLES, settings.codec.k_initial)
        self.edge_memory = EdgeMemory()  # what the edge reuses for dropped frames, per episode

    @property
    def codecs(self) -> dict[str, LsaCodec | PrefixCodec]:
        return {r: st.codec for r, st in self.stacks.items()}

    @codecs.setter
    def codecs(self, codecs: dict[str, LsaCodec | PrefixCodec]) -> None:
        """(Re)build each role's ``OnboardStack``, the class the distributed UGV runs."""
        from ugv_client.onboard import OnboardStack

        self.stacks = {
            r: OnboardStack(r, self.encoders[r], codecs[r], dtype=self.settings.codec.dtype)
            for r in ROLES
        }
        for st in self.stacks.values():
            st.stage_clock = self._stage_clock
        # the latent the edge uses for a role before its first frame (the coordinator's priors)
        self.priors = {r: np.asarray(codecs[r].mean, dtype=np.float32) for r in ROLES}

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_artifacts(
        cls,
        settings: Settings,
        *,
        models_dir: str | Path | None = None,
        **kwargs: Any,
    ) -> InProcessPair:
        """The shipped, hash-verified encoders and codec bases (models/manifest.json)."""
        from ugv_client.artifacts_loader import load_encoder, load_role_codec

        encs = {r: load_encoder(settings, r, models_dir=models_dir) for r in ROLES}
        codecs = {r: load_role_codec(settings, r, models_dir=models_dir) for r in ROLES}
        return cls(settings, encs, codecs, **kwargs)

    @property
    def stage_clock(self) -> StageClock | None:
        """Timing points of `ugvedge bench slot` (ugvedge.stage_clock), shared with the
        on-board stacks and encoders; ``apply`` ends each slot's record. None (the default):
        not timed."""
        return self._stage_clock

    @stage_clock.setter
    def stage_clock(self, clock: StageClock | None) -> None:
        self._stage_clock = clock
        for st in self.stacks.values():
            st.stage_clock = clock

    @property
    def sim(self):  # noqa: ANN201 - SimSettings
        return self.settings.sim

    @property
    def k(self) -> dict[str, int]:
        """The k each UGV uses for the next frames."""
        return dict(self._k)

    def set_k(self, k_front: int, k_rear: int) -> None:
        """The k the UGVs use from the next slot on (the edge's Downlink.next_k)."""
        c = self.settings.codec
        for role, k in (("front", k_front), ("rear", k_rear)):
            k = int(k)
            if not c.k_min <= k <= c.k_max:
                raise ValueError(f"k for {role} must be in {c.k_min}..{c.k_max}, got {k}")
            self._k[role] = k

    def close(self) -> None:
        self.world.close()

    def __enter__(self) -> InProcessPair:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ the slot pipeline
    def reset(
        self,
        seed: int,
        k_initial: int | tuple[int, int] | None = None,
        *,
        encode: bool = True,
        scan: bool = True,
    ) -> SlotFrames:
        """New episode on layout ``seed``; returns slot 0's frames as the edge sees them."""
        with quiet_stdout(), stage(self._stage_clock, "reset"):
            self.world.reset(int(seed))
        self.seed = int(seed)
        self.channel = ShannonChannel(
            episode_channel(self.settings.channel, self.seed), self.pair_id
        )  # what the proxy runs for this pair's frames of episode_seed = self.seed
        ki = self.settings.codec.k_initial if k_initial is None else k_initial
        kf, kr = (ki, ki) if isinstance(ki, int | np.integer) else ki
        self.set_k(int(kf), int(kr))
        self.edge_memory.clear()
        return self.sense(encode=encode, scan=scan)

    def gain_db(self, role: str, slot: int, position_xy: tuple[float, float]) -> float:
        return self.channel.gain_db(role, slot // self.coherence_slots, position_xy)

    def sense(self, *, encode: bool = True, scan: bool = True) -> SlotFrames:
        """Scan, encode, compress, frame, size, channel and decode this slot (steps 1-4).

        ``encode=False`` (expert-driven data collection only) skips the encoders: the frames
        are sized with zero coefficients (a frame's size depends on k, not on the values), so
        the channel, T_up and physics are exactly those of ``encode=True``; ``x``/``x_tilde``
        are None and ``scans`` holds the raw scans for ``edge_view`` later (``scan=False``:
        not even scanned, for controllers that read no LiDAR at all)."""
        w = self.world
        if not scan and encode:
            raise ValueError("encoding needs the scans")
        scans: dict[str, np.ndarray] = {}
        if scan:
            for role in ROLES:
                with stage(self._stage_clock, f"scan.{role}"):
                    scans[role] = w.scan(role)
        return self.edge_view(
            scans, w.state(), w.slot, w.sim_time, w.goal_vector(), dict(self._k), encode=encode
        )

    def edge_view(
        self,
        scans: dict[str, np.ndarray],
        st: PrivilegedState | None,
        slot: int,
        scan_time: float,
        goal: tuple[float, float, float],
        k: dict[str, int],
        *,
        encode: bool = True,
        position_xy: dict[str, tuple[float, float]] | None = None,
        episode_seed: int | None = None,
    ) -> SlotFrames:
        """Steps 1-4 from given scans: what ``sense`` does after scanning (also used to turn
        scans recorded by an ``encode=False`` rollout into the edge's observations).

        The frames carry ``episode_seed`` (default: the layout seed of the last ``reset``; 0
        before any) and are sized and sampled on ``self.channel``, the channel ``reset`` keyed
        by that seed. A caller that sets ``self.channel`` itself passes the seed it keyed it
        by. The seed does not change a frame's size (``frame_bits``)."""
        cs = self.settings.codec
        if episode_seed is None:
            episode_seed = self.seed if self.seed is not None else 0
        x: dict[str, Any] = {}
        gains: dict[str, float] = {}
        tups: dict[str, float] = {}
        bits: dict[str, int] = {}
        lost: dict[str, bool] = {}
        arrived: dict[str, Received] = {}  # the frames that reach the edge, as it decodes them
        max_hold_s = self.settings.service.proxy_max_hold_s
        clock = self._stage_clock
        for role in ROLES:
            stack = self.stacks[role]
            codec = stack.codec
            # encode=False: frame the codec mean instead; a frame's size depends on k alone, so
            # T_up and the physics are those of the encoded run
            x[role] = stack.latent(scans[role]) if encode else None
            if position_xy is not None:
                pos = position_xy[role]
            else:
                assert st is not None
                robot = st.robot(role)
                pos = (robot.x, robot.y)
            frame = stack.frame(
                x[role] if encode else codec.mean.astype(np.float32),
                k=k[role],
                slot=slot,
                goal=goal,
                episode_seed=episode_seed,
                position_xy=pos,
            )
            with stage(clock, f"frame.{role}"):
                bits[role] = frame_bits(frame)
            with stage(clock, "channel"):
                gains[role] = self.gain_db(role, slot, pos)
                tups[role] = self.channel.t_up_s(bits[role], gains[role])
                drop = uplink_drop(self.channel.lost(role, slot), tups[role], max_hold_s)
            lost[role] = drop is not None
            if not lost[role]:
                with stage(clock, f"codec.{role}"):  # the edge's decode of the frame
                    latent = (
                        decode_frame_latent(frame, codec, stack.dtype, cs.k_min, cs.k_max)
                        if encode
                        else None
                    )
                arrived[role] = Received(latent, frame_goal(frame, role), gains[role], tups[role])
        # the edge's view: what stands in for a dropped frame is ugvedge.slot_rules, as at the
        # pair coordinator, which remembers each frame as it arrives
        view = slot_view(arrived, self.edge_memory, self.priors)
        for role, f in arrived.items():
            self.edge_memory.remember(role, f)
        delays = view.t_up_s if view.answered else dict.fromkeys(ROLES, FAILSAFE_DELAY_S)
        return SlotFrames(
            slot=slot,
            scan_time_s=scan_time,
            k=dict(k),
            x=x,
            x_tilde=view.latent if encode else dict.fromkeys(ROLES),  # type: ignore[arg-type]
            goal=view.goal,
            gain_db=view.gain_db,
            t_up_s=tups,
            bits=bits,
            lost=lost,
            state=st,  # type: ignore[arg-type]
            scans=scans if (scans and not encode) else None,
            channel_gain_db=gains,
            apply_delay_s=dict(delays),
            answered=view.answered,
        )

    def apply(self, frames: SlotFrames, commands: dict[str, tuple[float, float]]) -> Outcome | None:
        """Each role's command takes effect at scan time + the T_up its downlink reports (sim
        time), tagged with the slot it answers; advance one slot (step 5). A slot the edge never
        answered (both frames dropped) gets no ``commands``: both UGVs fail safe instead
        (``ugvedge.slot_rules``, rule 3)."""
        for role in ROLES:
            lin, ang = commands[role] if frames.answered else FAILSAFE_COMMAND
            apply_at = command_apply_time(frames.scan_time_s, frames.apply_delay_s[role])
            self.world.set_command(role, lin, ang, apply_at, slot=frames.slot)
        with stage(self._stage_clock, "physics"):
            self.world.step_slot()
        if self._stage_clock is not None:  # the slot ends with its physics
            self._stage_clock.end_slot(seed=self.seed, slot=frames.slot)
        return self.world.outcome()

    def k_after(self, frames: SlotFrames, next_k: tuple[int, int]) -> tuple[int, int]:
        """The (front, rear) k of the slot after ``frames``: the edge's ``next_k`` if it answered
        the slot, else the slot's own k (``ugvedge.slot_rules.k_after_slot``)."""
        sent = (frames.k["front"], frames.k["rear"])
        return k_after_slot(sent, next_k if frames.answered else None)

    # ------------------------------------------------------------------ the edge's side
    def edge_slot(self, frames: SlotFrames, policies: Any, strategy: Any) -> Any:
        """pi1/pi2 commands and the strategy's next k for this slot through the edge's own
        ``infer_batch`` on a real ``SlotJob`` (returned, with ``commands`` and ``next_k``)."""
        from edge_service.inference import infer_batch
        from edge_service.pairing import PairState, SlotJob

        job = SlotJob(
            pair=PairState(pair_id=self.pair_id, strategy=strategy),
            slot=frames.slot,
            x_front=frames.x_tilde["front"],
            x_rear=frames.x_tilde["rear"],
            goal=frames.goal,
            gains_db=(frames.gain_db["front"], frames.gain_db["rear"]),
            t_up_s=dict(frames.apply_delay_s),
            present=tuple(r for r in ROLES if not frames.lost[r]),
            strategy=strategy,
            path="in_process",
            t_ready=time.perf_counter(),
        )
        with stage(self._stage_clock, "edge_inference"):
            infer_batch([job], policies, self.sim, self.settings.channel)
        return job

    def expert_commands(self, frames: SlotFrames, expert: Any) -> dict[str, tuple[float, float]]:
        """The privileged expert's commands, each role's computed for the delay after which it
        takes effect (the T_up its downlink reports)."""
        out: dict[str, tuple[float, float]] = {}
        for role in ROLES:
            delay = frames.apply_delay_s[role]
            out[role] = expert.act(frames.state, delay_s=delay)[role]
        return out

    # ------------------------------------------------------------------ whole episodes
    def run_episode(
        self,
        seed: int,
        *,
        controller: str = "policies",
        policies: Any = None,
        strategy: Any = None,
        record_k: bool = False,
    ) -> EpisodeStats:
        """One episode: ``controller`` "policies" (pi1/pi2 via infer_batch) or "expert"
        (privileged); k always from ``strategy`` (edge_service.strategies), next slot."""
        if strategy is None:
            raise ValueError("run_episode needs a k strategy (edge_service.strategies)")
        if strategy.needs_pi3 and policies is None:
            raise ValueError("the drl strategy needs the policies (pi3)")
        # the expert reads privileged state only: with a k strategy that needs no pi3 nobody
        # reads scans or latents, so they are not computed (frame sizes, T_up and physics are
        # the same: a frame's size depends on k, not on its values)
        encode = not (controller == "expert" and not strategy.needs_pi3)
        expert = None
        if controller == "expert":
            from simulator.expert import ExpertController

            expert = ExpertController(self.sim)
        elif controller != "policies" or policies is None:
            raise ValueError(
                f"controller must be 'policies' (with policies) or 'expert', got {controller!r}"
            )
        from edge_service.strategies import initial_k
        from training.rewards import k_reward

        t0 = time.perf_counter()
        frames = self.reset(
            seed,
            k_initial=initial_k(strategy, self.settings.codec.k_initial),
            encode=encode,
            scan=encode,
        )
        ks: dict[str, list[int]] = {r: [] for r in ROLES}
        seen: dict[str, list[float]] = {r: [] for r in ROLES}
        tups: list[float] = []
        bits: list[int] = []
        r3s: list[float] = []
        outcome = None
        while outcome is None:
            for r in ROLES:
                ks[r].append(frames.k[r])
                seen[r].append(observed_gain_db(frames.gain_db[r]))
            tups.append(max(frames.t_up_s.values()))
            bits.append(sum(frames.bits.values()))
            if expert is not None and not strategy.needs_pi3:
                commands = self.expert_commands(frames, expert)
                next_k = strategy.choose(
                    pair_id=self.pair_id,
                    slot=frames.slot,
                    gains_db=(frames.gain_db["front"], frames.gain_db["rear"]),
                    pi3_k=None,
                )
            else:
                job = self.edge_slot(frames, policies, strategy)
                commands = (
                    self.expert_commands(frames, expert) if expert is not None else job.commands
                )
                next_k = job.next_k
            sent_t_up = (frames.t_up_s["front"], frames.t_up_s["rear"])
            outcome = self.apply(frames, commands)
            self.set_k(*self.k_after(frames, next_k))
            if outcome is None:
                frames = self.sense(encode=encode, scan=encode)
            # this slot's r3: its frames' T_up, the box after its commands ran (next scan time)
            after = frames.state if outcome is None else self.world.state()
            r3s.append(k_reward(after, sent_t_up, self.settings.reward, self.sim)[0])
        final = self.world.state()
        dtype_bits = 32 if self.settings.codec.dtype == "float32" else 16
        return EpisodeStats(
            seed=int(seed),
            success=outcome.success,
            reason=outcome.reason,
            slots=self.world.slot,
            mean_k_front=float(np.mean(ks["front"])),
            mean_k_rear=float(np.mean(ks["rear"])),
            mean_t_up_ms=1000.0 * float(np.mean(tups)),
            max_t_up_ms=1000.0 * float(np.max(tups)),
            bits_per_slot=float(np.mean(bits)),
            paper_bits_per_slot=float(dtype_bits * (np.mean(ks["front"]) + np.mean(ks["rear"]))),
            final_box_to_zone_m=round(final.box_to_zone_m, 3),
            wall_s=round(time.perf_counter() - t0, 3),
            r3_per_step=float(np.mean(r3s)),
            k_trace=ks if record_k else {},
            gain_trace=seen if record_k else {},
            stale_commands=sum(self.world.stale_commands.values()),
        )


def summarize_episodes(stats: list[EpisodeStats]) -> dict[str, Any]:
    """The eval JSON's figures (success with Wilson 95% CI, k, T_up, bits, compression)."""
    from simulator.episodes import wilson_interval

    n = len(stats)
    wins = sum(s.success for s in stats)
    lo, hi = wilson_interval(wins, n)
    slots = np.asarray([s.slots for s in stats], dtype=np.float64)

    def wmean(attr: str) -> float:  # slot-weighted mean over all episodes' slots
        vals = np.asarray([getattr(s, attr) for s in stats], dtype=np.float64)
        return float((vals * slots).sum() / slots.sum()) if n else 0.0

    bits = wmean("bits_per_slot")
    return {
        "episodes": n,
        "successes": wins,
        "success_rate": wins / n if n else 0.0,
        "ci95": [round(lo, 4), round(hi, 4)],
        "mean_k_front": wmean("mean_k_front"),
        "mean_k_rear": wmean("mean_k_rear"),
        "mean_t_up_ms": wmean("mean_t_up_ms"),
        "bits_per_slot": bits,
        "paper_bits_per_slot": wmean("paper_bits_per_slot"),
        "compression_ratio": bits / (2 * RAW_SCAN_BITS),
        "paper_compression_ratio": wmean("paper_bits_per_slot") / (2 * RAW_SCAN_BITS),
        "reasons": dict(Counter(s.reason for s in stats)),
        "mean_slots": float(slots.mean()) if n else 0.0,
        "wall_s_per_episode": float(np.mean([s.wall_s for s in stats])) if n else 0.0,
    }


def untrained_pair(
    settings: Settings,
    *,
    corpus_seed: int | None = None,
    corpus_slots: int = 40,
    **kwargs: Any,
) -> InProcessPair:
    """A pair with ``OnboardEncoder.untrained`` networks and LSA bases fitted on their latents
    over ``corpus_slots`` slots of one expert rollout (tests and development only: nothing here
    is written to models/)."""
    from simulator.expert import ExpertController
    from ugv_client.encoder import OnboardEncoder

    encs = {r: OnboardEncoder.untrained(settings, r) for r in ROLES}
    d = settings.codec.latent_dim
    # placeholder bases (identity-free mean 0.5) only to build the pair; refit below
    tmp = {
        r: LsaCodec(np.full(d, 0.5, np.float32), np.eye(d, dtype=np.float32), np.ones(d))
        for r in ROLES
    }
    pair = InProcessPair(settings, encs, tmp, **kwargs)
    seed = settings.seeds.train[0] if corpus_seed is None else corpus_seed
    expert = ExpertController(pair.sim)
    lat: dict[str, list[np.ndarray]] = {r: [] for r in ROLES}
    frames = pair.reset(seed)
    for _ in range(corpus_slots):
        for r in ROLES:
            lat[r].append(frames.x[r])
        if pair.apply(frames, pair.expert_commands(frames, expert)) is not None:
            break
        frames = pair.sense()
    pair.codecs = {r: LsaCodec.fit(np.stack(lat[r])) for r in ROLES}
    return pair
