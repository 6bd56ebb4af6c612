"""Phase 1: pi1 and pi2 as SB3 PPO policies, trained by DAgger from the privileged expert.

Why DAgger and not PPO from scratch: on this 2-core machine a slot costs ~60 ms (two LiDAR scans,
two PointNet++ encodes, 24 physics steps), so a 2 h budget is ~100k slots, far below what PPO
needs to discover clamped cooperative driving from a 259-d latent. The issue allows a
behaviour-cloning warm start; DAgger (Ross et al. 2011) fixes plain BC's covariate shift.

Rounds r = 0..R-1. Each round rolls ``episodes_per_round`` episodes on train seeds through the
InProcessPair with (k_f, k_r) drawn uniform in 1..127 per episode and the channel latency active:
in every slot the commands executed are the expert's with probability beta_r (round 0: 1), else
the current students' (through the edge's ``infer_batch``). Every slot is labelled with the
expert's commands for that slot's per-role T_up (``ExpertController.act(state, delay_s=T_up)``),
mapped to [0, 1] by the inverse of ugvedge.observation.front_command / rear_command. The
students are SB3 ``PPO`` objects; their Gaussian mean (``policy.action_net`` over the actor
MLP) is fit to the aggregated labels by MSE through the PPO policy's own modules, and their
log_std is set to ``log(action_std)`` for later PPO fine-tuning. After each round the students are
validated on validation seeds (k uniform per episode) and the best round's students are kept.

Outputs under the run dir: data/round{r}_ep{i}.npz (per-episode chunks: a killed run loses at
most one episode per worker), episodes.csv (per training episode: reward per step r1/r2,
success, k), tb/ (TensorBoard), round{r}/pi1.zip, pi2.zip, state.json, best/ (best students).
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

from ugvedge.config import ROLES, Phase1Settings, Settings
from ugvedge.workers import map_in_workers, worker_state

log = logging.getLogger(__name__)

SCAN_KEYS = ("slot", "scan_time", "goal", "k", "pos", "scan_front", "scan_rear")

EPISODE_FIELDS = [
    "phase",
    "round",
    "episode",
    "world_seed",
    "beta",
    "k_front",
    "k_rear",
    "steps",
    "reward1_per_step",
    "reward2_per_step",
    "success",
    "reason",
    "wall_s",
]


_DEFAULTS = Phase1Settings()  # the defaults live in the settings model (ugvedge/config.py)


@dataclass
class Phase1Config:
    """One phase-1 run: the fields of settings.phase1 (``from_settings``), plus the developer
    switch ``untrained`` (untrained encoders + dev codec: tests, never registered)."""

    seed: int = _DEFAULTS.seed
    rounds: int = _DEFAULTS.rounds
    episodes_per_round: int = _DEFAULTS.episodes
    episodes_round0: int = _DEFAULTS.episodes_round0
    betas: tuple[float, ...] = _DEFAULTS.betas
    epochs: int = _DEFAULTS.epochs
    batch_size: int = _DEFAULTS.batch_size
    lr: float = _DEFAULTS.lr
    net_arch: tuple[int, ...] = _DEFAULTS.net_arch
    action_std: float = _DEFAULTS.action_std
    val_episodes: int = _DEFAULTS.val_episodes
    lidar_preset: str | None = _DEFAULTS.lidar_preset
    workers: int = _DEFAULTS.workers
    untrained: bool = False

    @classmethod
    def from_settings(cls, p: Phase1Settings, *, untrained: bool = False) -> Phase1Config:
        d = p.model_dump()
        d["episodes_per_round"] = d.pop("episodes")
        return cls(**d, untrained=untrained)


# --------------------------------------------------------------------------- the PPO students
def new_student(pi: str, seed: int, net_arch: tuple[int, ...], lr: float) -> Any:
    """A fresh SB3 PPO model with the served spaces of ``pi`` (pi1 or pi2)."""
    import gymnasium as gym
    from stable_baselines3 import PPO

    from ugvedge.spaces import POLICY_SPACES

    obs_fn, act_fn = POLICY_SPACES[pi]

    class _Spaces(gym.Env):  # PPO needs an env for its spaces; BC never steps it
        observation_space = obs_fn()
        action_space = act_fn()

        def reset(self, *, seed: int | None = None, options: dict | None = None):
            super().reset(seed=seed)
            return self.observation_space.sample(), {}

        def step(self, action: Any):  # pragma: no cover
            return self.observation_space.sample(), 0.0, True, False, {}

    return PPO(
        "MlpPolicy",
        _Spaces(),
        seed=seed,
        device="cpu",
        learning_rate=lr,
        n_steps=512,
        batch_size=128,
        policy_kwargs={"net_arch": list(net_arch)},
        verbose=0,
    )


def policy_mean(model: Any, obs: Any) -> Any:
    """The PPO policy's Gaussian mean for a (B, obs) tensor, through its own modules."""
    pol = model.policy
    feats = pol.extract_features(obs, pol.pi_features_extractor)
    return pol.action_net(pol.mlp_extractor.forward_actor(feats))


def fit_student(
    model: Any, obs: np.ndarray, act: np.ndarray, cfg: Phase1Config, rng: np.random.Generator
) -> list[float]:
    """Supervised MSE of the policy mean on (obs, expert action01); returns per-epoch loss."""
    import torch

    pol = model.policy
    pol.set_training_mode(True)
    params = [p for n, p in pol.named_parameters() if n != "log_std" and "value" not in n]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    x = torch.from_numpy(obs.astype(np.float32))
    y = torch.from_numpy(act.astype(np.float32))
    losses = []
    n = len(x)
    for _ in range(cfg.epochs):
        perm = rng.permutation(n)
        tot = 0.0
        for i in range(0, n, cfg.batch_size):
            idx = torch.from_numpy(perm[i : i + cfg.batch_size])
            loss = torch.nn.functional.mse_loss(policy_mean(model, x[idx]), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot += float(loss.detach()) * len(idx)
        losses.append(tot / n)
    with torch.no_grad():
        pol.log_std.fill_(math.log(cfg.action_std))
    pol.set_training_mode(False)
    return losses


# --------------------------------------------------------------------------- rollouts (workers)
def _worker_init(settings_json: str, cfg_json: str, student_dir: str | None) -> dict[str, Any]:
    import torch

    torch.set_num_threads(1)
    from simulator.expert import ExpertController
    from training.pair_loop import InProcessPair, untrained_pair

    settings = Settings.model_validate_json(settings_json)
    cfg = Phase1Config(**json.loads(cfg_json))
    if cfg.untrained:
        pair = untrained_pair(settings, lidar_preset=cfg.lidar_preset)
    else:
        pair = InProcessPair.from_artifacts(settings, lidar_preset=cfg.lidar_preset)
    policies = None
    if student_dir:
        from edge_service.policies import PolicySet, load_ppo

        d = Path(student_dir)
        policies = PolicySet(load_ppo("pi1", d / "pi1.zip"), load_ppo("pi2", d / "pi2.zip"), None)
    return {
        "settings": settings,
        "pair": pair,
        "expert": ExpertController(pair.sim),
        "policies": policies,
    }


def _close_pair(w: dict[str, Any]) -> None:
    w["pair"].close()


def _rollout(args: tuple[int, int, float, int, bool]) -> dict[str, Any]:
    """One episode; returns labelled slots and the episode's log row."""
    from edge_service.strategies import FixedStrategy
    from training.envs import expert_action01
    from training.rewards import control_rewards, terminal_reward

    world_seed, ep_seed, beta, _round, record = args
    w = worker_state()
    settings: Settings = w["settings"]
    pair = w["pair"]
    c = settings.codec
    rng = np.random.default_rng(ep_seed)
    kf, kr = (int(v) for v in rng.integers(c.k_min, c.k_max + 1, size=2))
    t0 = time.perf_counter()
    scan_mode = record == "scans"  # expert-only: keep raw scans, encode later (relabel_scans)
    if scan_mode and (w["policies"] is not None or beta < 1.0):
        raise ValueError("scan recording is for expert-driven (beta = 1) rollouts only")
    enc = not scan_mode
    rec: dict[str, list] = {k: [] for k in SCAN_KEYS}
    frames = pair.reset(world_seed, k_initial=(kf, kr), encode=enc)
    hold = FixedStrategy(kf, spec="hold")  # commands only; k stays (kf, kr)
    obs, a1, a2 = [], [], []
    r1s, r2s = [], []
    outcome = None
    while outcome is None:
        cmd_e = pair.expert_commands(frames, w["expert"])
        lab = expert_action01(cmd_e, pair.sim, frames.slot)
        if scan_mode:
            st = frames.state
            rec["slot"].append(frames.slot)
            rec["scan_time"].append(frames.scan_time_s)
            rec["goal"].append(frames.goal)
            rec["k"].append((frames.k["front"], frames.k["rear"]))
            rec["pos"].append((st.front.x, st.front.y, st.rear.x, st.rear.y))
            for role in ROLES:
                rec[f"scan_{role}"].append(frames.scans[role])
            a1.append(lab["front"])
            a2.append(lab["rear"])
        elif record:
            obs.append(frames.control_obs(settings))
            a1.append(lab["front"])
            a2.append(lab["rear"])
        if w["policies"] is not None and rng.random() >= beta:
            cmd = pair.edge_slot(frames, w["policies"], hold).commands
        else:
            cmd = cmd_e
        outcome = pair.apply(frames, cmd)
        terms = control_rewards(pair.world.state(), settings.reward, pair.sim)
        term = terminal_reward(outcome, settings.reward)
        r1s.append(terms.r1 + term)
        r2s.append(terms.r2 + term)
        if outcome is None:
            frames = pair.sense(encode=enc)
    row = {
        "world_seed": world_seed,
        "beta": beta,
        "k_front": kf,
        "k_rear": kr,
        "steps": len(r1s),
        "reward1_per_step": float(np.mean(r1s)),
        "reward2_per_step": float(np.mean(r2s)),
        "success": int(outcome.success),
        "reason": outcome.reason,
        "wall_s": round(time.perf_counter() - t0, 2),
    }
    data = {}
    if scan_mode:
        data = {
            "slot": np.asarray(rec["slot"]),
            "scan_time": np.asarray(rec["scan_time"]),
            "goal": np.asarray(rec["goal"]),
            "k": np.asarray(rec["k"]),
            "pos": np.asarray(rec["pos"]),
            "a1": np.asarray(a1, np.float32),
            "a2": np.asarray(a2, np.float32),
            "world_seed": np.asarray(world_seed),
        }
        for role in ROLES:
            scans = rec[f"scan_{role}"]
            data[f"scan_{role}"] = np.concatenate(scans).astype(np.float32)
            data[f"len_{role}"] = np.asarray([len(x) for x in scans])
    elif record:
        data = {
            "obs": np.asarray(obs, np.float32),
            "a1": np.asarray(a1, np.float32),
            "a2": np.asarray(a2, np.float32),
        }
    return {"row": row, "data": data}


def _map(settings: Settings, cfg: Phase1Config, student_dir: Path | None, jobs: list, on_result):
    init = (settings.model_dump_json(), json.dumps(asdict(cfg)), str(student_dir or ""))
    results = map_in_workers(
        _worker_init, init, _rollout, jobs, workers=cfg.workers, close=_close_pair
    )
    for job, res in zip(jobs, results, strict=True):
        on_result(job, res)


# --------------------------------------------------------------------------- the DAgger loop
def train_phase1(
    settings: Settings,
    run_dir: Path,
    cfg: Phase1Config,
    *,
    resume: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Run (or resume) DAgger; returns the summary (also run_dir/summary.json)."""
    import torch
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    torch.set_num_threads(1)
    run_dir = Path(run_dir)
    data_dir = run_dir / "data"
    state_path = run_dir / "state.json"
    if run_dir.exists() and any(run_dir.iterdir()) and not resume:
        raise RuntimeError(f"{run_dir} is not empty: pass --resume to continue or pick --run-dir")
    data_dir.mkdir(parents=True, exist_ok=True)
    state: dict[str, Any] = {"rounds_done": 0, "wall_s": 0.0, "val": [], "config": asdict(cfg)}
    if resume and state_path.exists():
        state = json.loads(state_path.read_text())
    csv_path = run_dir / "episodes.csv"
    if not csv_path.exists():
        with csv_path.open("w", newline="") as f:
            csv.DictWriter(f, EPISODE_FIELDS).writeheader()
    tb = SummaryWriter(str(run_dir / "tb"))
    val_seeds = list(settings.seeds.range("validation"))[: cfg.val_episodes]
    t_start = time.perf_counter() - float(state["wall_s"])
    rng = np.random.default_rng(cfg.seed)
    # every round's world seeds are a pure function of (seed, round): resume draws the same ones
    scan_dir = run_dir / "scans"
    for r in range(int(state["rounds_done"]), cfg.rounds):
        beta = cfg.betas[min(r, len(cfg.betas) - 1)]
        jobs = []
        relabel: list[tuple[str, str, int]] = []
        for job in round_jobs(settings, cfg, r):
            i = job[1] - cfg.seed * 100_003 - r * 1000
            if (data_dir / f"round{r}_ep{i}.npz").exists():
                continue
            if r == 0 and (scan_dir / f"round0_ep{i}.npz").exists():
                relabel.append(
                    (str(scan_dir / f"round0_ep{i}.npz"), str(data_dir / f"round0_ep{i}.npz"), i)
                )
                continue
            jobs.append((*job, True))
        if relabel:
            _relabel_all(settings, cfg, relabel, csv_path, progress)
        prev = run_dir / f"round{r - 1}" if r > 0 else None
        bar = tqdm(total=len(jobs), desc=f"phase1 round {r} (beta {beta})", disable=not progress)

        def save(job: tuple, res: dict, r: int = r, bar: Any = bar) -> None:
            i = [int(x) for x in (job[1] - cfg.seed * 100_003 - r * 1000,)][0]
            np.savez(data_dir / f"round{r}_ep{i}.npz", **res["data"])
            row = {"phase": 1, "round": r, "episode": i, **res["row"]}
            with csv_path.open("a", newline="") as f:
                csv.DictWriter(f, EPISODE_FIELDS).writerow(row)
            bar.update(1)
            bar.set_postfix(success=row["success"], steps=row["steps"])

        _map(settings, cfg, prev, jobs, save)
        bar.close()
        obs, a1, a2 = _load_data(data_dir, r)
        students = {}
        for pi, y in (("pi1", a1), ("pi2", a2)):
            model = new_student(
                pi, cfg.seed + ROLES.index("front" if pi == "pi1" else "rear"), cfg.net_arch, cfg.lr
            )
            losses = fit_student(model, obs, y, cfg, rng)
            for e, loss in enumerate(losses):
                tb.add_scalar(f"bc/{pi}_loss_round{r}", loss, e)
            tb.add_scalar(f"bc/{pi}_final_loss", losses[-1], r)
            out = run_dir / f"round{r}"
            out.mkdir(exist_ok=True)
            model.save(str(out / f"{pi}.zip"))
            students[pi] = losses[-1]
        val = _validate(settings, cfg, run_dir / f"round{r}", val_seeds, progress)
        val.update(round=r, samples=int(len(obs)), bc_loss=students)
        tb.add_scalar("val/success_rate", val["success_rate"], r)
        state["val"].append(val)
        best = max(state["val"], key=lambda v: (v["success_rate"], v["round"]))
        _copy_best(run_dir, int(best["round"]))
        state["best_round"] = int(best["round"])
        state["rounds_done"] = r + 1
        state["wall_s"] = time.perf_counter() - t_start
        state_path.write_text(json.dumps(state, indent=2))
        log.info("phase1 round %d: %d samples, val success %.2f", r, len(obs), val["success_rate"])
    tb.close()
    summary = {**state, "run_dir": str(run_dir), "best_dir": str(run_dir / "best")}
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _load_data(data_dir: Path, up_to_round: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    obs, a1, a2 = [], [], []
    for r in range(up_to_round + 1):
        for p in sorted(data_dir.glob(f"round{r}_ep*.npz")):
            with np.load(p) as d:
                if "obs" in d and len(d["obs"]):
                    obs.append(d["obs"])
                    a1.append(d["a1"])
                    a2.append(d["a2"])
    if not obs:
        raise RuntimeError(f"no labelled slots under {data_dir}")
    return np.concatenate(obs), np.concatenate(a1), np.concatenate(a2)


def _validate(
    settings: Settings, cfg: Phase1Config, student_dir: Path, seeds: list[int], progress: bool
) -> dict[str, Any]:
    """Students alone (beta 0, k uniform per episode) on validation seeds."""
    rows: list[dict] = []
    jobs = [(int(s), int(10_000_000 + s), 0.0, -1, False) for s in seeds]
    _map(settings, cfg, student_dir, jobs, lambda job, res: rows.append(res["row"]))
    n = len(rows)
    return {
        "episodes": n,
        "success_rate": sum(r["success"] for r in rows) / n if n else 0.0,
        "reasons": {k: sum(r["reason"] == k for r in rows) for k in {r["reason"] for r in rows}},
    }


def _copy_best(run_dir: Path, r: int) -> None:
    import shutil

    best = run_dir / "best"
    best.mkdir(exist_ok=True)
    for pi in ("pi1", "pi2"):
        shutil.copy2(run_dir / f"round{r}" / f"{pi}.zip", best / f"{pi}.zip")
    (best / "round.txt").write_text(str(r))


# --------------------------------------------------------------------------- scan recording
def round_jobs(settings: Settings, cfg: Phase1Config, r: int) -> list[tuple]:
    """The (world seed, episode seed, beta, round) of round r's episodes: a pure function of
    (cfg.seed, r), so collect-only, training and resume all draw the same ones."""
    beta = cfg.betas[min(r, len(cfg.betas) - 1)]
    train_seeds = settings.seeds.range("train")
    rr = np.random.default_rng([cfg.seed, r])
    n = cfg.episodes_round0 if r == 0 else cfg.episodes_per_round
    picks = rr.integers(len(train_seeds), size=n)
    return [
        (int(train_seeds[int(p)]), int(cfg.seed * 100_003 + r * 1000 + i), beta, r)
        for i, p in enumerate(picks)
    ]


def collect_expert_scans(
    settings: Settings, run_dir: Path, cfg: Phase1Config, *, progress: bool = True
) -> dict[str, Any]:
    """Round 0 (beta = 1) before the encoders exist: the expert drives, the raw scans and the
    expert labels are kept (scans/round0_ep{i}.npz); ``train_phase1`` later turns them into
    observations through ``InProcessPair.edge_view`` with the trained encoders and codecs.
    The trajectories do not depend on the encoder (frame size depends on k only)."""
    from dataclasses import replace

    from tqdm import tqdm

    scan_dir = Path(run_dir) / "scans"
    scan_dir.mkdir(parents=True, exist_ok=True)
    jobs = [(*j, "scans") for j in round_jobs(settings, cfg, 0)]
    jobs = [
        j for j in jobs if not (scan_dir / f"round0_ep{j[1] - cfg.seed * 100_003}.npz").exists()
    ]
    bar = tqdm(total=len(jobs), desc="phase1 expert scans", disable=not progress)
    rows = []

    def save(job: tuple, res: dict) -> None:
        i = job[1] - cfg.seed * 100_003
        np.savez(scan_dir / f"round0_ep{i}.npz", **res["data"], row=json.dumps(res["row"]))
        rows.append(res["row"])
        bar.update(1)

    _map(settings, replace(cfg, untrained=True), None, jobs, save)
    bar.close()
    return {"episodes": len(rows), "dir": str(scan_dir)}


def relabel_scans(pair: Any, settings: Settings, path: Path) -> dict[str, np.ndarray]:
    """One recorded episode -> (obs, a1, a2) through the pair's own ``edge_view``."""
    with np.load(path) as d:
        data = {k: d[k] for k in d.files}
    offs = {r: np.concatenate([[0], np.cumsum(data[f"len_{r}"])]) for r in ROLES}
    from ugvedge.channel import ShannonChannel, episode_channel

    seed = int(data["world_seed"])
    pair.edge_memory.clear()  # a new episode: the edge has nothing to reuse yet
    # the channel and the frames' episode seed of the recorded episode, as reset(seed) sets them
    pair.channel = ShannonChannel(episode_channel(settings.channel, seed), pair.pair_id)
    obs = []
    for n in range(len(data["slot"])):
        scans = {r: data[f"scan_{r}"][offs[r][n] : offs[r][n + 1]] for r in ROLES}
        pos = data["pos"][n]
        fr = pair.edge_view(
            scans,
            None,
            int(data["slot"][n]),
            float(data["scan_time"][n]),
            tuple(data["goal"][n]),
            {"front": int(data["k"][n][0]), "rear": int(data["k"][n][1])},
            position_xy={"front": (pos[0], pos[1]), "rear": (pos[2], pos[3])},
            episode_seed=seed,
        )
        obs.append(fr.control_obs(settings))
    return {"obs": np.asarray(obs, np.float32), "a1": data["a1"], "a2": data["a2"]}


def _relabel_job(job: tuple[str, str, int]) -> dict[str, Any]:
    src, dst, i = job
    w = worker_state()
    data = relabel_scans(w["pair"], w["settings"], Path(src))
    np.savez(dst, **data)
    with np.load(src) as d:
        return {"phase": 1, "round": 0, "episode": i, **json.loads(str(d["row"]))}


def _relabel_all(
    settings: Settings,
    cfg: Phase1Config,
    jobs: list[tuple[str, str, int]],
    csv_path: Path,
    progress: bool,
) -> None:
    """Recorded round-0 scans -> observations with this run's encoders/codecs (workers)."""
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), desc="phase1 relabel recorded scans", disable=not progress)
    init = (settings.model_dump_json(), json.dumps(asdict(cfg)), "")

    def write(row: dict[str, Any]) -> None:
        with csv_path.open("a", newline="") as f:
            csv.DictWriter(f, EPISODE_FIELDS).writerow(row)
        bar.update(1)

    for row in map_in_workers(
        _worker_init, init, _relabel_job, jobs, workers=cfg.workers, close=_close_pair
    ):
        write(row)
    bar.close()
