"""Supervised pre-training of the on-board PointNet++ encoders (theta_e1 front, theta_e2 rear).

Objective (DESIGN.md section 5, issue 4 item 2): for each role, ``PointNetEncoder`` -> 128-d
sigmoid latent x -> a small regression head (Linear-ReLU-Linear, discarded after training) that
predicts the z-scored privileged targets of ``training/scan_targets.py`` (partner and box pose,
hinge, clamp, free distance per sector, aisle offset/heading, distance ahead); loss = MSE
averaged over targets. Nothing but the scan goes in, so the latent must encode what the LiDAR
shows about the quantities the controllers need. (No reconstruction term: a point-cloud decoder
would double the cost on this 2-core machine.)

Speed: the FPS / ball-query indices of every cloud depend only on its coordinates, so they are
computed once (``training/grouping.py``) and cached next to the dataset; a training step runs
the learned layers only, on fixed shapes (batches padded to ``encoder.max_points``), optionally
through ``torch.compile``.

Reproducible and resumable: torch / numpy seeded from ``pretrain.seed`` (init per role, one
permutation per epoch from ``(seed, role, epoch)``); a checkpoint (network, head, optimizer,
schedule, position inside the epoch, history, wall time) is written every
``checkpoint_every_steps`` steps and at every epoch end, so ``--resume`` continues a killed run
at the step it stopped (up to ``checkpoint_every_steps`` steps of work are redone). Per-epoch CSV
logs: train/val loss, per-target val RMSE (target units) and R^2.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from training.grouping import (
    CloudGroups,
    compute_groups,
    grouped_forward,
    grouping_key,
    stack_groups,
)
from training.scan_dataset import RoleSplit
from ugv_client.pointnet import PointNetConfig, PointNetEncoder
from ugvedge.config import ROLES, Settings

log = logging.getLogger(__name__)

CKPT_FORMAT = "ugvedge.encoder_pretrain/1"
STD_FLOOR = 1e-2  # in target units: a near-constant target is not blown up by z-scoring
WARMUP_STEPS = 30
LR_FLOOR = 0.1  # cosine decays to this fraction of lr


# ----------------------------------------------------------------------------- pieces


def progress_bar(**kwargs: Any) -> Any:
    """A tqdm bar on stderr: live on a terminal, one line every 30 s into a log file."""
    import sys

    from tqdm.auto import tqdm

    tty = hasattr(sys.stderr, "isatty") and sys.stderr.isatty()
    return tqdm(mininterval=0.5 if tty else 30.0, **kwargs)


@dataclass
class TargetNormalizer:
    """z-scoring of the targets with train-split statistics (saved with the encoder)."""

    names: tuple[str, ...]
    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, targets: np.ndarray, names: tuple[str, ...]) -> TargetNormalizer:
        t = np.asarray(targets, dtype=np.float64)
        return cls(names, t.mean(axis=0), np.maximum(t.std(axis=0), STD_FLOOR))

    def normalize(self, t: np.ndarray) -> np.ndarray:
        return ((np.asarray(t, dtype=np.float64) - self.mean) / self.std).astype(np.float32)

    def denormalize(self, z: np.ndarray) -> np.ndarray:
        return np.asarray(z, dtype=np.float64) * self.std + self.mean

    def to_dict(self) -> dict[str, Any]:
        return {"names": list(self.names), "mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TargetNormalizer:
        return cls(tuple(d["names"]), np.asarray(d["mean"]), np.asarray(d["std"]))


class RegressionHead(nn.Module):
    """latent -> normalized targets; only there to shape the latent (discarded after training)."""

    def __init__(self, latent_dim: int, hidden: int, n_targets: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(latent_dim, hidden), nn.ReLU(), nn.Linear(hidden, n_targets)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


@dataclass
class GroupedSplit:
    """One role's split ready for training: clouds, cached grouping indices, normalized targets."""

    clouds: list[np.ndarray]
    groups: list[list[np.ndarray]]
    targets: np.ndarray  # normalized, float32
    raw_targets: np.ndarray  # target units

    def __len__(self) -> int:
        return len(self.clouds)


def cached_groups(
    cfg: PointNetConfig,
    clouds: list[np.ndarray],
    cache: Path | None,
    *,
    batch: int = 1,
    progress: Callable[[int], None] | None = None,
) -> list[list[np.ndarray]]:
    """Grouping indices of every cloud, from ``cache`` (.npz) when it matches, else computed
    and written there. One cloud at a time by default: FPS keeps an (S, N) distance matrix per
    cloud, and a padded batch of them thrashes the cache (measured: 14 ms per cloud alone,
    250 ms per cloud in batches of 32)."""
    n_layers = len(cfg.sa_layers)
    if cache is not None and cache.is_file():
        with np.load(cache, allow_pickle=False) as z:
            if int(z["count"]) == len(clouds) and str(z["key"]) == grouping_key(cfg):
                sizes = z["sizes"]
                if np.array_equal(sizes, [len(c) for c in clouds]):
                    arrays = [z[f"a{i}"] for i in range(2 * n_layers)]
                    return [[a[j] for a in arrays] for j in range(len(clouds))]
            log.info("grouping cache %s does not match the data; recomputing", cache)
    out: list[list[np.ndarray]] = []
    for lo in range(0, len(clouds), batch):
        chunk = [torch.from_numpy(np.ascontiguousarray(c)) for c in clouds[lo : lo + batch]]
        out.extend(compute_groups(cfg, chunk))
        if progress:
            progress(len(chunk))
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        stacked: dict[str, np.ndarray] = {
            f"a{i}": np.stack([g[i] for g in out]) for i in range(2 * n_layers)
        }
        stacked["count"] = np.array(len(clouds))
        stacked["key"] = np.array(grouping_key(cfg))
        stacked["sizes"] = np.array([len(c) for c in clouds])
        tmp = cache.with_name(cache.name + ".tmp")
        with open(tmp, "wb") as fh:
            np.savez(fh, **stacked)  # type: ignore[arg-type]
        tmp.replace(cache)
    return out


def make_batch(
    split: GroupedSplit, idx: np.ndarray, n_points: int, n_layers: int
) -> tuple[torch.Tensor, CloudGroups, torch.Tensor]:
    """Padded xyz (B, n_points, 3), stacked indices and normalized targets of samples ``idx``."""
    xyz = torch.zeros(len(idx), n_points, 3)
    for row, i in enumerate(idx):
        c = split.clouds[int(i)]
        xyz[row, : len(c)] = torch.from_numpy(c)
    groups = stack_groups([split.groups[int(i)] for i in idx], n_layers)
    return xyz, groups, torch.from_numpy(split.targets[idx])


def lr_factor(step: int, total: int) -> float:
    """Linear warm-up, then cosine from 1 down to ``LR_FLOOR``."""
    if step < WARMUP_STEPS:
        return (step + 1) / WARMUP_STEPS
    frac = min(1.0, (step - WARMUP_STEPS) / max(1, total - WARMUP_STEPS))
    return LR_FLOOR + (1.0 - LR_FLOOR) * 0.5 * (1.0 + math.cos(math.pi * frac))


@torch.no_grad()
def evaluate(
    model: PointNetEncoder,
    head: RegressionHead,
    split: GroupedSplit,
    norm: TargetNormalizer,
    n_points: int,
    batch: int = 16,
) -> dict[str, Any]:
    """Val loss (normalized MSE) and per-target RMSE (units) and R^2, in eval mode."""
    model.eval()
    head.eval()
    n_layers = len(model.cfg.sa_layers)
    preds: list[np.ndarray] = []
    for lo in range(0, len(split), batch):
        idx = np.arange(lo, min(lo + batch, len(split)))
        xyz, groups, _ = make_batch(split, idx, n_points, n_layers)
        latent, _ = grouped_forward(model, xyz, groups)
        preds.append(head(latent).numpy())
    model.train()
    head.train()
    pred_n = np.concatenate(preds)
    loss = float(np.mean((pred_n - split.targets) ** 2))
    pred = norm.denormalize(pred_n)
    truth = split.raw_targets.astype(np.float64)
    err = pred - truth
    rmse = np.sqrt(np.mean(err**2, axis=0))
    sst = np.sum((truth - truth.mean(axis=0)) ** 2, axis=0)
    r2 = np.where(sst > 1e-12, 1.0 - np.sum(err**2, axis=0) / np.maximum(sst, 1e-12), np.nan)
    return {
        "val_loss": loss,
        "rmse": {n: float(v) for n, v in zip(norm.names, rmse, strict=True)},
        "r2": {n: (None if np.isnan(v) else float(v)) for n, v in zip(norm.names, r2, strict=True)},
    }


# ----------------------------------------------------------------------------- training


@dataclass
class RoleResult:
    role: str
    model: PointNetEncoder
    normalizer: TargetNormalizer
    history: list[dict[str, Any]]
    final: dict[str, Any]
    train_wall_s: float
    steps: int


def new_model(settings: Settings, role: str, seed: int) -> PointNetEncoder:
    cfg = PointNetConfig.from_settings(settings.encoder, settings.codec.latent_dim)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed * 1000 + ROLES.index(role))
        return PointNetEncoder(cfg, role)


def train_role(
    settings: Settings,
    role: str,
    train: RoleSplit,
    val: RoleSplit,
    run_dir: Path,
    *,
    epochs: int,
    seed: int,
    resume: bool,
    use_compile: bool | None = None,
    max_steps: int | None = None,
    show_progress: bool = True,
) -> RoleResult:
    """Pre-train one role's encoder; checkpoints and CSV log under ``run_dir / role``."""
    pt = settings.pretrain
    out_dir = run_dir / role
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = out_dir / "checkpoint.pt"
    csv_path = out_dir / "log.csv"
    torch.manual_seed(seed * 1000 + 100 + ROLES.index(role))
    np.random.seed((seed * 1000 + ROLES.index(role)) % (2**32))

    model = new_model(settings, role, seed)
    cfg = model.cfg
    n_points = settings.encoder.max_points
    n_layers = len(cfg.sa_layers)
    norm = TargetNormalizer.fit(train.targets, train.names)
    head = RegressionHead(cfg.latent_dim, pt.head_hidden, len(train.names))
    params = list(model.parameters()) + list(head.parameters())
    opt = torch.optim.AdamW(params, lr=pt.lr, weight_decay=pt.weight_decay)
    bs = min(pt.batch_size, len(train))
    steps_per_epoch = len(train) // bs
    if steps_per_epoch < 1:
        raise ValueError(f"{role}: {len(train)} training samples, batch size {bs}")
    total = (
        steps_per_epoch * epochs if max_steps is None else min(max_steps, steps_per_epoch * epochs)
    )
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, total))
    state: dict[str, Any] = {
        "epoch": 0,
        "step_in_epoch": 0,
        "global_step": 0,
        "history": [],
        "wall_s": 0.0,
    }

    if resume and ckpt_path.is_file():
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        if ck.get("format") != CKPT_FORMAT or ck.get("role") != role:
            raise RuntimeError(f"{ckpt_path} is not a {role} pre-training checkpoint")
        if ck.get("total_steps") != total or ck.get("train_samples") != len(train):
            raise RuntimeError(
                f"{ckpt_path} was written for {ck.get('train_samples')} samples / "
                f"{ck.get('total_steps')} steps, this run has {len(train)} / {total}: "
                "same --episodes/--epochs as the killed run, or drop --resume"
            )
        model.load_state_dict(ck["model"])
        head.load_state_dict(ck["head"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        norm = TargetNormalizer.from_dict(ck["normalizer"])
        state = ck["state"]
        log.info("%s: resumed at epoch %d step %d", role, state["epoch"], state["step_in_epoch"])
    elif csv_path.exists():
        csv_path.unlink()

    gcache = run_dir / f"groups_{grouping_key(cfg)}"
    bar_g = progress_bar(
        total=len(train) + len(val),
        desc=f"{role} grouping",
        disable=not show_progress,
        unit="cloud",
        leave=False,
    )
    # FPS is a loop of tiny ops: one thread is fastest (several threads only spin, worse still
    # when other processes share the cores); the training step's large ops use more.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        g_train = cached_groups(
            cfg, train.clouds, gcache / f"train_{role}.npz", progress=bar_g.update
        )
        g_val = cached_groups(
            cfg, val.clouds, gcache / f"validation_{role}.npz", progress=bar_g.update
        )
    finally:
        torch.set_num_threads(threads)
    bar_g.close()
    tr = GroupedSplit(train.clouds, g_train, norm.normalize(train.targets), train.targets)
    va = GroupedSplit(val.clouds, g_val, norm.normalize(val.targets), val.targets)

    def loss_fn(xyz: torch.Tensor, y: torch.Tensor, *idx: torch.Tensor) -> torch.Tensor:
        groups = CloudGroups(list(idx[:n_layers]), list(idx[n_layers:]))
        latent, _ = grouped_forward(model, xyz, groups)
        return torch.mean((head(latent) - y) ** 2)

    compiled: Callable[..., torch.Tensor] = loss_fn
    want_compile = pt.compile if use_compile is None else use_compile
    if want_compile:
        compiled = torch.compile(loss_fn, dynamic=False)

    def save_checkpoint() -> None:
        tmp = ckpt_path.with_suffix(".tmp")
        torch.save(
            {
                "format": CKPT_FORMAT,
                "role": role,
                "total_steps": total,
                "train_samples": len(train),
                "model": model.state_dict(),
                "head": head.state_dict(),
                "opt": opt.state_dict(),
                "sched": sched.state_dict(),
                "normalizer": norm.to_dict(),
                "state": state,
                "config": cfg.to_dict(),
            },
            tmp,
        )
        tmp.replace(ckpt_path)

    model.train()
    head.train()
    bar = progress_bar(
        total=total,
        initial=state["global_step"],
        desc=f"train {role}",
        disable=not show_progress,
        unit="step",
    )
    t_start = time.perf_counter() - state["wall_s"]
    while state["global_step"] < total:
        epoch = state["epoch"]
        perm = np.random.default_rng([seed, ROLES.index(role), epoch]).permutation(len(tr))
        losses: list[float] = state.get("epoch_losses", [])
        while state["step_in_epoch"] < steps_per_epoch and state["global_step"] < total:
            k = state["step_in_epoch"]
            xyz, groups, y = make_batch(tr, perm[k * bs : (k + 1) * bs], n_points, n_layers)
            flat = (*groups.centres, *groups.groups)
            try:
                loss = compiled(xyz, y, *flat)
            except Exception as exc:  # compiler unavailable or failing: train eagerly
                if compiled is loss_fn:
                    raise
                log.warning("torch.compile failed (%s); continuing eagerly", exc)
                compiled = loss_fn
                loss = loss_fn(xyz, y, *flat)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(params, 5.0)
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
            state["step_in_epoch"] = k + 1
            state["global_step"] += 1
            state["epoch_losses"] = losses
            bar.update(1)
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}", epoch=epoch)
            if state["global_step"] % pt.checkpoint_every_steps == 0:
                state["wall_s"] = time.perf_counter() - t_start
                save_checkpoint()
        # epoch end (or the step budget ran out mid-epoch)
        metrics = evaluate(model, head, va, norm, n_points)
        row = {
            "epoch": epoch + 1,
            "step": state["global_step"],
            "train_loss": float(np.mean(losses)) if losses else float("nan"),
            "val_loss": metrics["val_loss"],
            "lr": float(sched.get_last_lr()[0]),
            "wall_s": round(time.perf_counter() - t_start, 1),
        }
        _append_csv(csv_path, row, metrics, norm.names)
        state["history"].append({**row, "rmse": metrics["rmse"], "r2": metrics["r2"]})
        log.info(
            "%s epoch %d: train %.4f val %.4f", role, epoch + 1, row["train_loss"], row["val_loss"]
        )
        state["epoch"] = epoch + 1
        state["step_in_epoch"] = 0
        state["epoch_losses"] = []
        state["wall_s"] = time.perf_counter() - t_start
        save_checkpoint()
    bar.close()
    model.eval()
    final = state["history"][-1] if state["history"] else {}
    return RoleResult(role, model, norm, state["history"], final, state["wall_s"], total)


def _append_csv(
    path: Path, row: dict[str, Any], metrics: dict[str, Any], names: tuple[str, ...]
) -> None:
    cols = list(row) + [f"rmse_{n}" for n in names] + [f"r2_{n}" for n in names]
    full = dict(row)
    full.update({f"rmse_{n}": metrics["rmse"][n] for n in names})
    full.update({f"r2_{n}": metrics["r2"][n] for n in names})
    new = not path.exists()
    with path.open("a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        if new:
            w.writeheader()
        w.writerow(full)


def summarize_metrics(final: dict[str, Any]) -> dict[str, Any]:
    """Manifest-friendly per-target validation metrics (rounded)."""
    return {
        "val_loss": round(float(final.get("val_loss", float("nan"))), 5),
        "train_loss": round(float(final.get("train_loss", float("nan"))), 5),
        "per_target": {
            n: {
                "rmse": round(float(final["rmse"][n]), 5),
                "r2": None if final["r2"][n] is None else round(float(final["r2"][n]), 4),
            }
            for n in final.get("rmse", {})
        },
    }


def dump_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2) + "\n")


# ----------------------------------------------------------------------------- the pipeline


# The simulator fields that existed when the dataset format was made: fields added to SimSettings
# later do not invalidate collected data (their defaults reproduce the old behaviour); a changed
# value of any of these does.
_DATA_SIM_KEYS = (
    "slot_s",
    "physics_hz",
    "max_slots",
    "hw_v_max_mps",
    "hw_w_max_radps",
    "v_front_mps",
    "v_max_mps",
    "w_max_radps",
    "goal_distance_scale_m",
    "hinge_limit_deg",
    "box_size_m",
    "box_mass_kg",
    "drive_gain_n_per_mps",
    "drive_yaw_gain_nm_per_radps",
    "drive_force_max_n",
    "track_width_m",
    "accel_max_mps2",
    "yaw_accel_max_radps2",
    "lateral_grip_mu",
    "plate_friction",
    "box_friction",
    "floor_friction",
    "hinge_damping_nms",
    "clamp_preload_mps",
    "solver_iterations",
    "zone_size_m",
    "route_length_m",
    "lidar_preset",
    "lidar_presets",
    "lidar_vfov_deg",
    "lidar_min_range_m",
    "lidar_max_range_m",
    "lidar_threads",
    "shm_key_base",
)


def dataset_fingerprint(settings: Settings) -> str:
    """Hash of everything that shapes the scan data (sim, LiDAR, noise, targets, preprocessing):
    shards collected under other settings are never mixed in."""
    pt = settings.pretrain
    sim = settings.sim.model_dump(mode="json")
    seeds = settings.seeds.model_dump(mode="json")
    keys = (
        "record_every",
        "lidar_preset",
        "noise_max",
        "steer_noise_radps",
        "speed_noise_mps",
        "delay_prob",
        "delay_max_s",
        "noise_warmup_slots",
        "free_cap_m",
        "sectors",
    )
    sim_keys = {k: sim[k] for k in _DATA_SIM_KEYS if k in sim}
    if sim.get("lidar_backend", "pybullet") != "pybullet":  # the reference caster hashes as before
        sim_keys["lidar_backend"] = sim["lidar_backend"]
    blob = {
        "sim": sim_keys,
        "pretrain": {k: getattr(pt, k) for k in keys},
        "encoder_preprocess": {
            k: getattr(settings.encoder, k)
            for k in (
                "range_min_m",
                "range_max_m",
                "z_min_m",
                "z_max_m",
                "voxel_size_m",
                "max_points",
            )
        },
        "seeds": {k: seeds[k] for k in ("train", "validation", "evaluation")},
    }
    import hashlib

    return hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()[:12]


def collect_dataset(
    settings: Settings,
    data_dir: Path,
    train_episodes: int,
    val_episodes: int,
    *,
    show_progress: bool = True,
) -> dict[str, list[Path]]:
    """Shards for both splits (existing ones kept), with a progress bar per split."""
    from training.scan_dataset import collect

    out: dict[str, list[Path]] = {}
    for split, n in (("train", train_episodes), ("validation", val_episodes)):
        bar = progress_bar(total=n, desc=f"rollouts {split}", unit="ep", disable=not show_progress)
        counts = {"samples": 0, "fail": 0}

        def tick(rec: Any, bar: Any = bar, counts: dict[str, int] = counts) -> None:
            if rec is not None:
                counts["samples"] += rec.samples
                counts["fail"] += int(rec.outcome != "success")
            bar.update(1)
            bar.set_postfix(new_samples=counts["samples"], failures=counts["fail"])

        out[split] = collect(settings, data_dir, split, n, progress=tick)  # type: ignore[arg-type]
        bar.close()
    return out


def dataset_stats(paths: dict[str, list[Path]]) -> dict[str, Any]:
    """Episodes, samples, outcomes, points and collection wall time per split (from shards)."""
    from training.scan_dataset import read_shard

    stats: dict[str, Any] = {}
    for split, ps in paths.items():
        samples = 0
        outcomes: dict[str, int] = {}
        wall = 0.0
        points: list[int] = []
        seeds: list[int] = []
        for p in ps:
            rec = read_shard(p)
            samples += rec.samples
            outcomes[rec.outcome] = outcomes.get(rec.outcome, 0) + 1
            wall += rec.collect_s
            points += [len(c) for c in rec.clouds["front"]] + [len(c) for c in rec.clouds["rear"]]
            seeds.append(rec.seed)
        stats[split] = {
            "episodes": len(ps),
            "seeds": [min(seeds), max(seeds)] if seeds else [],
            "samples_per_role": samples,
            "outcomes": outcomes,
            "collect_wall_s": round(wall, 1),
            "points_per_cloud_mean": round(float(np.mean(points)), 1) if points else 0.0,
        }
    return stats


def pretrain_encoders(
    settings: Settings,
    *,
    run_dir: Path,
    models_dir: Path,
    train_episodes: int,
    val_episodes: int,
    epochs: int,
    seed: int,
    resume: bool,
    command: str,
    use_compile: bool | None = None,
    max_steps: int | None = None,
    register: bool = True,
    show_progress: bool = True,
) -> dict[str, Any]:
    """The whole of `ugvedge train encoder`: data, both roles, artifacts. Returns a summary."""
    from training.scan_dataset import load_role_split
    from ugv_client.encoder import OnboardEncoder
    from ugv_client.scan_preprocess import ScanPreprocessor
    from ugvedge.artifacts import ArtifactStore

    torch.set_num_threads(settings.pretrain.torch_threads)
    data_dir = run_dir / f"data_{dataset_fingerprint(settings)}"
    t0 = time.perf_counter()
    paths = collect_dataset(
        settings, data_dir, train_episodes, val_episodes, show_progress=show_progress
    )
    data_wall = time.perf_counter() - t0
    stats = dataset_stats(paths)
    summary: dict[str, Any] = {
        "command": command,
        "seed": seed,
        "data_dir": str(data_dir),
        "dataset": stats,
        "data_wall_s_this_run": round(data_wall, 1),
        "roles": {},
    }
    store = ArtifactStore(models_dir)
    for role in ROLES:
        train = load_role_split(paths["train"], role)
        val = load_role_split(paths["validation"], role)
        t_role = time.perf_counter()
        res = train_role(
            settings,
            role,
            train,
            val,
            run_dir / "pretrain",
            epochs=epochs,
            seed=seed,
            resume=resume,
            use_compile=use_compile,
            max_steps=max_steps,
            show_progress=show_progress,
        )
        metrics = summarize_metrics(res.final)
        meta = {
            "role": role,
            "trained": True,
            "objective": "supervised regression of privileged LiDAR-visible targets (MSE, "
            "z-scored), training/scan_targets.py; head discarded",
            "command": command,
            "seed": seed,
            "epochs": epochs,
            "steps": res.steps,
            "batch_size": settings.pretrain.batch_size,
            "dataset": {
                "fingerprint": dataset_fingerprint(settings),
                "lidar_preset": settings.pretrain.lidar_preset,
                "record_every_slots": settings.pretrain.record_every,
                "train_episodes": stats["train"]["episodes"],
                "train_seeds": stats["train"]["seeds"],
                "train_samples": len(train),
                "val_episodes": stats["validation"]["episodes"],
                "val_seeds": stats["validation"]["seeds"],
                "val_samples": len(val),
            },
            "wall_s": {
                "data_collection_total": round(
                    stats["train"]["collect_wall_s"] + stats["validation"]["collect_wall_s"], 1
                ),
                "training_this_role": round(res.train_wall_s, 1),
            },
            "val_metrics": metrics,
            "target_normalization": res.normalizer.to_dict(),
        }
        enc = OnboardEncoder(
            res.model, ScanPreprocessor.from_settings(settings.encoder), trained=True, meta=meta
        )
        path = enc.save(models_dir / f"encoder_{role}.pt")
        if register:
            store.register(f"encoder_{role}", path, kind="encoder", meta=meta)
        summary["roles"][role] = {
            "artifact": str(path),
            "train_samples": len(train),
            "val_samples": len(val),
            "train_wall_s": round(res.train_wall_s, 1),
            "wall_s_this_run": round(time.perf_counter() - t_role, 1),
            "history": [
                {k: v for k, v in h.items() if k not in ("rmse", "r2")} for h in res.history
            ],
            "val_metrics": metrics,
        }
    dump_json(run_dir / "pretrain" / "summary.json", summary)
    return summary
