"""Phase 2: pi3 (SB3 PPO, MultiDiscrete [127, 127]) on KSelect-v0 with pi1*, pi2* frozen.

Seeded; ``n_envs`` KSelect envs in a SubprocVecEnv (each worker sets torch threads to 1) or a
DummyVecEnv for one. Callbacks: a tqdm bar and per-episode CSV rows (reward per step, success,
k) with TensorBoard scalars (SB3's logger); SB3's ``CheckpointCallback`` every
``checkpoint_every`` steps, kept as one resumable ``checkpoints/latest.zip`` + ``state.json``,
so ``resume=True`` continues from the last one with ``reset_num_timesteps=False``; every
``eval_every`` steps (SB3's ``EveryNTimesteps``) a validation pass on validation seeds
(deterministic pi3) keeping ``best.zip`` (highest success, then highest r3 per step). SB3's
``EvalCallback`` does not fit: it ranks by mean episode reward on an evaluation env, the run
ranks by validation success first, on fixed validation seeds with pi1*/pi2* frozen.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ugvedge.config import Phase2Settings, Settings

log = logging.getLogger(__name__)

EPISODE_FIELDS = [
    "phase",
    "episode",
    "timestep",
    "env",
    "world_seed",
    "steps",
    "reward3_per_step",
    "mean_k_front",
    "mean_k_rear",
    "success",
    "reason",
    "w6",
    "w7",
]


_DEFAULTS = Phase2Settings()  # the defaults live in the settings model (ugvedge/config.py)


def rollout_batch_size(n_steps: int, n_envs: int) -> int:
    """PPO minibatch: 256 slots, or the whole rollout when it is smaller."""
    return min(256, n_steps * n_envs)


def rollout_checkpoint_every(n_steps: int, n_envs: int) -> int:
    """A checkpoint every rollout (at least every 64 steps)."""
    return max(n_steps * n_envs, 64)


@dataclass
class Phase2Config:
    """One phase-2 run: the fields of settings.phase2 (``from_settings``; ``steps`` is
    ``total_steps``, ``envs`` is ``n_envs``), the frozen pi1/pi2, a warm start, and the developer
    switch ``untrained`` (untrained encoders + dev codec: tests, never registered)."""

    seed: int = _DEFAULTS.seed
    total_steps: int = _DEFAULTS.steps
    n_envs: int = _DEFAULTS.envs
    n_steps: int = _DEFAULTS.n_steps
    batch_size: int = rollout_batch_size(_DEFAULTS.n_steps, _DEFAULTS.envs)
    n_epochs: int = _DEFAULTS.n_epochs
    lr: float = _DEFAULTS.lr
    gamma: float = _DEFAULTS.gamma
    gae_lambda: float = _DEFAULTS.gae_lambda
    ent_coef: float = _DEFAULTS.ent_coef
    head: str = _DEFAULTS.head
    shaping: bool = _DEFAULTS.shaping
    net_arch: tuple[int, ...] = _DEFAULTS.net_arch
    checkpoint_every: int = rollout_checkpoint_every(_DEFAULTS.n_steps, _DEFAULTS.envs)
    eval_every: int = _DEFAULTS.eval_every
    eval_episodes: int = _DEFAULTS.eval_episodes
    lidar_preset: str | None = _DEFAULTS.lidar_preset
    pi1_path: str = ""
    pi2_path: str = ""
    w6: float = _DEFAULTS.w6
    w7: float = _DEFAULTS.w7
    coherence_slots: int = _DEFAULTS.coherence_slots
    untrained: bool = False
    init_from: str = ""  # warm start: a pi3 zip whose weights seed a fresh run (the sweep)

    @classmethod
    def from_settings(cls, p: Phase2Settings, **kw: Any) -> Phase2Config:
        """settings.phase2 as a run; ``kw``: pi1_path, pi2_path, untrained, init_from, or any
        field to override."""
        d = p.model_dump()
        d["total_steps"], d["n_envs"] = d.pop("steps"), d.pop("envs")
        d["batch_size"] = rollout_batch_size(d["n_steps"], d["n_envs"])
        d["checkpoint_every"] = rollout_checkpoint_every(d["n_steps"], d["n_envs"])
        return cls(**(d | kw))


def _env_fn(settings_json: str, cfg: Phase2Config, rank: int, split: str = "train"):
    def make() -> Any:
        import torch

        torch.set_num_threads(1)
        from training.envs import KSelectEnv

        s = Settings.model_validate_json(settings_json)
        env = KSelectEnv(
            s,
            pi1_path=cfg.pi1_path,
            pi2_path=cfg.pi2_path,
            lidar_preset=cfg.lidar_preset,
            split=split,
            coherence_slots=cfg.coherence_slots,
            untrained=cfg.untrained,
            shaping_gamma=cfg.gamma if cfg.shaping else None,
        )
        env.reset(seed=cfg.seed * 1000 + rank)
        return env

    return make


def _settings_with_weights(settings: Settings, cfg: Phase2Config) -> Settings:
    rw = settings.reward.model_copy(update={"w6": cfg.w6, "w7": cfg.w7})
    return settings.model_copy(update={"reward": rw})


def validate_pi3(
    model: Any, settings: Settings, cfg: Phase2Config, episodes: int
) -> dict[str, Any]:
    """Deterministic pi3 on the first ``episodes`` validation seeds (in this process)."""
    env = _env_fn(settings.model_dump_json(), cfg, 0, split="validation")()
    seeds = list(settings.seeds.range("validation"))[:episodes]
    wins, ks, rewards = 0, [], []
    try:
        for s in seeds:
            obs, _ = env.reset(options={"world_seed": s})
            done = False
            tot, n = 0.0, 0
            while not done:
                a, _ = model.predict(obs, deterministic=True)
                obs, _r, term, trunc, info = env.step(a)
                ks.append((info["k"]["front"], info["k"]["rear"]))
                tot += info["r3"]  # the paper's r3, without terminal or shaping terms
                n += 1
                done = term or trunc
            wins += int(info.get("success", False))
            rewards.append(tot / max(n, 1))
    finally:
        env.close()
    k = np.asarray(ks, dtype=np.float64)
    return {
        "episodes": len(seeds),
        "success_rate": wins / max(len(seeds), 1),
        "mean_k_front": float(k[:, 0].mean()) if len(k) else 0.0,
        "mean_k_rear": float(k[:, 1].mean()) if len(k) else 0.0,
        "reward_per_step": float(np.mean(rewards)) if rewards else 0.0,
    }


def keep_episode_rows(csv_path: Path, episodes: int) -> None:
    """Keep the first ``episodes`` rows of a run's CSV: the episodes a killed run logged after
    its last checkpoint belong to training the resumed run does not continue, so they go."""
    with csv_path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if len(rows) <= episodes:
        return
    tmp = csv_path.with_suffix(".tmp.csv")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, EPISODE_FIELDS)
        w.writeheader()
        w.writerows(rows[:episodes])
    tmp.replace(csv_path)


def build_pi3_model(cfg: Phase2Config, env: Any, tensorboard_log: str | None = None) -> Any:
    """A fresh SB3 PPO pi3 with this run's head and hyperparameters on ``env`` (a VecEnv, or
    any env carrying KSelect's spaces): the one constructor of the phase-2 runs and of a
    warm start built elsewhere (training/pi3_clone.py), so ``--init-from`` finds the same
    policy class and shapes."""
    from stable_baselines3 import PPO

    if cfg.head not in ("smooth", "mlp"):
        raise ValueError(f"head must be 'smooth' or 'mlp', got {cfg.head!r}")
    from ugvedge.k_policy import SmoothKPolicy

    return PPO(
        SmoothKPolicy if cfg.head == "smooth" else "MlpPolicy",
        env,
        seed=cfg.seed,
        device="cpu",
        learning_rate=cfg.lr,
        n_steps=cfg.n_steps,
        batch_size=cfg.batch_size,
        n_epochs=cfg.n_epochs,
        gamma=cfg.gamma,
        gae_lambda=cfg.gae_lambda,
        ent_coef=cfg.ent_coef,
        policy_kwargs={"net_arch": list(cfg.net_arch)},
        tensorboard_log=tensorboard_log,
        verbose=0,
    )


def train_phase2(
    settings: Settings,
    run_dir: Path,
    cfg: Phase2Config,
    *,
    resume: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Train (or resume) pi3; returns the summary (also run_dir/summary.json)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import (
        BaseCallback,
        CallbackList,
        CheckpointCallback,
        EveryNTimesteps,
    )
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv
    from tqdm import tqdm

    torch.set_num_threads(1)
    settings = _settings_with_weights(settings, cfg)
    run_dir = Path(run_dir)
    ckpt = run_dir / "checkpoints" / "latest.zip"
    state_path = run_dir / "state.json"
    if run_dir.exists() and any(run_dir.iterdir()) and not resume:
        raise RuntimeError(f"{run_dir} is not empty: pass --resume to continue or pick --run-dir")
    (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    state: dict[str, Any] = {
        "timesteps": 0,
        "wall_s": 0.0,
        "episodes": 0,
        "val": [],
        "config": asdict(cfg),
    }
    if resume and state_path.exists():
        state = json.loads(state_path.read_text())
    csv_path = run_dir / "episodes.csv"
    if not csv_path.exists():
        with csv_path.open("w", newline="") as f:
            csv.DictWriter(f, EPISODE_FIELDS).writeheader()
    else:
        keep_episode_rows(csv_path, int(state["episodes"]))
    sj = settings.model_dump_json()
    fns = [_env_fn(sj, cfg, i) for i in range(cfg.n_envs)]
    venv = SubprocVecEnv(fns) if cfg.n_envs > 1 else DummyVecEnv(fns)
    venv.seed(cfg.seed + 7919 * int(state["episodes"]))
    if resume and ckpt.exists():
        model = PPO.load(str(ckpt), env=venv, device="cpu")
        log.info("resumed pi3 from %s at %d steps", ckpt, model.num_timesteps)
    else:
        model = build_pi3_model(cfg, venv, tensorboard_log=str(run_dir / "tb"))
        if cfg.init_from:
            # weights only: optimizer, step count and schedules start fresh for this run
            src = PPO.load(cfg.init_from, device="cpu")
            if type(src.policy) is not type(model.policy):
                raise ValueError(
                    f"--init-from {cfg.init_from}: its policy is {type(src.policy).__name__}, "
                    f"this run builds {type(model.policy).__name__} (check --head)"
                )
            model.policy.load_state_dict(src.policy.state_dict())
            log.info("pi3 initialised from %s", cfg.init_from)
    t_start = time.perf_counter() - float(state["wall_s"])

    def save_checkpoint(model: Any) -> None:
        """``latest.tmp.zip`` (written) replaces ``latest.zip``; state.json beside it."""
        ckpt.with_name("latest.tmp.zip").replace(ckpt)
        state["timesteps"] = int(model.num_timesteps)
        state["wall_s"] = time.perf_counter() - t_start
        state_path.write_text(json.dumps(state, indent=2))

    class _Latest(CheckpointCallback):
        """SB3's checkpoint every ``save_freq`` calls, kept as one resumable file: it saves to
        latest.tmp.zip, which then replaces latest.zip (a kill mid-save keeps the last one)."""

        def _checkpoint_path(self, checkpoint_type: str = "", extension: str = "") -> str:
            return str(ckpt.with_name(f"latest.tmp{checkpoint_type}.{extension}"))

        def save(self) -> None:
            self.model.save(self._checkpoint_path(extension="zip"))
            save_checkpoint(self.model)

        def _on_step(self) -> bool:
            due = self.n_calls % self.save_freq == 0
            super()._on_step()
            if due:
                save_checkpoint(self.model)
            return True

    class _Validate(BaseCallback):
        """Validation episodes (deterministic pi3, validation seeds; ``best.zip``: the highest
        success, then the highest r3 per step), then a checkpoint."""

        def __init__(self, latest: _Latest) -> None:
            super().__init__()
            self.latest = latest

        def _on_step(self) -> bool:
            v = validate_pi3(self.model, settings, cfg, cfg.eval_episodes)
            v["timestep"] = int(self.model.num_timesteps)
            state["val"].append(v)
            for k in ("success_rate", "mean_k_front", "mean_k_rear", "reward_per_step"):
                self.logger.record(f"val/{k}", v[k])
            best = max(state["val"], key=lambda x: (x["success_rate"], x["reward_per_step"]))
            if best is v:
                self.model.save(str(run_dir / "best.zip"))
            self.latest.save()
            return True

    class _Episodes(BaseCallback):
        """Per-episode CSV rows and TensorBoard scalars (the paper's r3, k), a progress bar."""

        def __init__(self) -> None:
            super().__init__()
            self.acc = [dict(r=0.0, n=0, kf=0, kr=0) for _ in range(cfg.n_envs)]
            self.bar = tqdm(
                total=cfg.total_steps,
                initial=int(state["timesteps"]),
                desc=f"phase2 pi3 w6={cfg.w6} w7={cfg.w7}",
                disable=not progress,
            )

        def _on_step(self) -> bool:
            infos, dones = self.locals["infos"], self.locals["dones"]
            for i, (info, d) in enumerate(zip(infos, dones, strict=True)):
                a = self.acc[i]
                a["r"] += float(info["r3"])  # the paper's r3 (the agent also got shaping)
                a["n"] += 1
                a["kf"] += info["k"]["front"]
                a["kr"] += info["k"]["rear"]
                if d:
                    state["episodes"] += 1
                    row = {
                        "phase": 2,
                        "episode": state["episodes"],
                        "timestep": self.num_timesteps,
                        "env": i,
                        "world_seed": "",
                        "steps": a["n"],
                        "reward3_per_step": a["r"] / a["n"],
                        "mean_k_front": a["kf"] / a["n"],
                        "mean_k_rear": a["kr"] / a["n"],
                        "success": int(info.get("success", 0)),
                        "reason": info.get("reason", ""),
                        "w6": cfg.w6,
                        "w7": cfg.w7,
                    }
                    with csv_path.open("a", newline="") as f:
                        csv.DictWriter(f, EPISODE_FIELDS).writerow(row)
                    self.logger.record("episode/reward3_per_step", row["reward3_per_step"])
                    self.logger.record("episode/success", row["success"])
                    self.logger.record("episode/mean_k_front", row["mean_k_front"])
                    self.logger.record("episode/mean_k_rear", row["mean_k_rear"])
                    self.acc[i] = dict(r=0.0, n=0, kf=0, kr=0)
            self.bar.update(len(infos))
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    resumed = resume and ckpt.exists()
    remaining = cfg.total_steps - int(model.num_timesteps if resumed else 0)
    # SB3 counts a callback's calls (one per vector step, n_envs timesteps each)
    latest = _Latest(max(1, math.ceil(cfg.checkpoint_every / cfg.n_envs)), str(ckpt.parent))
    validate = _Validate(latest)
    episodes = _Episodes()
    callbacks = [episodes, latest]
    if cfg.eval_every:
        every = EveryNTimesteps(cfg.eval_every, validate)
        every.last_time_trigger = int(state["timesteps"])  # a resumed run: from its checkpoint
        callbacks.append(every)
    try:
        if remaining > 0:
            model.learn(
                remaining,
                callback=CallbackList(callbacks),
                reset_num_timesteps=not resumed,
                tb_log_name="pi3",
            )
        else:  # resumed a finished run (e.g. to register it): the callbacks never got the model
            for cb in (latest, validate):
                cb.init_callback(model)
            episodes.bar.close()
        latest.save()
        last = state["val"][-1]["timestep"] if state["val"] else None
        if cfg.eval_every and last != int(model.num_timesteps):  # not twice for one step count
            validate.on_step()
    finally:
        venv.close()
    model.save(str(run_dir / "final.zip"))
    if not (run_dir / "best.zip").exists():
        model.save(str(run_dir / "best.zip"))
    state["wall_s"] = time.perf_counter() - t_start
    state_path.write_text(json.dumps(state, indent=2))
    summary = {**state, "run_dir": str(run_dir), "best": str(run_dir / "best.zip")}
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
