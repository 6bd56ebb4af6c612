"""pi3's behaviour-cloned warm start: the fit follows a rule, the CLI collects, resumes and
refuses what it cannot clone, and phase 2 records the warm start it was given."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from edge_service.policies import load_ppo
from training.phase2 import Phase2Config, build_pi3_model
from training.pi3_clone import METHOD, clone_figures, discounted_returns, fit_clone
from ugvedge.config import Pi3CloneSettings
from ugvedge.observation import K_OBS_DIM
from ugvedge.spaces import spaces_only_env
from ugvedge_cli.main import app
from ugvedge_cli.train_policy_cmd import _init_from_meta

from .test_training_smoke import _sets


def test_discounted_returns() -> None:
    g = discounted_returns(np.array([1.0, 0.0, 2.0], dtype=np.float32), 0.5)
    assert g.tolist() == pytest.approx([1.5, 1.0, 2.0])


def test_fit_follows_a_gain_rule() -> None:
    """A k that rises with the front gain column (as budget:MS does) is learned: the served
    median k tracks it, and the critic explains most of a return that depends on the gain."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    rng = np.random.default_rng(0)
    n = 3000
    obs = rng.uniform(0.0, 1.0, size=(n, K_OBS_DIM)).astype(np.float32)
    gain = obs[:, -2]
    k_front = np.clip(np.round(8 + 100 * gain), 8, 127).astype(np.int64)
    actions = np.stack([k_front - 1, np.full(n, 15)], axis=1).astype(np.int16)
    returns = (-5.0 + 2.0 * gain).astype(np.float32)
    cfg = Pi3CloneSettings(bc_epochs=40, critic_epochs=20)
    model = build_pi3_model(Phase2Config(), DummyVecEnv([lambda: spaces_only_env("pi3")]))
    before = clone_figures(model, obs, actions, returns)
    hold = slice(0, 500)
    losses = fit_clone(
        model, obs, actions, returns, cfg, holdout=(obs[hold], returns[hold]), progress=False
    )
    after = clone_figures(model, obs, actions, returns)
    # the critic kept is the epoch of lowest held-out error
    assert len(losses["critic_holdout"]) == cfg.critic_epochs
    import torch

    with torch.no_grad():
        v = model.policy.predict_values(torch.as_tensor(obs[hold])).flatten().numpy()
    held_mse = float(np.mean((returns[hold] - v) ** 2))
    assert held_mse == pytest.approx(min(losses["critic_holdout"]), rel=1e-4)
    assert losses["bc"][-1] < losses["bc"][0] and losses["critic"][-1] < losses["critic"][0]
    assert after["front"]["mean_abs_error"] < 0.25 * before["front"]["mean_abs_error"]
    assert after["front"]["corr"] > 0.95
    assert after["rear"]["mean_abs_error"] < 6
    assert after["critic_explained_variance"] > 0.8


def _clone_args(tmp: Path, run_dir: Path, pi1: Path, pi2: Path, *extra: str) -> list[str]:
    return [
        *_sets(tmp),
        "--set",
        "phase2.lidar_preset=tiny",
        "train",
        "pi3-clone",
        "--untrained",
        "--pi1",
        str(pi1),
        "--pi2",
        str(pi2),
        "--episodes",
        "2",
        "--holdout",
        "0.5",
        "--bc-epochs",
        "2",
        "--critic-epochs",
        "2",
        "--run-dir",
        str(run_dir),
        *extra,
    ]


def _policies(tmp: Path) -> tuple[Path, Path]:
    """Two untrained pi1/pi2 zips of the served spaces (what --untrained runs freeze)."""
    from stable_baselines3 import PPO

    paths = []
    for pi in ("pi1", "pi2"):
        m = PPO("MlpPolicy", spaces_only_env(pi), n_steps=8, batch_size=8, device="cpu")
        p = tmp / f"{pi}.zip"
        m.save(str(p))
        paths.append(p)
    return paths[0], paths[1]


@pytest.mark.slow
def test_clone_cli_collects_resumes_and_records(tmp_path: Path) -> None:
    pi1, pi2 = _policies(tmp_path)
    run = CliRunner()
    rd = tmp_path / "clone"
    args = _clone_args(tmp_path, rd, pi1, pi2, "--rule", "budget:1:8")
    res = run.invoke(app, [*args, "--json", str(tmp_path / "s.json")])
    assert res.exit_code == 0, res.output
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["method"] == METHOD and s["episodes"] == 2 and s["holdout_episodes"] == 1
    assert s["plan"]["rule"] == "budget:1:8" and s["command"].startswith("ugvedge")
    assert 1 <= s["holdout"]["front"]["mean_k_rule"] <= 127
    load_ppo("pi3", rd / "clone.zip")
    eps = sorted((rd / "episodes").glob("ep_*.npz"))
    assert len(eps) == 2
    ep = np.load(eps[0])
    # the rule's k: budget:1:8 never goes below its floor
    assert ep["obs"].shape[1] == K_OBS_DIM and (ep["actions"] + 1 >= 8).all()
    stamps = [e.stat().st_mtime_ns for e in eps]
    res = run.invoke(app, args)  # the same command again: nothing recollected
    assert res.exit_code == 0, res.output
    assert [e.stat().st_mtime_ns for e in eps] == stamps
    # another plan in the same run dir is refused, not mixed in
    res = run.invoke(app, _clone_args(tmp_path, rd, pi1, pi2, "--rule", "fixed:12"))
    assert res.exit_code == 2 and "another plan" in res.output
    # phase 2's manifest entry for a run started from this clone says how the clone was made
    meta = _init_from_meta(str(rd / "clone.zip"))
    assert meta["warm_start"]["plan"]["rule"] == "budget:1:8"
    assert meta["warm_start"]["holdout"]["slots"] > 0
    assert len(meta["sha256"]) == 64


@pytest.mark.parametrize(
    ("rule", "message"),
    [("drl", "reads pi3"), ("budget:0", "MS > 0"), ("nonsense", "strategy")],
)
def test_clone_cli_refuses_rules_it_cannot_clone(tmp_path: Path, rule: str, message: str) -> None:
    pi1, pi2 = _policies(tmp_path)
    res = CliRunner().invoke(app, _clone_args(tmp_path, tmp_path / "c", pi1, pi2, "--rule", rule))
    assert res.exit_code == 2 and message in res.output, res.output
