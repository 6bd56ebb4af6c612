"""Phase 1 by PPO (training/phase1_ppo.py): tiny-budget smoke runs as tests (cleanrl style).

Untrained encoders, the tiny LiDAR preset and 30-slot episodes: these check the machinery (two
agents in one world, both updated, the critic warm-up, the BC schedule, resume, scratch, the
edge's observation/action mapping, validation, the CLI and the figures), not learning.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from training.phase1 import new_student
from training.phase1_ppo import (
    AGENTS,
    bc_weight_at,
    episode_plan,
    fill_buffer,
    init_agents,
    ppo_update,
    run_episode,
    train_phase1_ppo,
)
from ugvedge.config import Settings, load_settings

from .conftest import TINY_OVERRIDES

PPO_TINY = {
    "lidar_preset": "tiny",
    "critic_warmup_rollouts": 1,
    "critic_warmup_epochs": 2,
    "n_epochs": 2,
    "bc_anneal_updates": 2,
    "checkpoint_every": 1,
}


def _settings(episodes: int, **ppo: Any) -> Settings:
    return load_settings(
        overrides={
            **TINY_OVERRIDES,
            "sim": {"max_slots": 30},
            "phase1_ppo": {**PPO_TINY, "episodes": episodes, **ppo},
        }
    )


@pytest.fixture(scope="module")
def students(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """Stand-in warm-start students for the smoke runs: PPO models of the served spaces whose
    actor outputs a hand-set constant action (pi1 straight, pi2 the convoy speed + the clamp
    preload) with std 0.05, as the DAgger students have; not trained policies. With it the
    tiny episodes last 10-30 slots instead of dropping the box in slot 2."""
    d = tmp_path_factory.mktemp("students")
    out = {}
    for i, pi in enumerate(AGENTS):
        m = new_student(pi, i, (32, 32), 1e-3)
        with torch.no_grad():
            m.policy.log_std.fill_(math.log(0.05))
            m.policy.action_net.weight.zero_()
            m.policy.action_net.bias.copy_(torch.tensor([0.5] if pi == "pi1" else [0.5, 0.7]))
        m.save(str(d / f"{pi}.zip"))
        out[pi] = str(d / f"{pi}.zip")
    return out


def _rows(run: Path) -> list[dict[str, str]]:
    with (run / "episodes.csv").open() as f:
        return list(csv.DictReader(f))


def _params(path: Path) -> dict[str, torch.Tensor]:
    from stable_baselines3 import PPO

    return {n: p.detach().clone() for n, p in PPO.load(str(path)).policy.named_parameters()}


def test_bc_weight_anneals_linearly_to_zero() -> None:
    cfg = _settings(1, bc_coef=2.0, bc_anneal_updates=4).phase1_ppo
    assert [bc_weight_at(cfg, u) for u in range(6)] == [2.0, 1.5, 1.0, 0.5, 0.0, 0.0]
    scratch = cfg.model_copy(update={"init": "scratch"})
    assert bc_weight_at(scratch, 0) == 0.0


def test_warm_start_copies_the_students_into_this_runs_ppo(students: dict[str, str]) -> None:
    cfg = _settings(1, learning_rate=3e-5, warm_action_std=0.1).phase1_ppo
    models = init_agents(cfg, students)
    for pi in AGENTS:
        src = _params(Path(students[pi]))
        got = {n: p.detach() for n, p in models[pi].policy.named_parameters()}
        assert all(torch.equal(src[n], got[n]) for n in src if n != "log_std")
        assert torch.allclose(got["log_std"].exp(), torch.tensor(0.1))
        assert models[pi].learning_rate == 3e-5 and models[pi].target_kl is None
    with pytest.raises(ValueError, match="students"):
        init_agents(cfg, None)


def test_warm_start_runs_both_agents_critic_first_then_bc_annealed(
    tmp_path: Path, students: dict[str, str]
) -> None:
    run = tmp_path / "run"
    out = train_phase1_ppo(_settings(4), run, init_paths=students, untrained=True, progress=False)
    rows = _rows(run)
    assert [int(r["episode"]) for r in rows] == [0, 1, 2, 3]
    assert [r["stage"] for r in rows] == ["critic", "ppo", "ppo", "ppo"]
    assert [float(r["bc_weight"]) for r in rows] == [0.0, 1.0, 0.5, 0.0]
    s = _settings(4)
    for r in rows:  # the planned episodes, k held per episode
        assert (int(r["world_seed"]), int(r["k_front"]), int(r["k_rear"])) == episode_plan(
            s, 0, int(r["episode"])
        )
        assert float(r["mean_k"]) == (int(r["k_front"]) + int(r["k_rear"])) / 2
        assert int(r["steps"]) >= 1 and r["reason"]
        assert float(r["reward1"]) < 0 and float(r["reward2"]) < 0
    assert out["episodes_done"] == 4 and out["updates"] == 4 and out["actor_updates"] == 3
    for pi in AGENTS:  # both agents learned: actor and critic moved from the warm start
        before, after = _params(Path(students[pi])), _params(run / "final" / f"{pi}.zip")
        changed = {n for n in before if not torch.equal(before[n], after[n])}
        assert any(n.startswith("mlp_extractor.policy_net") for n in changed), pi
        assert any(n.startswith("value_net") for n in changed), pi
    assert (run / "tb" / "pi1").is_dir() and (run / "tb" / "pi2").is_dir()


def test_critic_warmup_freezes_the_actor(students: dict[str, str]) -> None:
    """One update with the actor frozen moves the critic only; the next (BC on) moves both."""
    from stable_baselines3.common.logger import configure

    from simulator.expert import ExpertController
    from training.pair_loop import untrained_pair

    s = _settings(1)
    models = init_agents(s.phase1_ppo, students)
    for m in models.values():
        m.set_logger(configure(None, []))
    pair = untrained_pair(s, lidar_preset="tiny")
    try:
        world_seed, kf, kr = episode_plan(s, 0, 0)
        ep = run_episode(pair, models, ExpertController(pair.sim), world_seed, (kf, kr))
    finally:
        pair.close()
    m = models["pi2"]
    p0 = {n: p.detach().clone() for n, p in m.policy.named_parameters()}
    fill_buffer(m, [ep], "pi2")
    st = ppo_update(m, ep.labels["pi2"], epochs=3, bc_weight=0.0, actor_frozen=True, target_kl=None)
    p1 = {n: p.detach().clone() for n, p in m.policy.named_parameters()}
    moved = {n for n in p0 if not torch.equal(p0[n], p1[n])}
    assert moved and all(n.startswith(("value_net", "mlp_extractor.value_net")) for n in moved)
    assert st["epochs"] == 3 and st["approx_kl_rollout"] == pytest.approx(0.0, abs=1e-9)
    assert all(p.requires_grad for p in m.policy.parameters())  # unfrozen afterwards
    fill_buffer(m, [ep], "pi2")
    st = ppo_update(
        m, ep.labels["pi2"], epochs=2, bc_weight=1.0, actor_frozen=False, target_kl=None
    )
    moved = {n for n, p in m.policy.named_parameters() if not torch.equal(p1[n], p.detach())}
    assert "action_net.weight" in moved and np.isfinite(st["bc_mse"])


def test_resume_continues_from_the_checkpoint(tmp_path: Path, students: dict[str, str]) -> None:
    """2 episodes, a lost third one (a row past the checkpoint), then the same command with a
    budget of 3: the lost row is dropped, episode 2 is rerun with the planned layout, and the
    result equals an uninterrupted 3-episode run bit for bit (RNG, Adam state, counters)."""
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    train_phase1_ppo(_settings(3), straight, init_paths=students, untrained=True, progress=False)
    train_phase1_ppo(_settings(2), resumed, init_paths=students, untrained=True, progress=False)
    st = json.loads((resumed / "checkpoints" / "ep000002" / "state.json").read_text())
    assert st["episodes_done"] == 2 and st["updates"] == 2
    with (resumed / "episodes.csv").open("a") as f:
        f.write("1,dagger,0,2,999,1,1,1,1,0,0,0,0,0,lost,ppo,0,2,0,0,0,0\n")
    out = train_phase1_ppo(
        _settings(3), resumed, init_paths=students, untrained=True, progress=False
    )
    assert out["episodes_done"] == 3
    drop = ("wall_s", "update_s")
    a = [{k: v for k, v in r.items() if k not in drop} for r in _rows(straight)]
    b = [{k: v for k, v in r.items() if k not in drop} for r in _rows(resumed)]
    assert int(b[2]["world_seed"]) == episode_plan(_settings(3), 0, 2)[0]
    assert a == b
    for pi in AGENTS:
        pa, pb = _params(straight / "final" / f"{pi}.zip"), _params(resumed / "final" / f"{pi}.zip")
        assert all(torch.equal(pa[n], pb[n]) for n in pa)
    # another run's settings in the same dir: refused before anything runs
    with pytest.raises(RuntimeError, match="other"):
        train_phase1_ppo(
            _settings(4, gamma=0.9), resumed, init_paths=students, untrained=True, progress=False
        )


def test_from_scratch_runs_without_warm_start_or_bc(tmp_path: Path) -> None:
    run = tmp_path / "scratch"
    s = _settings(2, init="scratch", net_arch=[32, 32])
    out = train_phase1_ppo(s, run, untrained=True, progress=False)
    rows = _rows(run)
    assert [r["stage"] for r in rows] == ["ppo", "ppo"]
    assert {float(r["bc_weight"]) for r in rows} == {0.0}
    assert {r["init"] for r in rows} == {"scratch"}
    assert out["actor_updates"] == 2
    p = _params(run / "final" / "pi1.zip")
    assert p["mlp_extractor.policy_net.0.weight"].shape == (32, 259)
    assert float(p["log_std"].exp().mean()) == pytest.approx(0.2, rel=0.2)
    # killed before its first checkpoint: the same command starts the run over
    shutil.rmtree(run / "checkpoints")
    train_phase1_ppo(s, run, untrained=True, progress=False)
    assert [r["reward1"] for r in _rows(run)] == [r["reward1"] for r in rows]
    stray = tmp_path / "stray"
    stray.mkdir()
    (stray / "notes.txt").write_text("not a run")
    with pytest.raises(RuntimeError, match="no phase1-ppo run"):
        train_phase1_ppo(s, stray, untrained=True, progress=False)


def test_observation_and_commands_are_the_edges(students: dict[str, str]) -> None:
    """The training loop's s and command mapping equal the edge's ``infer_batch`` on one slot
    (for the policies' deterministic actions, what the edge serves)."""
    from edge_service.policies import PolicySet, deterministic_action, load_ppo
    from edge_service.strategies import FixedStrategy
    from training.pair_loop import untrained_pair
    from ugvedge.observation import front_command, policy_observations, rear_command

    s = _settings(1)
    pair = untrained_pair(s, lidar_preset="tiny")
    try:
        fr = pair.reset(episode_plan(s, 0, 0)[0], k_initial=(7, 90))
        obs = fr.control_obs(pair.settings)
        pols = PolicySet(load_ppo("pi1", students["pi1"]), load_ppo("pi2", students["pi2"]), None)
        job = pair.edge_slot(fr, pols, FixedStrategy(7, spec="fixed:7"))
    finally:
        pair.close()
    s12, _ = policy_observations(
        fr.x_tilde["front"][None],
        fr.x_tilde["rear"][None],
        np.asarray([fr.goal]),
        np.zeros(1),
        np.zeros(1),
        pair.sim,
        pair.settings.channel,
    )
    np.testing.assert_array_equal(obs, s12[0])
    t = torch.as_tensor(obs[None])
    a1 = deterministic_action(pols.pi1, t)[0]
    a2 = deterministic_action(pols.pi2, t)[0]
    assert front_command(a1, pair.sim, fr.slot) == pytest.approx(job.commands["front"])
    assert rear_command(a2, pair.sim, fr.slot) == pytest.approx(job.commands["rear"])


@pytest.mark.slow  # ~18 s: two training calls and eight validation episodes
def test_cli_train_validate_and_figures(tmp_path: Path, students: dict[str, str]) -> None:
    """`ugvedge train phase1-ppo` twice (the second resumes and extends), validation of the
    baseline against the run, --promote refused for an --untrained run, Fig. 4a/4b drawn."""
    from training.plots import make_figures
    from ugvedge_cli.main import app

    sets: list[str] = []
    for k, v in {
        "sim.max_slots": 30,
        "encoder.max_points": 512,
        "encoder.global_mlp": "[32,64]",
        "encoder.head_hidden": "[64]",
        "encoder.sa_layers": json.dumps(TINY_OVERRIDES["encoder"]["sa_layers"]),
        "paths.models_dir": tmp_path / "models",
    }.items():
        sets += ["--set", f"{k}={v}"]
    run = tmp_path / "run"
    train = [
        *sets,
        "train",
        "phase1-ppo",
        "--untrained",
        "--lidar-preset",
        "tiny",
        "--pi1",
        students["pi1"],
        "--pi2",
        students["pi2"],
        "--critic-warmup-rollouts",
        "1",
        "--critic-warmup-epochs",
        "2",
        "--n-epochs",
        "2",
        "--bc-anneal-updates",
        "1",
        "--run-dir",
        str(run),
    ]
    cli = CliRunner()
    res = cli.invoke(app, [*train, "--episodes", "1"])
    assert res.exit_code == 0, res.output
    res = cli.invoke(app, [*train, "--episodes", "2", "--json", str(tmp_path / "s.json")])
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["episodes_done"] == 2 and summary["config"]["critic_warmup_rollouts"] == 1
    assert [r["stage"] for r in _rows(run)] == ["critic", "ppo"]
    assert not (tmp_path / "models").exists()  # training never writes models/

    val = [
        *sets,
        "train",
        "phase1-ppo-validate",
        "--untrained",
        "--lidar-preset",
        "tiny",
        "--run-dir",
        str(run),
        "--baseline-pi1",
        students["pi1"],
        "--baseline-pi2",
        students["pi2"],
        "--val-episodes",
        "2",
        "--val-strategies",
        "fixed:4,fixed:64",
        "--val-workers",
        "1",
    ]
    res = cli.invoke(app, [*val, "--json", str(tmp_path / "v.json")])
    assert res.exit_code == 0, res.output
    v = json.loads((tmp_path / "v.json").read_text())
    assert v["strategies"] == ["fixed:4", "fixed:64"] and v["baseline"] == "baseline"
    cand = v["candidates"]["run"]
    assert cand["pooled"]["episodes"] == 4 and set(cand["strategies"]) == {"fixed:4", "fixed:64"}
    assert 0.0 <= cand["vs_baseline"]["pooled"]["mcnemar_p"] <= 1.0
    assert json.loads((run / "validation.json").read_text()) == v
    res = cli.invoke(app, [*val, "--promote"])
    assert res.exit_code == 2 and "never registered" in res.output
    assert not (tmp_path / "models").exists()
    # the saved validation is reused only for the same files and validation settings
    res = cli.invoke(app, [*val, "--reuse-validation", "--json", str(tmp_path / "r.json")])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "r.json").read_text()) == v
    res = cli.invoke(app, [*val[:-6], "--val-episodes", "3", "--reuse-validation"])
    assert res.exit_code == 2 and "validate again" in res.output
    final_pi1 = run / "final" / "pi1.zip"
    final_pi1.write_bytes(final_pi1.read_bytes() + b"\0")  # another file at the same path
    res = cli.invoke(app, [*val, "--reuse-validation"])
    assert res.exit_code == 2 and "validate again" in res.output

    written = make_figures([run], [], [], tmp_path / "docs")
    assert {"fig4a_reward_pi1.png", "fig4b_reward_pi2.png"} <= set(written)
