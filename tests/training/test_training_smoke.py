"""Tiny-budget phase 1 / phase 2 runs through the CLI: loadable models, logs, resume; eval JSON."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from edge_service.policies import load_ppo
from training.evaluate import EvalSpec, evaluate
from ugvedge.config import Settings
from ugvedge_cli.main import app

TINY_SETS = {
    "sim.max_slots": 10,
    "encoder.max_points": 512,
    "encoder.global_mlp": "[32,64]",
    "encoder.head_hidden": "[64]",
    "encoder.sa_layers": json.dumps(
        [
            {"npoint": 32, "radius_m": 1.0, "nsample": 8, "mlp": [16, 16]},
            {"npoint": 8, "radius_m": 3.0, "nsample": 8, "mlp": [16, 32]},
        ]
    ),
}


def _sets(tmp: Path) -> list[str]:
    out: list[str] = []
    for k, v in {**TINY_SETS, "paths.models_dir": tmp / "models"}.items():
        out += ["--set", f"{k}={v}"]
    return out


def _rows(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_phase1_then_phase2_smoke_with_resume(tmp_path: Path) -> None:
    run = CliRunner()
    p1 = tmp_path / "p1"
    base1 = [
        *_sets(tmp_path),
        "train",
        "phase1",
        "--untrained",
        "--no-register",
        "--lidar-preset",
        "tiny",
        "--episodes",
        "1",
        "--episodes-round0",
        "2",
        "--epochs",
        "2",
        "--val-episodes",
        "1",
        "--workers",
        "1",
        "--run-dir",
        str(p1),
    ]
    res = run.invoke(app, [*base1, "--rounds", "1"])
    assert res.exit_code == 0, res.output
    res = run.invoke(app, [*base1, "--rounds", "1"])  # not empty, no --resume: clear error
    assert res.exit_code == 2 and "--resume" in res.output
    res = run.invoke(app, [*base1, "--rounds", "2", "--resume", "--json", str(tmp_path / "a.json")])
    assert res.exit_code == 0, res.output
    s1 = json.loads((tmp_path / "a.json").read_text())
    assert s1["rounds_done"] == 2 and len(s1["val"]) == 2
    rows = _rows(p1 / "episodes.csv")
    assert len(rows) == 3 and {r["round"] for r in rows} == {"0", "1"}
    for pi in ("pi1", "pi2"):
        load_ppo(pi, p1 / "best" / f"{pi}.zip")
    assert any((p1 / "tb").iterdir())
    res = run.invoke(app, [*base1, "--rounds", "2", "--resume", "--register"])
    assert res.exit_code == 2 and "never registered" in res.output

    p2 = tmp_path / "p2"
    base2 = [
        *_sets(tmp_path),
        "train",
        "phase2",
        "--untrained",
        "--no-register",
        "--lidar-preset",
        "tiny",
        "--envs",
        "1",
        "--n-steps",
        "16",
        "--eval-every",
        "32",
        "--eval-episodes",
        "1",
        "--pi1",
        str(p1 / "best" / "pi1.zip"),
        "--pi2",
        str(p1 / "best" / "pi2.zip"),
        "--run-dir",
        str(p2),
    ]
    res = run.invoke(app, [*base2, "--steps", "32"])
    assert res.exit_code == 0, res.output
    res = run.invoke(app, [*base2, "--steps", "64", "--resume", "--json", str(tmp_path / "b.json")])
    assert res.exit_code == 0, res.output
    s2 = json.loads((tmp_path / "b.json").read_text())
    assert s2["timesteps"] == 64 and s2["val"]
    load_ppo("pi3", p2 / "best.zip")
    # resuming a finished run (how a run started with --no-register gets registered later)
    # trains nothing and does not validate the same step count twice
    res = run.invoke(app, [*base2, "--steps", "64", "--resume", "--json", str(tmp_path / "c.json")])
    assert res.exit_code == 0, res.output
    s3 = json.loads((tmp_path / "c.json").read_text())
    assert s3["timesteps"] == 64 and s3["val"] == s2["val"]
    rows = _rows(p2 / "episodes.csv")
    assert rows and all(1 <= float(r["mean_k_front"]) <= 127 for r in rows)
    # a fine-tune starts from another pi3's weights; a missing start is a clear error
    ft = [*base2[:-1], str(tmp_path / "p3"), "--steps", "16", "--eval-every", "0"]
    res = run.invoke(app, [*ft, "--init-from", str(tmp_path / "none.zip")])
    assert res.exit_code == 2 and "no such file" in res.output
    res = run.invoke(app, [*ft, "--init-from", str(p2 / "best.zip")])
    assert res.exit_code == 0, res.output
    load_ppo("pi3", tmp_path / "p3" / "best.zip")


def test_phase2_needs_control_policies(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, [*_sets(tmp_path), "train", "phase2", "--untrained"])
    assert res.exit_code == 2 and "pi1" in res.output


def test_eval_json_schema(tiny_settings: Settings) -> None:
    spec = EvalSpec(
        tiny_settings.model_dump_json(), "greedy", "expert", "tiny", None, None, untrained=True
    )
    out = evaluate(spec, [200_000, 200_001], progress=False)
    for key in (
        "episodes",
        "success_rate",
        "ci95",
        "mean_k_front",
        "mean_k_rear",
        "mean_t_up_ms",
        "bits_per_slot",
        "compression_ratio",
        "reasons",
    ):
        assert key in out, key
    assert out["episodes"] == 2 and len(out["per_episode"]) == 2
    assert out["mean_k_front"] in {1.0, 127.0} or 1 < out["mean_k_front"] < 127
    json.dumps(out)


def test_eval_cli_bad_strategy(tmp_path: Path) -> None:
    res = CliRunner().invoke(
        app,
        [*_sets(tmp_path), "eval", "--strategy", "fixed:500", "--controller", "expert", "-n", "1"],
    )
    assert res.exit_code == 2 and "fixed:K" in res.output


@pytest.mark.slow
def test_recorded_scans_relabel_to_the_same_observations(
    tiny_settings: Settings, tmp_path: Path
) -> None:
    """Round 0 recorded as raw scans (before an encoder exists) and turned into observations
    later through InProcessPair.edge_view equals rolling it out with the encoder directly."""
    import numpy as np

    from training.phase1 import Phase1Config, collect_expert_scans, train_phase1

    cfg = Phase1Config(
        rounds=1,
        episodes_round0=1,
        epochs=1,
        val_episodes=1,
        lidar_preset="tiny",
        workers=1,
        untrained=True,
    )
    collect_expert_scans(tiny_settings, tmp_path / "a", cfg, progress=False)
    train_phase1(tiny_settings, tmp_path / "a", cfg, resume=True, progress=False)
    train_phase1(tiny_settings, tmp_path / "b", cfg, progress=False)
    a = np.load(tmp_path / "a" / "data" / "round0_ep0.npz")
    b = np.load(tmp_path / "b" / "data" / "round0_ep0.npz")
    assert len(a["obs"]) > 3
    for key in ("obs", "a1", "a2"):
        np.testing.assert_array_equal(a[key], b[key])


def test_record_in_manifest(tmp_path: Path, tiny_settings: Settings) -> None:
    from edge_service.policies import register_untrained_policies
    from ugvedge.artifacts import ArtifactStore
    from ugvedge_cli.eval_pipeline import record_in_manifest

    store = ArtifactStore(tmp_path / "models")
    register_untrained_policies(store, net_arch=[8])
    sha = store.entry("pi3")["sha256"]
    s = tiny_settings.model_copy(
        update={"paths": tiny_settings.paths.model_copy(update={"models_dir": tmp_path / "models"})}
    )
    out = {
        "controller": "policies",
        "strategy": "drl",
        "lidar_preset": "light",
        "split": "evaluation",
        "success_rate": 0.5,
        "per_episode": [{}],
    }
    assert record_in_manifest(s, out) == ["pi1", "pi2", "pi3"]
    ev = store.meta("pi3")["eval"]["policies/drl/light/evaluation"]
    assert ev["success_rate"] == 0.5 and "per_episode" not in ev
    assert store.entry("pi3")["sha256"] == sha


def test_register_refuses_wrong_spaces_and_registers(tmp_path: Path, tiny_settings: Settings):
    from edge_service.policies import PolicyError, make_untrained_policy
    from ugvedge.artifacts import ArtifactStore
    from ugvedge_cli.train_policy_cmd import _register

    s = tiny_settings.model_copy(
        update={"paths": tiny_settings.paths.model_copy(update={"models_dir": tmp_path / "m"})}
    )
    src = make_untrained_policy("pi2", tmp_path / "x.zip", net_arch=[8])
    with pytest.raises(PolicyError):
        _register(s, "pi1", src, {})  # pi2's spaces are not pi1's
    dst = _register(s, "pi2", src, {"seed": 3})
    assert Path(dst) == tmp_path / "m" / "pi2.zip"
    assert ArtifactStore(tmp_path / "m").meta("pi2")["seed"] == 3


def test_resume_drops_the_rows_logged_after_the_last_checkpoint(tmp_path: Path) -> None:
    from training.phase2 import EPISODE_FIELDS, keep_episode_rows

    p = tmp_path / "episodes.csv"
    with p.open("w", newline="") as f:
        w = csv.DictWriter(f, EPISODE_FIELDS)
        w.writeheader()
        w.writerows({"phase": 2, "episode": i, "timestep": 10 * i} for i in range(1, 6))
    keep_episode_rows(p, 3)  # the checkpoint counted 3 episodes
    assert [r["episode"] for r in _rows(p)] == ["1", "2", "3"]
    keep_episode_rows(p, 7)  # fewer rows than counted: nothing to drop
    assert len(_rows(p)) == 3
