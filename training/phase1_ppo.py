"""Phase 1 by PPO: pi1 and pi2 learn together in the same episodes (the paper's Algorithm 1).

Two agents, one world. Every slot of a training episode runs the pipeline evaluation runs
(``training.pair_loop.InProcessPair``: scans, encoders, LSA with the episode's k, real frames,
the channel's T_up, the edge's slot rules); the shared observation s = [x~f, x~r, goal] is
``SlotFrames.control_obs`` (``ugvedge.observation.control_observation``, what the edge's
``infer_batch`` builds), pi1 and pi2 each sample an action from their own SB3 PPO policy, and the
actions become commands through ``ugvedge.observation.front_command`` / ``rear_command`` (the
edge's mapping), applied at scan time + T_up (``InProcessPair.apply``). pi1 is paid r1 and pi2 r2
(``training.rewards``, normalized costs, both + the terminal term). k is drawn per episode
uniform in k_min..k_max and held, so pi1/pi2 learn to drive under whatever k pi3 later picks.

Why two SB3 ``PPO`` objects and one stepping loop instead of a VecEnv: SB3 is single-agent; a
``PairControl-v0`` env per agent would need the other agent inside the env and two worlds. Here
the loop does what ``OnPolicyAlgorithm.collect_rollouts`` does for each model (``policy(obs)`` ->
action, value, log-prob, unclipped action stored, clipped action executed) on one world, fills
each model's own ``RolloutBuffer`` with its own reward and value, computes each one's GAE
(``compute_returns_and_advantage``) and calls each one's unchanged ``PPO.train``. Rollouts are
whole episodes (``episodes_per_update``; 1 = Algorithm 1's "if episode ends: train"), so every
buffer ends on a terminal slot and a checkpoint never cuts an episode. A timeout is terminal (no
bootstrap): it carries the -10 failure term, the slot limit is the task's deadline. A slot the
edge never answers (both frames lost: the UGVs fail safe, ``ugvedge.slot_rules``) stays in the
buffers like any other: its sampled actions had no effect, which costs variance, not bias.

Warm start (``init = "dagger"``): both PPO models start from the registered pi1/pi2 (the DAgger
students, training/phase1.py), whose value heads were never trained. So the first
``critic_warmup_rollouts`` updates fit only the critics (actor parameters frozen: no gradient
reaches them and Adam keeps no state for them), ``critic_warmup_epochs`` epochs each; then both
actors and critics train. A behaviour-cloning term keeps the actors near the expert while the
critics are still poor: weight ``bc_coef * (1 - u / bc_anneal_updates)`` at the u-th actor
update, 0 from then on. The labels are ``ExpertController.act(state, delay_s=T_up)`` mapped to
[0, 1] exactly as DAgger labels them (``training.envs.expert_action01``); the expert only labels,
it never drives.

How the BC term enters (and why this way): as an extra gradient pass on the same Adam optimizer
after every PPO epoch (``ppo_update``): SB3's ``PPO.train`` runs unchanged with ``n_epochs = 1``
once per epoch, then one pass of minibatch steps on ``bc_weight * MSE(policy mean, label)``,
gradient-clipped like PPO's. This reuses SB3's loss, clipping, value loss and logging as they are
instead of copying ``train`` to add one term (alternating passes of PPO and of an auxiliary loss
on one optimizer is also how Phasic Policy Gradient, Cobbe et al. 2021, adds its). Because the
two steps share Adam's moment estimates, the weight does scale the BC step against PPO's (a tiny
weight gives a tiny step) and the term vanishes at weight 0 (the pass is skipped). Early stopping
on KL (``target_kl``) is checked on the whole rollout after each epoch (SB3's own per-minibatch
check is switched off for these calls, since it cannot stop the outer loop), so the BC step's
movement counts toward it too.

From scratch (``init = "scratch"``): fresh policies (``net_arch``, initial std
``scratch_action_std``), no critic warm-up, no BC, the same episode budget and seeds: the
evidence for (or against) the warm start.

Checkpoints (every ``checkpoint_every`` episodes, at an update boundary): both models' zips (SB3
saves the policy and its Adam state), the torch / numpy / python RNG states, the counters
(``state.json``) under ``checkpoints/epNNNNNN/``, made current by an atomic
``checkpoints/latest.json``. Episode i's layout and k are a pure function of (seed, i)
(``episode_plan``), so rerunning the same command resumes with the same next episode; CSV rows
past the checkpoint (a killed run's lost episodes) are dropped and rerun; a run killed before its
first checkpoint starts over (its ``run.json`` marks the dir as this run's). Outputs: episodes.csv
(per episode: r1 and r2 sums and per step, success, reason, k, stage, BC weight, the sampled
actions' MSE to the expert's labels), tb/pi1, tb/pi2 (SB3 loggers), final/pi{1,2}.zip, summary.json.
Nothing here writes models/: shipping is ``ugvedge train phase1-ppo-validate --promote``.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import logging
import math
import os
import random
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ugvedge.config import ROLES, Phase1PpoSettings, Settings
from ugvedge.spaces import spaces_only_env

log = logging.getLogger(__name__)

AGENTS: tuple[str, str] = ("pi1", "pi2")
ROLE_OF = {"pi1": "front", "pi2": "rear"}
# config fields that do not change what an episode or an update does: a resumed run may change them
RESUMABLE_FIELDS = frozenset(
    {"episodes", "checkpoint_every", "val_episodes", "val_strategies", "val_workers"}
)
RUN_FILE = "run.json"
EPISODE_FIELDS = [
    "phase",
    "init",
    "seed",
    "episode",
    "world_seed",
    "k_front",
    "k_rear",
    "mean_k",
    "steps",
    "reward1",
    "reward2",
    "reward1_per_step",
    "reward2_per_step",
    "success",
    "reason",
    "stage",
    "bc_weight",
    "update",
    "expert_mse1",
    "expert_mse2",
    "wall_s",
    "update_s",
]


# --------------------------------------------------------------------------- episodes
def episode_plan(settings: Settings, seed: int, episode: int) -> tuple[int, int, int]:
    """(layout seed, k_front, k_rear) of training episode ``episode`` of run ``seed``.

    A pure function of (seed, episode), so a resumed run, the from-scratch run and the warm-start
    run with the same seed see the same episodes in the same order (paired learning curves)."""
    rng = np.random.default_rng([int(seed), 1, int(episode)])
    train = settings.seeds.range("train")
    c = settings.codec
    world_seed = int(train[int(rng.integers(len(train)))])
    kf, kr = (int(v) for v in rng.integers(c.k_min, c.k_max + 1, size=2))
    return world_seed, kf, kr


@dataclass
class EpisodeData:
    """One training episode's transitions for both agents and its CSV row."""

    obs: np.ndarray  # (T, 259): the shared observation of every slot
    actions: dict[str, np.ndarray]  # pi -> (T, action dim), sampled (unclipped, as SB3 stores)
    values: dict[str, np.ndarray]  # pi -> (T,): each critic's value at collection time
    log_probs: dict[str, np.ndarray]  # pi -> (T,)
    rewards: dict[str, np.ndarray]  # pi -> (T,): r1 for pi1, r2 for pi2, + the terminal term
    labels: dict[str, np.ndarray]  # pi -> (T, action dim): the expert's [0, 1] actions
    row: dict[str, Any] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return int(len(self.obs))


def run_episode(
    pair: Any,
    models: dict[str, Any],
    expert: Any,
    world_seed: int,
    k: tuple[int, int],
) -> EpisodeData:
    """One episode with both PPO policies acting (stochastic), as ``collect_rollouts`` steps."""
    import torch

    from training.envs import expert_action01
    from training.rewards import control_rewards, terminal_reward
    from ugvedge.observation import front_command, rear_command

    settings = pair.settings
    sim, rw = pair.sim, settings.reward
    for m in models.values():
        m.policy.set_training_mode(False)
    t0 = time.perf_counter()
    frames = pair.reset(int(world_seed), k_initial=k)
    obs_l: list[np.ndarray] = []
    acts: dict[str, list[np.ndarray]] = {pi: [] for pi in AGENTS}
    vals: dict[str, list[float]] = {pi: [] for pi in AGENTS}
    lps: dict[str, list[float]] = {pi: [] for pi in AGENTS}
    rews: dict[str, list[float]] = {pi: [] for pi in AGENTS}
    labs: dict[str, list[np.ndarray]] = {pi: [] for pi in AGENTS}
    ks: list[float] = []
    outcome = None
    while outcome is None:
        obs = frames.control_obs(settings)
        lab = expert_action01(pair.expert_commands(frames, expert), sim, frames.slot)
        obs_t = torch.as_tensor(obs[None], dtype=torch.float32)
        clipped: dict[str, np.ndarray] = {}
        for pi in AGENTS:
            model = models[pi]
            with torch.no_grad():
                action, value, log_prob = model.policy(obs_t)
            a = action.cpu().numpy()[0]
            acts[pi].append(a)
            vals[pi].append(float(value.reshape(-1)[0]))
            lps[pi].append(float(log_prob.reshape(-1)[0]))
            low, high = model.action_space.low, model.action_space.high
            clipped[pi] = np.clip(a, low, high)
            labs[pi].append(lab[ROLE_OF[pi]])
        commands = {
            "front": front_command(clipped["pi1"], sim, frames.slot),
            "rear": rear_command(clipped["pi2"], sim, frames.slot),
        }
        obs_l.append(obs)
        ks.append((frames.k["front"] + frames.k["rear"]) / 2.0)
        outcome = pair.apply(frames, commands)
        terms = control_rewards(pair.world.state(), rw, sim)
        term = terminal_reward(outcome, rw)
        rews["pi1"].append(terms.r1 + term)
        rews["pi2"].append(terms.r2 + term)
        if outcome is None:
            frames = pair.sense()
    data = EpisodeData(
        obs=np.asarray(obs_l, np.float32),
        actions={pi: np.asarray(acts[pi], np.float32) for pi in AGENTS},
        values={pi: np.asarray(vals[pi], np.float32) for pi in AGENTS},
        log_probs={pi: np.asarray(lps[pi], np.float32) for pi in AGENTS},
        rewards={pi: np.asarray(rews[pi], np.float32) for pi in AGENTS},
        labels={pi: np.asarray(labs[pi], np.float32) for pi in AGENTS},
    )
    n = data.steps
    mse = {
        pi: float(np.mean((np.clip(data.actions[pi], 0, 1) - data.labels[pi]) ** 2))
        for pi in AGENTS
    }
    data.row = {
        "world_seed": int(world_seed),
        "k_front": int(k[0]),
        "k_rear": int(k[1]),
        "mean_k": float(np.mean(ks)),
        "steps": n,
        "reward1": float(data.rewards["pi1"].sum()),
        "reward2": float(data.rewards["pi2"].sum()),
        "reward1_per_step": float(data.rewards["pi1"].mean()),
        "reward2_per_step": float(data.rewards["pi2"].mean()),
        "success": int(outcome.success),
        "reason": outcome.reason,
        "expert_mse1": mse["pi1"],
        "expert_mse2": mse["pi2"],
        "wall_s": round(time.perf_counter() - t0, 3),
    }
    return data


# --------------------------------------------------------------------------- the PPO agents
def make_agent(
    pi: str, cfg: Phase1PpoSettings, seed: int, net_arch: tuple[int, ...], log_std_init: float
) -> Any:
    """A fresh SB3 PPO model for ``pi`` with this run's hyperparameters."""
    from stable_baselines3 import PPO

    return PPO(
        "MlpPolicy",
        spaces_only_env(pi),
        learning_rate=cfg.learning_rate,
        n_steps=max(cfg.batch_size, 2),  # unused: run_episode fills a buffer per update
        batch_size=cfg.batch_size,
        n_epochs=cfg.n_epochs,
        gamma=cfg.gamma,
        gae_lambda=cfg.gae_lambda,
        clip_range=cfg.clip_range,
        ent_coef=cfg.ent_coef,
        vf_coef=cfg.vf_coef,
        max_grad_norm=cfg.max_grad_norm,
        target_kl=None,  # checked per epoch on the whole rollout by ppo_update
        policy_kwargs={"net_arch": list(net_arch), "log_std_init": log_std_init},
        seed=seed,
        device="cpu",
        verbose=0,
    )


def init_agents(cfg: Phase1PpoSettings, init_paths: dict[str, str] | None) -> dict[str, Any]:
    """pi1, pi2 as PPO models: the warm start's weights (``init_paths``, the DAgger students)
    in a model with this run's hyperparameters, or fresh ones (``init = "scratch"``)."""
    import torch

    from edge_service.policies import load_ppo

    models: dict[str, Any] = {}
    for i, pi in enumerate(AGENTS):
        seed = cfg.seed * 10 + i
        if cfg.init == "scratch":
            std = math.log(cfg.scratch_action_std)
            models[pi] = make_agent(pi, cfg, seed, tuple(cfg.net_arch), std)
            continue
        if not init_paths or pi not in init_paths:
            raise ValueError(f"init 'dagger' needs the students' zips, missing {pi}")
        src = load_ppo(pi, init_paths[pi])  # refuses a model of the wrong spaces
        arch = tuple(src.policy_kwargs.get("net_arch", cfg.net_arch))
        model = make_agent(pi, cfg, seed, arch, 0.0)
        # the whole policy: actor, log_std and the (never trained) critic
        model.policy.load_state_dict(src.policy.state_dict())
        if cfg.warm_action_std is not None:
            with torch.no_grad():
                model.policy.log_std.fill_(math.log(cfg.warm_action_std))
        models[pi] = model
    return models


def _is_critic(name: str) -> bool:
    return name.startswith(("value_net", "mlp_extractor.value_net", "vf_features_extractor"))


@contextlib.contextmanager
def frozen_actor(model: Any) -> Iterator[None]:
    """Actor parameters (policy MLP, action head, log_std) get no gradient inside the block, so
    ``PPO.train`` fits the value function alone (Adam skips parameters without a gradient)."""
    params = [p for n, p in model.policy.named_parameters() if not _is_critic(n)]
    before = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, rg in zip(params, before, strict=True):
            p.requires_grad_(rg)


def policy_mean(model: Any, obs: Any) -> Any:
    """The Gaussian mean of a PPO policy for a (B, obs) tensor, through its own modules (what
    DAgger fits and what the edge serves deterministically)."""
    pol = model.policy
    feats = pol.extract_features(obs, pol.pi_features_extractor)
    return pol.action_net(pol.mlp_extractor.forward_actor(feats))


def fill_buffer(model: Any, episodes: list[EpisodeData], pi: str) -> None:
    """The episodes' transitions of agent ``pi`` -> a fresh ``RolloutBuffer`` of exactly their
    length on the model, with SB3's own GAE (every rollout ends on a terminal slot)."""
    import torch
    from stable_baselines3.common.buffers import RolloutBuffer

    n = sum(e.steps for e in episodes)
    buf = RolloutBuffer(
        n,
        model.observation_space,
        model.action_space,
        device=model.device,
        gae_lambda=model.gae_lambda,
        gamma=model.gamma,
        n_envs=1,
    )
    for ep in episodes:
        for t in range(ep.steps):
            buf.add(
                ep.obs[t : t + 1],
                ep.actions[pi][t : t + 1],
                ep.rewards[pi][t : t + 1],
                np.asarray([t == 0], dtype=np.float32),
                torch.as_tensor([[ep.values[pi][t]]]),
                torch.as_tensor([ep.log_probs[pi][t]]),
            )
    buf.compute_returns_and_advantage(
        last_values=torch.zeros((1, 1)), dones=np.ones(1, dtype=np.float32)
    )
    model.rollout_buffer = buf


def _rollout_kl(model: Any, obs: Any, actions: Any, old_log_prob: Any) -> float:
    """SB3's approximate KL (mean((r - 1) - log r)) of the current policy against the one that
    collected the rollout, over the whole rollout."""
    import torch

    with torch.no_grad():
        _, log_prob, _ = model.policy.evaluate_actions(obs, actions)
        log_ratio = log_prob - old_log_prob
        return float(torch.mean((torch.exp(log_ratio) - 1) - log_ratio))


def _bc_pass(model: Any, obs: Any, labels: Any, weight: float) -> float:
    """One pass of minibatch steps on ``weight * MSE(policy mean, expert label)`` on the model's
    own optimizer; returns the unweighted mean MSE."""
    import torch

    pol = model.policy
    pol.set_training_mode(True)
    n = int(obs.shape[0])
    perm = np.random.permutation(n)  # the global numpy RNG, as SB3's buffer shuffles
    tot = 0.0
    for i in range(0, n, model.batch_size):
        idx = torch.as_tensor(perm[i : i + model.batch_size])
        mse = torch.nn.functional.mse_loss(policy_mean(model, obs[idx]), labels[idx])
        pol.optimizer.zero_grad()
        (weight * mse).backward()
        torch.nn.utils.clip_grad_norm_(pol.parameters(), model.max_grad_norm)
        pol.optimizer.step()
        tot += float(mse.detach()) * len(idx)
    return tot / max(n, 1)


def ppo_update(
    model: Any,
    labels: np.ndarray,
    *,
    epochs: int,
    bc_weight: float,
    actor_frozen: bool,
    target_kl: float | None,
) -> dict[str, float]:
    """One update on the model's filled rollout buffer (see the module docstring): ``epochs``
    calls of SB3's ``PPO.train`` with ``n_epochs = 1``, each followed by a BC pass while
    ``bc_weight > 0``; actors frozen for the critic warm-up."""
    import torch
    from stable_baselines3 import PPO

    buf = model.rollout_buffer
    obs = torch.as_tensor(buf.observations.reshape(buf.buffer_size, -1))
    acts = torch.as_tensor(buf.actions.reshape(buf.buffer_size, -1))
    old_lp = torch.as_tensor(buf.log_probs.reshape(-1))
    lab = torch.as_tensor(labels.reshape(buf.buffer_size, -1))
    saved = model.n_epochs
    model.n_epochs = 1
    done = 0
    kl = 0.0
    bc_mse: list[float] = []
    try:
        with frozen_actor(model) if actor_frozen else contextlib.nullcontext():
            for _ in range(epochs):
                PPO.train(model)
                done += 1
                if bc_weight > 0.0 and not actor_frozen:
                    bc_mse.append(_bc_pass(model, obs, lab, bc_weight))
                kl = _rollout_kl(model, obs, acts, old_lp)
                if target_kl is not None and not actor_frozen and kl > 1.5 * target_kl:
                    break
    finally:
        model.n_epochs = saved
        model.policy.set_training_mode(False)
    with torch.no_grad():
        mse = float(torch.nn.functional.mse_loss(policy_mean(model, obs), lab))
    vals = model.logger.name_to_value
    out = {
        "epochs": float(done),
        "approx_kl_rollout": kl,
        "bc_weight": float(bc_weight),
        "bc_mse": float(np.mean(bc_mse)) if bc_mse else float("nan"),
        "expert_mse_after": mse,
        "value_loss": float(vals.get("train/value_loss", float("nan"))),
        "explained_variance": float(vals.get("train/explained_variance", float("nan"))),
    }
    for k in ("epochs", "approx_kl_rollout", "bc_weight", "expert_mse_after"):
        model.logger.record(f"update/{k}", out[k])
    if bc_mse:
        model.logger.record("update/bc_mse", out["bc_mse"])
    return out


def bc_weight_at(cfg: Phase1PpoSettings, actor_updates: int) -> float:
    """The BC weight of the ``actor_updates``-th actor update: linear from ``bc_coef`` to 0 over
    ``bc_anneal_updates``; always 0 from scratch."""
    if cfg.init == "scratch" or cfg.bc_coef <= 0.0 or cfg.bc_anneal_updates <= 0:
        return 0.0
    return float(cfg.bc_coef * max(0.0, 1.0 - actor_updates / cfg.bc_anneal_updates))


def critic_warmup_rollouts(cfg: Phase1PpoSettings) -> int:
    """Updates with frozen actors at the start (0 from scratch: a random actor's critic is what
    PPO fits anyway)."""
    return 0 if cfg.init == "scratch" else int(cfg.critic_warmup_rollouts)


# --------------------------------------------------------------------------- run bookkeeping
def run_fingerprint(settings: Settings, untrained: bool) -> dict[str, Any]:
    """What a run's episodes and updates depend on; a resume under other values is refused."""
    d = settings.model_dump(mode="json")
    cfg = {k: v for k, v in d["phase1_ppo"].items() if k not in RESUMABLE_FIELDS}
    sim = dict(d["sim"], lidar_preset=settings.phase1_ppo.lidar_preset)
    relevant = {
        "phase1_ppo": cfg,
        "sim": sim,
        **{k: d[k] for k in ("channel", "codec", "reward", "encoder", "seeds")},
        "untrained": untrained,
    }
    arts: dict[str, str] = {}
    if not untrained:
        from ugv_client.artifacts_loader import codec_artifact_name, encoder_artifact_name
        from ugvedge.artifacts import ArtifactStore

        store = ArtifactStore(settings.paths.models_dir)
        for role in ROLES:
            for name in (encoder_artifact_name(role), codec_artifact_name(settings, role)):
                store.path(name)  # verified against its sha256
                arts[name] = str(store.entry(name)["sha256"])
    blob = json.dumps(relevant, sort_keys=True).encode()
    return {"settings_sha256": hashlib.sha256(blob).hexdigest(), "artifacts_sha256": arts}


def _rng_state() -> dict[str, Any]:
    import torch

    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def _set_rng_state(st: dict[str, Any]) -> None:
    import torch

    torch.set_rng_state(st["torch"])
    np.random.set_state(st["numpy"])
    random.setstate(st["python"])


def _write_json_atomic(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    os.replace(tmp, path)


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The checkpoint folder ``checkpoints/latest.json`` points at, or None."""
    ptr = Path(run_dir) / "checkpoints" / "latest.json"
    if not ptr.exists():
        return None
    d = Path(run_dir) / "checkpoints" / json.loads(ptr.read_text())["dir"]
    return d if d.is_dir() else None


def save_checkpoint(run_dir: Path, models: dict[str, Any], state: dict[str, Any]) -> Path:
    """Both models (+ Adam state), the RNG states and ``state`` into checkpoints/epNNNNNN/, then
    the pointer; older checkpoint folders are removed after the pointer moved."""
    import torch

    root = Path(run_dir) / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    name = f"ep{int(state['episodes_done']):06d}"
    d = root / name
    if d.exists():
        shutil.rmtree(d)
    d.mkdir()
    for pi, m in models.items():
        m.save(str(d / f"{pi}.zip"))
    torch.save(_rng_state(), d / "rng.pt")
    (d / "state.json").write_text(json.dumps(state, indent=2))
    _write_json_atomic(root / "latest.json", {"dir": name})
    for old in root.glob("ep*"):
        if old.is_dir() and old.name != name:
            shutil.rmtree(old, ignore_errors=True)
    return d


def load_checkpoint(d: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """(models, state) of checkpoint folder ``d``, with the RNG states restored (after the
    loads: building a model reseeds the global RNGs)."""
    import torch
    from stable_baselines3 import PPO

    models = {pi: PPO.load(str(d / f"{pi}.zip"), device="cpu") for pi in AGENTS}
    state = json.loads((d / "state.json").read_text())
    _set_rng_state(torch.load(d / "rng.pt", weights_only=False))
    return models, state


def _read_rows(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open() as f:
        return list(csv.DictReader(f))


def _write_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, EPISODE_FIELDS)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def _append_row(path: Path, row: dict[str, Any]) -> None:
    with path.open("a", newline="") as f:
        csv.DictWriter(f, EPISODE_FIELDS).writerow(row)


def _make_pair(settings: Settings, untrained: bool) -> Any:
    from training.pair_loop import InProcessPair, untrained_pair

    preset = settings.phase1_ppo.lidar_preset
    if untrained:
        return untrained_pair(settings, lidar_preset=preset)
    return InProcessPair.from_artifacts(settings, lidar_preset=preset)


# --------------------------------------------------------------------------- the training run
def train_phase1_ppo(
    settings: Settings,
    run_dir: Path,
    *,
    init_paths: dict[str, str] | None = None,
    untrained: bool = False,
    progress: bool = True,
    command: str = "",
) -> dict[str, Any]:
    """Train (or resume) pi1 and pi2 by PPO for ``settings.phase1_ppo.episodes`` episodes.

    ``init_paths``: {pi1, pi2: zip} of the warm start (``init = "dagger"``). A run dir with a
    checkpoint is resumed when its fingerprint matches (else RuntimeError); a non-empty run dir
    without one is refused. Returns the summary (also run_dir/summary.json)."""
    import torch
    from stable_baselines3.common.logger import configure
    from tqdm import tqdm

    from simulator.expert import ExpertController

    torch.set_num_threads(1)
    cfg = settings.phase1_ppo
    settings.sim.preset(cfg.lidar_preset)  # ValueError on an unknown preset
    run_dir = Path(run_dir)
    csv_path = run_dir / "episodes.csv"
    fp = run_fingerprint(settings, untrained)
    ckpt = latest_checkpoint(run_dir)
    marker = run_dir / RUN_FILE  # written at a run's start: the dir is a phase-1 PPO run's
    if ckpt is None and run_dir.exists() and any(run_dir.iterdir()) and not marker.exists():
        raise RuntimeError(f"{run_dir} is not empty and is no phase1-ppo run: pick --run-dir")
    saved_fp = None
    if ckpt is not None:
        saved_fp = json.loads((ckpt / "state.json").read_text())["fingerprint"]
    elif marker.exists():  # killed before its first checkpoint: it starts over
        saved_fp = json.loads(marker.read_text())["fingerprint"]
    if saved_fp is not None and saved_fp != fp:
        what = [k for k in fp if saved_fp.get(k) != fp[k]]
        raise RuntimeError(
            f"{run_dir} was trained under other {' and '.join(what)} (training settings, "
            "simulator, channel, rewards, or encoder/codec artifacts); resume it with those, "
            "or pick another --run-dir"
        )
    run_dir.mkdir(parents=True, exist_ok=True)
    pair = _make_pair(settings, untrained)
    try:
        if ckpt is not None:
            models, state = load_checkpoint(ckpt)
            rows = _read_rows(csv_path)[: int(state["episodes_done"])]
            _write_rows(csv_path, rows)  # episodes after the checkpoint are rerun
            log.info("phase1-ppo: resumed %s at episode %d", run_dir, state["episodes_done"])
        else:
            models = init_agents(cfg, init_paths)
            state = {
                "episodes_done": 0,
                "updates": 0,
                "actor_updates": 0,
                "wall_s": 0.0,
                "fingerprint": fp,
                "config": cfg.model_dump(mode="json"),
                "init_sha256": _init_hashes(init_paths) if cfg.init == "dagger" else {},
                "command": command,
                "untrained": untrained,
            }
            _write_rows(csv_path, [])
            _write_json_atomic(marker, {"fingerprint": fp, "command": command})
        loggers = {}
        for pi, m in models.items():
            loggers[pi] = configure(str(run_dir / "tb" / pi), ["tensorboard"])
            m.set_logger(loggers[pi])
        state["config"] = cfg.model_dump(mode="json")  # the resumable fields may have changed
        expert = ExpertController(pair.sim)
        warm = critic_warmup_rollouts(cfg)
        t_start = time.perf_counter() - float(state["wall_s"])
        bar = tqdm(
            total=cfg.episodes,
            initial=int(state["episodes_done"]),
            desc=f"phase1-ppo {cfg.init} seed {cfg.seed}",
            unit="ep",
            disable=not progress,
        )
        last_ckpt = int(state["episodes_done"])
        while int(state["episodes_done"]) < cfg.episodes:
            n_ep = min(cfg.episodes_per_update, cfg.episodes - int(state["episodes_done"]))
            stage = "critic" if int(state["updates"]) < warm else "ppo"
            bc_w = bc_weight_at(cfg, int(state["actor_updates"])) if stage == "ppo" else 0.0
            batch: list[EpisodeData] = []
            for j in range(n_ep):
                i = int(state["episodes_done"]) + j
                world_seed, kf, kr = episode_plan(settings, cfg.seed, i)
                ep = run_episode(pair, models, expert, world_seed, (kf, kr))
                ep.row.update(
                    phase=1,
                    init=cfg.init,
                    seed=cfg.seed,
                    episode=i,
                    stage=stage,
                    bc_weight=round(bc_w, 6),
                    update=int(state["updates"]),
                    update_s="",
                )
                batch.append(ep)
            t_up = time.perf_counter()
            upd = {}
            for pi, m in models.items():
                fill_buffer(m, batch, pi)
                labels = np.concatenate([e.labels[pi] for e in batch])
                m._current_progress_remaining = 1.0 - int(state["episodes_done"]) / cfg.episodes
                upd[pi] = ppo_update(
                    m,
                    labels,
                    epochs=cfg.critic_warmup_epochs if stage == "critic" else cfg.n_epochs,
                    bc_weight=bc_w,
                    actor_frozen=stage == "critic",
                    target_kl=cfg.target_kl,
                )
            batch[-1].row["update_s"] = round(time.perf_counter() - t_up, 3)
            state["updates"] = int(state["updates"]) + 1
            if stage == "ppo":
                state["actor_updates"] = int(state["actor_updates"]) + 1
            for ep in batch:
                _append_row(csv_path, ep.row)
                state["episodes_done"] = int(state["episodes_done"]) + 1
                bar.update(1)
            last = batch[-1].row
            for pi, m in models.items():
                k = "1" if pi == "pi1" else "2"
                m.logger.record("episode/reward_per_step", last[f"reward{k}_per_step"])
                m.logger.record("episode/success", last["success"])
                m.logger.record("episode/expert_mse", last[f"expert_mse{k}"])
                m.logger.dump(step=int(state["episodes_done"]))
            bar.set_postfix(
                stage=stage,
                ok=last["success"],
                r1=f"{last['reward1_per_step']:.3f}",
                r2=f"{last['reward2_per_step']:.3f}",
                bc=f"{bc_w:.2f}",
            )
            state["wall_s"] = time.perf_counter() - t_start
            state["last_update"] = upd
            done = int(state["episodes_done"]) >= cfg.episodes
            if done or int(state["episodes_done"]) - last_ckpt >= cfg.checkpoint_every:
                save_checkpoint(run_dir, models, state)
                last_ckpt = int(state["episodes_done"])
        bar.close()
        for lg in loggers.values():
            lg.close()
    finally:
        pair.close()
    final = run_dir / "final"
    final.mkdir(exist_ok=True)
    for pi, m in models.items():
        m.save(str(final / f"{pi}.zip"))
    rows = _read_rows(csv_path)
    summary = {
        **{k: v for k, v in state.items() if k != "last_update"},
        "run_dir": str(run_dir),
        "final_dir": str(final),
        "episodes_csv": str(csv_path),
        "training_success_rate": (
            sum(int(r["success"]) for r in rows) / len(rows) if rows else 0.0
        ),
        "wall_s_per_episode": float(state["wall_s"]) / max(int(state["episodes_done"]), 1),
    }
    _write_json_atomic(run_dir / "summary.json", summary)
    return summary


def _init_hashes(init_paths: dict[str, str] | None) -> dict[str, str]:
    from ugvedge.artifacts import sha256_file

    return {pi: sha256_file(p) for pi, p in (init_paths or {}).items()}


# --------------------------------------------------------------------------- validation
def validate_phase1(
    settings: Settings,
    candidates: dict[str, dict[str, str]],
    *,
    untrained: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Every candidate {name: {pi1, pi2: zip}} on the same first ``val_episodes`` validation
    seeds under each of ``val_strategies`` (``training.evaluate``, the evaluation pipeline),
    so the comparison is paired: per strategy and pooled, success with its Wilson 95% interval,
    and against the first candidate (the baseline) the exact McNemar p value on the paired
    outcomes. The caller decides what to ship (``ugvedge train phase1-ppo-validate``)."""
    from training.evaluate import EvalSpec, evaluate
    from ugvedge.stats import mcnemar_exact_p, wilson_interval

    cfg = settings.phase1_ppo
    seeds = [int(s) for s in list(settings.seeds.range("validation"))[: cfg.val_episodes]]
    sj = settings.model_dump_json()
    outcomes: dict[str, dict[str, list[int]]] = {}
    per: dict[str, dict[str, Any]] = {}
    for name, paths in candidates.items():
        outcomes[name] = {}
        per[name] = {"paths": dict(paths), "strategies": {}}
        for strat in cfg.val_strategies:
            spec = EvalSpec(sj, strat, "policies", cfg.lidar_preset, None, dict(paths), untrained)
            res = evaluate(spec, seeds, workers=cfg.val_workers, progress=progress)
            ok = [int(e["success"]) for e in res["per_episode"]]
            outcomes[name][strat] = ok
            res.pop("per_episode")
            per[name]["strategies"][strat] = res
        pooled = [o for s in cfg.val_strategies for o in outcomes[name][s]]
        lo, hi = wilson_interval(sum(pooled), len(pooled))
        per[name]["pooled"] = {
            "episodes": len(pooled),
            "successes": sum(pooled),
            "success_rate": sum(pooled) / max(len(pooled), 1),
            "ci95": [round(lo, 4), round(hi, 4)],
        }
    names = list(candidates)
    base = names[0]
    for name in names[1:]:
        cmp: dict[str, Any] = {}
        for strat in [*cfg.val_strategies, "pooled"]:
            if strat == "pooled":
                a = [o for s in cfg.val_strategies for o in outcomes[base][s]]
                b = [o for s in cfg.val_strategies for o in outcomes[name][s]]
            else:
                a, b = outcomes[base][strat], outcomes[name][strat]
            only_base = sum(1 for x, y in zip(a, b, strict=True) if x and not y)
            only_new = sum(1 for x, y in zip(a, b, strict=True) if y and not x)
            cmp[strat] = {
                "only_baseline": only_base,
                "only_candidate": only_new,
                "mcnemar_p": mcnemar_exact_p(only_base, only_new),
            }
        per[name]["vs_baseline"] = cmp
        per[name]["at_least_as_good"] = (
            per[name]["pooled"]["successes"] >= per[base]["pooled"]["successes"]
        )
    return {
        "split": "validation",
        "seeds": [seeds[0], seeds[-1]] if seeds else [],
        "episodes_per_strategy": len(seeds),
        "strategies": list(cfg.val_strategies),
        "lidar_preset": cfg.lidar_preset,
        "baseline": base,
        "candidates": per,
    }
