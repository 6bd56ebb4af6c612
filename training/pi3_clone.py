"""pi3's warm start by behaviour cloning a rule-based k strategy, for PPO to train on from there.

Why: PPO from scratch on r3 does not find a k that follows the gain (docs/TRAINING.md: 102k
steps on the markov channel end at a near-constant k). Between two k choices r3's latency term
differs by about 0.01 per slot, against the box-distance term's noise, and a policy that starts
flat has to find the adaptive direction by chance. A floored latency budget (``budget:1:8``)
does adapt and does well (docs/FRONTIER.md), so it is the start: pi3's actor learns the rule's
k from the rule's own episodes, its critic learns the returns of those episodes, and phase 2
(``train phase2 --init-from``) then trains the whole policy by PPO on r3, free to move away
from the rule wherever r3 says so. The same pattern as phase 1 (the DAgger students as PPO's
warm start); the manifest records the rule, the fit and the PPO run.

What is fitted:
- the actor by cross-entropy on the rule's (s3, k) pairs: the smooth head's distribution puts
  its mass around the rule's k, and its median (the served, deterministic k) follows it;
- the critic, with the actor fixed, by least squares on the discounted returns (phase 2's gamma,
  the reward PPO sees: r3, the failure penalty and the potential-based shaping) of the same
  slots, keeping the epoch of lowest error on the held-out episodes; a timeout's return is
  cut at the last slot.

Episodes run on training seeds (one ``KSelectEnv``, pi1/pi2 frozen as in phase 2), each saved
as it finishes (``episodes/ep_NNN.npz``), so a killed collection resumes where it stopped.
A share (``holdout``) of the episodes stays out of the fit for its figures: how far the median
k lies from the rule's, and the critic's explained variance.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from training.phase2 import Phase2Config, _env_fn, _settings_with_weights, build_pi3_model
from ugvedge.config import Pi3CloneSettings, Settings

log = logging.getLogger(__name__)

METHOD = "behaviour cloning of a k strategy (training/pi3_clone.py)"


def episode_seeds(settings: Settings, cfg: Pi3CloneSettings) -> list[int]:
    """The training-split layout seeds of the clone's episodes, fixed by ``cfg.seed``."""
    split = settings.seeds.range("train")
    rng = np.random.default_rng(cfg.seed)
    idx = rng.choice(len(split), size=cfg.episodes, replace=False)
    return [int(split[int(i)]) for i in idx]


def episode_path(run_dir: Path, i: int) -> Path:
    """Where the clone's i-th episode is kept (its presence means: collected)."""
    return run_dir / "episodes" / f"ep_{i:03d}.npz"


def collect_episode(env: Any, rule: Any, world_seed: int) -> dict[str, np.ndarray]:
    """One KSelect episode with ``rule`` choosing each next k from the gain the edge saw, as
    the edge's strategy would: the s3 observations, the actions (k - 1) and PPO's rewards."""
    obs, _ = env.reset(options={"world_seed": world_seed})
    observations, actions, rewards = [], [], []
    done, info = False, {}
    while not done:
        fr = env.frames
        k = rule.choose(
            pair_id=env.pair.pair_id,
            slot=fr.slot,
            gains_db=(fr.gain_db["front"], fr.gain_db["rear"]),
            pi3_k=None,
        )
        a = np.array([k[0] - 1, k[1] - 1], dtype=np.int64)
        observations.append(obs)
        actions.append(a)
        obs, r, term, trunc, info = env.step(a)
        rewards.append(r)
        done = term or trunc
    return {
        "obs": np.asarray(observations, dtype=np.float32),
        "actions": np.asarray(actions, dtype=np.int16),
        "rewards": np.asarray(rewards, dtype=np.float32),
        "success": np.asarray(bool(info.get("success", False))),
        "reason": np.asarray(str(info.get("reason", ""))),
        "world_seed": np.asarray(world_seed),
    }


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = sum_j gamma^j r_{t+j} to the episode's end."""
    g = np.zeros(len(rewards), dtype=np.float64)
    acc = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        acc = float(rewards[t]) + gamma * acc
        g[t] = acc
    return g.astype(np.float32)


def _param_groups(model: Any) -> tuple[list[Any], list[Any]]:
    """(actor parameters, critic parameters) of an SB3 actor-critic policy."""
    p = model.policy
    actor = list(p.mlp_extractor.policy_net.parameters()) + list(p.action_net.parameters())
    critic = list(p.mlp_extractor.value_net.parameters()) + list(p.value_net.parameters())
    return actor, critic


def _epoch(opt: Any, n: int, size: int, rng: np.random.Generator, batch_loss: Any) -> float:
    """One pass over ``n`` slots in shuffled minibatches of ``size``: a gradient step on each
    ``batch_loss(indices)``; the slot-weighted mean loss."""
    order = rng.permutation(n)
    tot = 0.0
    for i in range(0, n, size):
        b = order[i : i + size]
        loss = batch_loss(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
        tot += loss.item() * len(b)
    return tot / n


def fit_clone(
    model: Any,
    obs: np.ndarray,
    actions: np.ndarray,
    returns: np.ndarray,
    cfg: Pi3CloneSettings,
    *,
    holdout: tuple[np.ndarray, np.ndarray] | None = None,
    progress: bool = True,
) -> dict[str, list[float]]:
    """The actor by cross-entropy on the rule's actions, then the critic on the returns with
    the actor fixed (module docstring); the per-epoch losses. With ``holdout`` (observations,
    returns of episodes kept out of the fit) the critic keeps the epoch of lowest held-out
    error: s3 holds no goal distance, so most of a return's spread (how long the route is)
    is beyond it, and further epochs only memorize the fitted episodes."""
    import torch
    from tqdm import tqdm

    rng = np.random.default_rng(cfg.seed)
    obs_t = torch.as_tensor(obs)
    act_t = torch.as_tensor(actions.astype(np.int64))
    ret_t = torch.as_tensor(returns)
    actor, critic = _param_groups(model)
    losses: dict[str, list[float]] = {"bc": [], "critic": [], "critic_holdout": []}

    def bc_loss(b: Any) -> Any:
        return -model.policy.get_distribution(obs_t[b]).log_prob(act_t[b]).mean()

    def value_loss(o: Any, r: Any) -> Any:
        return torch.nn.functional.mse_loss(model.policy.predict_values(o).flatten(), r)

    opt = torch.optim.Adam(actor, lr=cfg.lr)
    for _ in tqdm(range(cfg.bc_epochs), desc="pi3 clone: actor", disable=not progress):
        losses["bc"].append(_epoch(opt, len(obs), cfg.batch_size, rng, bc_loss))
    opt = torch.optim.Adam(critic, lr=cfg.lr)
    hold = None if holdout is None else (torch.as_tensor(holdout[0]), torch.as_tensor(holdout[1]))
    best: tuple[float, dict[str, Any]] | None = None
    for _ in tqdm(range(cfg.critic_epochs), desc="pi3 clone: critic", disable=not progress):
        losses["critic"].append(
            _epoch(opt, len(obs), cfg.batch_size, rng, lambda b: value_loss(obs_t[b], ret_t[b]))
        )
        if hold is not None:
            with torch.no_grad():
                h = value_loss(*hold).item()
            losses["critic_holdout"].append(h)
            if best is None or h < best[0]:
                best = (h, {k: v.clone() for k, v in model.policy.state_dict().items()})
    if best is not None:
        model.policy.load_state_dict(best[1])
    return losses


def clone_figures(
    model: Any, obs: np.ndarray, actions: np.ndarray, returns: np.ndarray
) -> dict[str, Any]:
    """How well the fitted policy follows the rule on ``obs``: the served (median) k against
    the rule's per role, the cross-entropy, and the critic's explained variance."""
    import torch

    with torch.no_grad():
        obs_t = torch.as_tensor(obs)
        k_served = model.policy._predict(obs_t, deterministic=True).numpy() + 1
        nll = float(
            -model.policy.get_distribution(obs_t)
            .log_prob(torch.as_tensor(actions.astype(np.int64)))
            .mean()
        )
        v = model.policy.predict_values(obs_t).flatten().numpy()
    k_rule = actions.astype(np.int64) + 1
    out: dict[str, Any] = {"slots": len(obs), "cross_entropy": nll}
    for i, role in enumerate(("front", "rear")):
        err = np.abs(k_served[:, i] - k_rule[:, i])
        out[role] = {
            "mean_k_rule": float(k_rule[:, i].mean()),
            "mean_k_served": float(k_served[:, i].mean()),
            "mean_abs_error": float(err.mean()),
            "within_2": float((err <= 2).mean()),
            "corr": float(np.corrcoef(k_served[:, i], k_rule[:, i])[0, 1])
            if k_rule[:, i].std() > 0 and k_served[:, i].std() > 0
            else float("nan"),
        }
    var = float(np.var(returns))
    out["critic_explained_variance"] = float(1.0 - np.var(returns - v) / var) if var > 0 else 0.0
    return out


def clone_pi3(
    settings: Settings,
    run_dir: Path,
    cfg: Pi3CloneSettings,
    phase2: Phase2Config,
    *,
    command: str = "",
    progress: bool = True,
) -> dict[str, Any]:
    """Collect (or resume) the rule's episodes, fit pi3, save ``run_dir/clone.zip``; returns
    the summary (also ``run_dir/summary.json``, with ``command``: what made it)."""
    import torch
    from tqdm import tqdm

    from edge_service.strategies import strategy_from_settings
    from ugvedge.spaces import spaces_only_env

    torch.set_num_threads(1)
    torch.manual_seed(cfg.seed)
    settings = _settings_with_weights(settings, phase2)
    rule = strategy_from_settings(cfg.rule, settings)
    if getattr(rule, "needs_pi3", False):
        raise ValueError(f"rule {cfg.rule!r} reads pi3; clone a rule-based strategy")
    run_dir = Path(run_dir)
    episode_path(run_dir, 0).parent.mkdir(parents=True, exist_ok=True)
    plan_path = run_dir / "plan.json"
    plan = {"rule": cfg.rule, "seed": cfg.seed, "episodes": cfg.episodes}
    plan |= {"w6": phase2.w6, "w7": phase2.w7, "gamma": phase2.gamma, "shaping": phase2.shaping}
    plan |= {"lidar_preset": phase2.lidar_preset, "channel_mode": settings.channel.mode}
    if plan_path.exists() and json.loads(plan_path.read_text()) != plan:
        raise RuntimeError(
            f"{run_dir} holds episodes of another plan ({plan_path}); pick another --run-dir"
        )
    plan_path.write_text(json.dumps(plan, indent=2))
    seeds = episode_seeds(settings, cfg)
    t0 = time.perf_counter()
    todo = [i for i in range(len(seeds)) if not episode_path(run_dir, i).exists()]
    if todo:
        env = _env_fn(settings.model_dump_json(), phase2, 0)()
        try:
            for i in tqdm(todo, desc=f"pi3 clone: {cfg.rule} episodes", disable=not progress):
                data = collect_episode(env, rule, seeds[i])
                tmp = episode_path(run_dir, i).with_suffix(".tmp.npz")
                np.savez(tmp, **data)
                tmp.replace(episode_path(run_dir, i))
        finally:
            env.close()
    episodes = [dict(np.load(episode_path(run_dir, i))) for i in range(len(seeds))]
    n_hold = int(round(cfg.holdout * len(episodes)))
    if len(episodes) - n_hold < 1:
        raise ValueError(f"{len(episodes)} episodes leave none to fit with holdout {cfg.holdout}")
    parts: dict[str, dict[str, np.ndarray]] = {}
    for name, eps in (("fit", episodes[n_hold:]), ("holdout", episodes[:n_hold])):
        if not eps:
            continue
        parts[name] = {
            "obs": np.concatenate([e["obs"] for e in eps]),
            "actions": np.concatenate([e["actions"] for e in eps]),
            "returns": np.concatenate(
                [discounted_returns(e["rewards"], phase2.gamma) for e in eps]
            ),
        }
    from stable_baselines3.common.vec_env import DummyVecEnv

    model = build_pi3_model(phase2, DummyVecEnv([lambda: spaces_only_env("pi3")]))
    fit, held = parts["fit"], parts.get("holdout")
    losses = fit_clone(
        model,
        fit["obs"],
        fit["actions"],
        fit["returns"],
        cfg,
        holdout=(held["obs"], held["returns"]) if held else None,
        progress=progress,
    )
    model.save(str(run_dir / "clone.zip"))
    successes = [bool(e["success"]) for e in episodes]
    summary = {
        "method": METHOD,
        "plan": plan,
        "settings": cfg.model_dump(),
        "episodes": len(episodes),
        "holdout_episodes": n_hold,
        "rule_success_rate": float(np.mean(successes)),
        "rule_failures": [str(e["reason"]) for e in episodes if not bool(e["success"])],
        "losses_last": {k: v[-1] for k, v in losses.items() if v},
        "critic_epoch_kept": (
            int(np.argmin(losses["critic_holdout"])) + 1
            if losses["critic_holdout"]
            else cfg.critic_epochs
        ),
        "fit": clone_figures(model, fit["obs"], fit["actions"], fit["returns"]),
        "holdout": clone_figures(model, **parts["holdout"]) if "holdout" in parts else None,
        "fit_wall_s": round(time.perf_counter() - t0, 1),
        "clone": str(run_dir / "clone.zip"),
        "command": command,
    }
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
