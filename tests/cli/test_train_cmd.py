"""`ugvedge train encoder` / `train codec` end to end on a tiny setup, and their clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ugvedge.artifacts import ArtifactStore
from ugvedge_cli.main import app

TINY = {
    "sim.max_slots": 12,
    "pretrain.lidar_preset": "tiny",
    "pretrain.batch_size": 4,
    "pretrain.torch_threads": 1,
    "pretrain.head_hidden": 16,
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


def _sets(models: Path, docs: Path) -> list[str]:
    out = []
    for k, v in {**TINY, "paths.models_dir": models, "paths.docs_dir": docs}.items():
        out += ["--set", f"{k}={v}"]
    return out


@pytest.mark.slow
def test_train_encoder_then_codec(tmp_path: Path) -> None:
    sets = _sets(tmp_path / "models", tmp_path / "docs")
    enc_args = [
        "train",
        "encoder",
        "--episodes",
        "1",
        "--val-episodes",
        "1",
        "--epochs",
        "1",
        "--max-steps",
        "1",
        "--no-compile",
        "--run-dir",
        str(tmp_path / "run"),
    ]
    res = CliRunner().invoke(app, [*sets, *enc_args, "--json", str(tmp_path / "enc.json")])
    assert res.exit_code == 0, res.output
    assert "front:" in res.output and "rear:" in res.output
    summary = json.loads((tmp_path / "enc.json").read_text())
    assert summary["dataset"]["train"]["episodes"] == 1
    # resuming a finished run is a no-op that re-exports the same encoders
    res = CliRunner().invoke(app, [*sets, *enc_args, "--resume"])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(
        app,
        [
            *sets,
            "train",
            "codec",
            "--episodes",
            "1",
            "--trace-episodes",
            "1",
            "--run-dir",
            str(tmp_path / "codec"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "| codec_lsa_front |" in res.output
    store = ArtifactStore(tmp_path / "models")
    assert store.verify_all() == {}
    assert {
        "encoder_front",
        "encoder_rear",
        "codec_lsa_front",
        "codec_prefix_rear",
        "latent_traces",
    } <= set(store.names())
    meta = store.meta("encoder_front")
    assert meta["command"].startswith("ugvedge ") and meta["seed"] == 0


def test_train_codec_without_encoders_fails_clearly(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["--set", f"paths.models_dir={tmp_path}", "train", "codec"])
    assert res.exit_code == 2 and "ugvedge train encoder" in res.output


def test_train_encoder_rejects_unknown_preset(tmp_path: Path) -> None:
    res = CliRunner().invoke(
        app, ["--set", f"paths.models_dir={tmp_path}", "train", "encoder", "--preset", "huge"]
    )
    assert res.exit_code == 2 and "unknown LiDAR preset" in res.output
