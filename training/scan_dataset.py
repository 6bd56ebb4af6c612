"""Scan dataset for encoder pre-training: noisy expert rollouts -> preprocessed clouds + targets.

Why noisy: the served policies will not drive like the expert, so the encoder must see states
the expert alone never visits. Each episode draws a noise scale ``u ~ U(0, noise_max)`` (some
episodes are nearly clean) and perturbs the expert's commands with seeded Ornstein-Uhlenbeck
noise — steering on the front UGV, speed and steering on the rear — and now and then applies a
command late (``delay_prob``, U(0.1, ``delay_max_s``) s; none in the first
``noise_warmup_slots``, while the pair starts off), so the data holds misaligned and
slipping clamps, dropped boxes and near-collisions. Episodes end as the world says (success,
collision, box dropped, timeout).

Physics runs every slot; a scan pair (front + rear, the configured LiDAR preset) is kept every
``record_every`` slots from a random phase. A scan is stored as the encoder's deterministic
``ScanPreprocessor`` output (so training sees exactly what the on-board encoder sees), with the
targets of ``training/scan_targets.py`` (raw units; normalization is fitted on the train split).

Split by seed, never by sample: train episode i uses seed ``settings.seeds.train[0] + i``,
validation episode i ``settings.seeds.validation[0] + i`` (the codec corpus and the latent traces
take later validation seeds, see training/codec_fit.py). One compressed ``.npz`` shard per episode:

    seed, split, slot (M,), sim_time_s (M,), goal (M, 3), noise_scale, outcome, length, collect_s,
    target_names (T,), preprocess (JSON), and per role r in (front, rear):
    {r}_points (sum N_i, 3) float32, {r}_offsets (M + 1,) int64, {r}_targets (M, T) float32

A shard that exists and reads back is not recollected (a killed collection resumes).
"""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from simulator.quiet import quiet_stdout
from simulator.world import PrivilegedState
from training.scan_targets import compute_targets, target_names
from ugv_client.scan_preprocess import ScanError, ScanPreprocessor
from ugvedge.config import ROLES, Settings, SimSettings

log = logging.getLogger(__name__)

Split = Literal["train", "validation"]
SHARD_FORMAT = "ugvedge.scan_shard/1"


# ----------------------------------------------------------------------------- noise


@dataclass
class _OU:
    """Ornstein-Uhlenbeck noise (mean-reverting, correlated over ~1/theta s)."""

    sigma: float
    theta: float = 1.5
    value: float = 0.0

    def step(self, rng: np.random.Generator, dt: float) -> float:
        self.value += -self.theta * self.value * dt + self.sigma * math.sqrt(
            2.0 * self.theta * dt
        ) * float(rng.standard_normal())
        return self.value


class NoisyExpert:
    """The privileged expert with seeded command noise and occasional delays (see module doc)."""

    def __init__(self, settings: Settings, seed: int, scale: float) -> None:
        from simulator.expert import ExpertController

        self.sim = settings.sim
        pt = settings.pretrain
        self.expert = ExpertController(settings.sim)
        self.rng = np.random.default_rng([int(seed), 0xDA7A])
        self.scale = float(scale)
        self.front_w = _OU(pt.steer_noise_radps * scale)
        self.rear_w = _OU(pt.steer_noise_radps * scale)
        self.rear_v = _OU(pt.speed_noise_mps * scale)
        self.delay_prob = pt.delay_prob if scale > 0 else 0.0
        self.delay_max_s = pt.delay_max_s
        self.warmup_slots = pt.noise_warmup_slots

    def commands(self, state: PrivilegedState) -> dict[str, tuple[float, float, float]]:
        """{role: (linear, angular, delay_s)} for this slot (no noise during the warm-up)."""
        sim = self.sim
        base = self.expert.act(state)
        if state.slot < self.warmup_slots:
            return {role: (lin, ang, 0.0) for role, (lin, ang) in base.items()}
        dt = sim.slot_s
        out: dict[str, tuple[float, float, float]] = {}
        lin, ang = base["front"]
        ang = float(
            np.clip(ang + self.front_w.step(self.rng, dt), -sim.w_max_radps, sim.w_max_radps)
        )
        out["front"] = (lin, ang, self._delay())
        lin, ang = base["rear"]
        lin = float(np.clip(lin + self.rear_v.step(self.rng, dt), 0.0, sim.v_max_mps))
        ang = float(
            np.clip(ang + self.rear_w.step(self.rng, dt), -sim.w_max_radps, sim.w_max_radps)
        )
        out["rear"] = (lin, ang, self._delay())
        return out

    def _delay(self) -> float:
        if self.delay_prob > 0 and self.rng.random() < self.delay_prob:
            return float(self.rng.uniform(0.1, max(0.1, self.delay_max_s)))
        return 0.0


# ----------------------------------------------------------------------------- episodes


@dataclass
class EpisodeRecord:
    """What one rollout produced (per role: preprocessed clouds and targets)."""

    seed: int
    split: str
    slots: np.ndarray
    sim_time_s: np.ndarray
    goal: np.ndarray
    clouds: dict[str, list[np.ndarray]]
    targets: dict[str, np.ndarray]
    noise_scale: float
    outcome: str
    length: int  # slots simulated
    names: tuple[str, ...]
    preprocess: dict[str, float | int | None]
    collect_s: float = 0.0  # wall time of the rollout (scans dominate)

    @property
    def samples(self) -> int:
        return len(self.slots)


def dataset_sim(settings: Settings) -> SimSettings:
    """The simulator settings of dataset rollouts: the pre-training LiDAR preset."""
    settings.sim.preset(settings.pretrain.lidar_preset)  # unknown preset -> ValueError
    return settings.sim.model_copy(update={"lidar_preset": settings.pretrain.lidar_preset})


def episode_seeds(settings: Settings, split: Split, n: int, offset: int = 0) -> list[int]:
    """Seeds of the first ``n`` episodes of a split (after ``offset``), within its range."""
    rng = settings.seeds.range(split)
    if offset + n > len(rng):
        raise ValueError(f"{split} seed range {rng} has fewer than {offset + n} seeds")
    return [rng[offset + i] for i in range(n)]


def run_episode(
    settings: Settings,
    seed: int,
    split: str,
    *,
    world: object | None = None,
    noise: bool = True,
    record_every: int | None = None,
    max_slots: int | None = None,
) -> EpisodeRecord:
    """Roll the noisy expert out on ``seed``; keep a scan pair every ``record_every`` slots."""
    from simulator.world import WarehouseWorld

    pt = settings.pretrain
    every = record_every or pt.record_every
    sim = settings.sim
    pre = ScanPreprocessor.from_settings(settings.encoder)
    rng = np.random.default_rng([int(seed), 0x5CA7])
    scale = float(rng.uniform(0.0, pt.noise_max)) if noise else 0.0
    phase = int(rng.integers(0, every))
    own_world = world is None
    t0 = time.perf_counter()
    with quiet_stdout():
        w = WarehouseWorld(dataset_sim(settings)) if own_world else world
        assert isinstance(w, WarehouseWorld)
        w.reset(seed)
    driver = NoisyExpert(settings, seed, scale)
    names = target_names(pt.sectors)
    clouds: dict[str, list[np.ndarray]] = {r: [] for r in ROLES}
    targets: dict[str, list[np.ndarray]] = {r: [] for r in ROLES}
    slots: list[int] = []
    times: list[float] = []
    goals: list[tuple[float, float, float]] = []
    limit = min(max_slots or sim.max_slots, sim.max_slots)
    try:
        while w.outcome() is None and w.slot < limit:
            with quiet_stdout():
                state = w.state()
                if w.slot % every == phase:
                    pair = {}
                    try:
                        for role in ROLES:
                            pair[role] = pre(w.scan(role))
                    except ScanError as exc:  # e.g. nothing in range: skip this slot
                        log.debug("seed %d slot %d: %s", seed, w.slot, exc)
                        pair = {}
                    if pair:
                        for role in ROLES:
                            clouds[role].append(pair[role])
                            targets[role].append(
                                compute_targets(
                                    state, role, sectors=pt.sectors, free_cap_m=pt.free_cap_m
                                )
                            )
                        slots.append(w.slot)
                        times.append(w.sim_time)
                        goals.append(state.goal)
                for role, (lin, ang, delay) in driver.commands(state).items():
                    w.set_command(role, lin, ang, w.sim_time + delay)
                w.step_slot()
        out = w.outcome()
        outcome = out.reason if out is not None else "truncated"
        length = w.slot
    finally:
        if own_world:
            w.close()
    t = len(names)
    return EpisodeRecord(
        seed=int(seed),
        split=split,
        slots=np.asarray(slots, dtype=np.int32),
        sim_time_s=np.asarray(times, dtype=np.float32),
        goal=np.asarray(goals, dtype=np.float32).reshape(-1, 3),
        clouds=clouds,
        targets={r: np.asarray(targets[r], dtype=np.float32).reshape(-1, t) for r in ROLES},
        noise_scale=scale,
        outcome=outcome,
        length=int(length),
        names=names,
        preprocess=pre.describe(),
        collect_s=time.perf_counter() - t0,
    )


# ----------------------------------------------------------------------------- shards


def shard_path(root: Path, split: str, seed: int) -> Path:
    return Path(root) / split / f"seed_{seed:06d}.npz"


def write_shard(rec: EpisodeRecord, path: Path) -> Path:
    """Write one episode atomically (a killed writer leaves no half shard)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {
        "format": np.array(SHARD_FORMAT),
        "seed": np.array(rec.seed),
        "split": np.array(rec.split),
        "slot": rec.slots,
        "sim_time_s": rec.sim_time_s,
        "goal": rec.goal,
        "noise_scale": np.array(rec.noise_scale),
        "outcome": np.array(rec.outcome),
        "length": np.array(rec.length),
        "collect_s": np.array(rec.collect_s),
        "target_names": np.array(rec.names),
        "preprocess": np.array(json.dumps(rec.preprocess)),
    }
    for role in ROLES:
        cl = rec.clouds[role]
        sizes = np.array([len(c) for c in cl], dtype=np.int64)
        arrays[f"{role}_offsets"] = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        arrays[f"{role}_points"] = (
            np.concatenate(cl).astype(np.float32) if cl else np.zeros((0, 3), np.float32)
        )
        arrays[f"{role}_targets"] = rec.targets[role]
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez_compressed(fh, **arrays)  # type: ignore[arg-type]
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


class ShardError(ValueError):
    """A shard that is not a scan shard or is inconsistent."""


def read_shard(path: Path) -> EpisodeRecord:
    """Read one shard back (raises ShardError on anything wrong)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if "format" not in z or str(z["format"]) != SHARD_FORMAT:
                raise ShardError(f"{path}: not a {SHARD_FORMAT} shard")
            names = tuple(str(n) for n in z["target_names"])
            clouds: dict[str, list[np.ndarray]] = {}
            targets: dict[str, np.ndarray] = {}
            m = len(z["slot"])
            for role in ROLES:
                off = z[f"{role}_offsets"]
                pts = z[f"{role}_points"]
                tg = z[f"{role}_targets"]
                if len(off) != m + 1 or tg.shape != (m, len(names)) or off[-1] != len(pts):
                    raise ShardError(f"{path}: inconsistent {role} arrays")
                clouds[role] = [pts[off[i] : off[i + 1]] for i in range(m)]
                targets[role] = tg
            return EpisodeRecord(
                seed=int(z["seed"]),
                split=str(z["split"]),
                slots=z["slot"],
                sim_time_s=z["sim_time_s"],
                goal=z["goal"],
                clouds=clouds,
                targets=targets,
                noise_scale=float(z["noise_scale"]),
                outcome=str(z["outcome"]),
                length=int(z["length"]),
                collect_s=float(z["collect_s"]),
                names=names,
                preprocess=json.loads(str(z["preprocess"])),
            )
    except ShardError:
        raise
    except (OSError, ValueError, KeyError) as exc:
        raise ShardError(f"{path}: unreadable shard: {exc}") from exc


def collect(
    settings: Settings,
    root: Path,
    split: Split,
    n_episodes: int,
    *,
    offset: int = 0,
    progress: Callable[[EpisodeRecord | None], None] | None = None,
) -> list[Path]:
    """Make sure shards exist for the first ``n_episodes`` seeds of ``split``; returns paths.

    Existing readable shards are kept (resume); ``progress`` is called once per episode.
    """
    from simulator.world import WarehouseWorld

    paths: list[Path] = []
    world: WarehouseWorld | None = None
    try:
        for seed in episode_seeds(settings, split, n_episodes, offset):
            path = shard_path(root, split, seed)
            if path.is_file():
                try:
                    read_shard(path)
                    paths.append(path)
                    if progress:
                        progress(None)
                    continue
                except ShardError:
                    log.warning("rewriting unreadable shard %s", path)
            if world is None:
                with quiet_stdout():
                    world = WarehouseWorld(dataset_sim(settings))
            rec = run_episode(settings, seed, split, world=world)
            paths.append(write_shard(rec, path))
            if progress:
                progress(rec)
    finally:
        if world is not None:
            world.close()
    return paths


@dataclass
class RoleSplit:
    """All samples of one role and split, in memory: clouds, targets, their episode seeds."""

    clouds: list[np.ndarray]
    targets: np.ndarray
    seeds: np.ndarray
    names: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.clouds)


def load_role_split(paths: list[Path], role: str) -> RoleSplit:
    """Concatenate one role's samples over shards (order: shards as given, then slots)."""
    clouds: list[np.ndarray] = []
    targets: list[np.ndarray] = []
    seeds: list[np.ndarray] = []
    names: tuple[str, ...] | None = None
    for path in paths:
        rec = read_shard(path)
        if names is None:
            names = rec.names
        elif rec.names != names:
            raise ShardError(f"{path}: target names differ from the other shards")
        clouds.extend(rec.clouds[role])
        targets.append(rec.targets[role])
        seeds.append(np.full(rec.samples, rec.seed, dtype=np.int64))
    if names is None:
        raise ShardError("no shards to load")
    return RoleSplit(
        clouds=clouds,
        targets=np.concatenate(targets) if targets else np.zeros((0, len(names)), np.float32),
        seeds=np.concatenate(seeds) if seeds else np.zeros(0, np.int64),
        names=names,
    )


def iter_shards(root: Path, split: str) -> Iterator[Path]:
    yield from sorted((Path(root) / split).glob("seed_*.npz"))
