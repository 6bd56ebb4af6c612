"""Tiny settings for training tests: tiny LiDAR preset, short episodes, a small PointNet++."""

from __future__ import annotations

import pytest

from ugvedge.config import Settings, load_settings

TINY_OVERRIDES = {
    "sim": {"max_slots": 14},
    "pretrain": {
        "lidar_preset": "tiny",
        "record_every": 3,
        "batch_size": 4,
        "compile": False,
        "torch_threads": 1,
        "checkpoint_every_steps": 1,
        "head_hidden": 16,
        "codec_episodes": 1,
        "codec_trace_episodes": 1,
    },
    "encoder": {
        "sa_layers": [
            {"npoint": 32, "radius_m": 1.0, "nsample": 8, "mlp": [16, 16]},
            {"npoint": 8, "radius_m": 3.0, "nsample": 8, "mlp": [16, 32]},
        ],
        "global_mlp": [32, 64],
        "head_hidden": [64],
        "max_points": 512,
    },
}


@pytest.fixture(scope="session")
def tiny_settings() -> Settings:
    return load_settings(overrides=TINY_OVERRIDES)
