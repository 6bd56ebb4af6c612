"""Phase 2: pi3 (SB3 PPO, MultiDiscrete [127, 127]) on KSelect-v0 with pi1*, pi2* frozen.

Seeded; ``n_envs`` KSelect envs in a SubprocVecEnv (each worker sets torch threads to 1) or a
DummyVecEnv for one. Callbacks: a tqdm bar; per-episode CSV rows (reward per step, success, k);
TensorBoard (SB3's logger + ours); a checkpoint (``checkpoints/latest.zip`` + ``state.json``)
every ``checkpoint_every`` steps, so ``resume=True`` continues from the last one with
``reset_num_timesteps=False``; a validation pass every ``eval_every`` steps on validation seeds
(deterministic pi3) keeping ``best.zip`` (highest success, then lowest mean k).
"""

from __future__ import annotations

import csv
import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ugvedge.config import Settings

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


@dataclass
class Phase2Config:
    seed: int = 0
    total_steps: int = 40_000
    n_envs: int = 2
    n_steps: int = 512
    batch_size: int = 256
    n_epochs: int = 10
    lr: float = 3e-4
    # r3's latency term is paid one slot after the k that caused it; a short horizon keeps the
    # terminal +-10 and the slow box-distance term from drowning it (docs/TRAINING.md)
    gamma: float = 0.9
    gae_lambda: float = 0.9
    ent_coef: float = 0.001
    head: str = "smooth"  # "smooth": ugvedge.k_policy.SmoothKPolicy; "mlp": SB3's MlpPolicy
    shaping: bool = True  # potential-based shaping of the w6 term (training/envs.py, KSelect)
    net_arch: tuple[int, ...] = (256, 256)
    checkpoint_every: int = 2048
    eval_every: int = 8192
    eval_episodes: int = 6
    lidar_preset: str | None = "light"
    pi1_path: str = ""
    pi2_path: str = ""
    w6: float = 0.8
    w7: float = 0.2
    coherence_slots: int = 1
    untrained: bool = False
    init_from: str = ""  # warm start: a pi3 zip whose weights seed a fresh run (the sweep)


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
    from stable_baselines3.common.callbacks import BaseCallback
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
    sj = settings.model_dump_json()
    fns = [_env_fn(sj, cfg, i) for i in range(cfg.n_envs)]
    venv = SubprocVecEnv(fns) if cfg.n_envs > 1 else DummyVecEnv(fns)
    venv.seed(cfg.seed + 7919 * int(state["episodes"]))
    if resume and ckpt.exists():
        model = PPO.load(str(ckpt), env=venv, device="cpu")
        log.info("resumed pi3 from %s at %d steps", ckpt, model.num_timesteps)
    else:
        if cfg.head not in ("smooth", "mlp"):
            raise ValueError(f"head must be 'smooth' or 'mlp', got {cfg.head!r}")
        from ugvedge.k_policy import SmoothKPolicy

        model = PPO(
            SmoothKPolicy if cfg.head == "smooth" else "MlpPolicy",
            venv,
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
            tensorboard_log=str(run_dir / "tb"),
            verbose=0,
        )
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

    class _Cb(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.acc = [dict(r=0.0, n=0, kf=0, kr=0) for _ in range(cfg.n_envs)]
            self.bar = tqdm(
                total=cfg.total_steps,
                initial=int(state["timesteps"]),
                desc=f"phase2 pi3 w6={cfg.w6} w7={cfg.w7}",
                disable=not progress,
            )
            self.last_ckpt = int(state["timesteps"])
            self.last_eval = int(state["timesteps"])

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
            if self.num_timesteps - self.last_ckpt >= cfg.checkpoint_every:
                self._checkpoint()
            if cfg.eval_every and self.num_timesteps - self.last_eval >= cfg.eval_every:
                self._validate()
            return True

        def _checkpoint(self) -> None:
            self.last_ckpt = self.num_timesteps
            tmp = ckpt.with_name("latest.tmp.zip")
            self.model.save(str(tmp))
            tmp.replace(ckpt)
            state["timesteps"] = int(self.num_timesteps)
            state["wall_s"] = time.perf_counter() - t_start
            state_path.write_text(json.dumps(state, indent=2))

        def _validate(self) -> None:
            self.last_eval = self.num_timesteps
            v = validate_pi3(self.model, settings, cfg, cfg.eval_episodes)
            v["timestep"] = int(self.num_timesteps)
            state["val"].append(v)
            for k in ("success_rate", "mean_k_front", "mean_k_rear", "reward_per_step"):
                self.logger.record(f"val/{k}", v[k])
            best = max(state["val"], key=lambda x: (x["success_rate"], x["reward_per_step"]))
            if best is v:
                self.model.save(str(run_dir / "best.zip"))
            self._checkpoint()

        def _on_training_end(self) -> None:
            self.bar.close()

    remaining = cfg.total_steps - int(model.num_timesteps if resume and ckpt.exists() else 0)
    cb = _Cb()
    try:
        if remaining > 0:
            model.learn(
                remaining,
                callback=cb,
                reset_num_timesteps=not (resume and ckpt.exists()),
                tb_log_name="pi3",
            )
        else:  # resumed a finished run (e.g. to register it): the callback never got the model
            cb.init_callback(model)
            cb.num_timesteps = int(model.num_timesteps)
        cb._checkpoint()
        last = state["val"][-1]["timestep"] if state["val"] else None
        if cfg.eval_every and last != int(model.num_timesteps):  # not twice for one step count
            cb._validate()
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
