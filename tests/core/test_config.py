"""Settings: defaults from DESIGN.md, env vars, files and overrides, in that precedence."""

from __future__ import annotations

from pathlib import Path

import pytest

from ugvedge.config import Settings, load_settings, parse_assignments


def test_defaults_match_design() -> None:
    s = Settings()
    assert s.sim.slot_s == 0.1 and s.sim.physics_hz == 240 and s.sim.physics_steps_per_slot == 24
    assert s.sim.max_slots == 600
    assert s.sim.preset().rays == 20_000
    assert (s.channel.bandwidth_hz, s.channel.power_w, s.channel.noise_w) == (200e3, 0.1, 1e-3)
    assert s.channel.alpha == 3.0 and s.channel.mode == "markov"
    assert (s.codec.k_min, s.codec.k_max, s.codec.latent_dim) == (1, 127, 128)
    assert (s.reward.w6, s.reward.w7) == (0.8, 0.2)
    ports = (s.service.edge_port, s.service.proxy_port, s.service.world_port, s.service.admin_port)
    assert ports == (50051, 50052, 50053, 8000)
    assert s.service.host == "127.0.0.1"


def test_env_file_and_override_precedence(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = tmp_path / "u.toml"
    cfg.write_text('[channel]\nmode = "rayleigh"\nalpha = 2.5\n[sim]\nmax_slots = 50\n')
    monkeypatch.setenv("UGVEDGE_SIM__MAX_SLOTS", "70")
    s = load_settings(cfg, parse_assignments(["channel.alpha=3.5"]))
    assert s.channel.mode == "rayleigh"  # file
    assert s.sim.max_slots == 70  # env beats file
    assert s.channel.alpha == 3.5  # override beats file


def test_yaml_file(tmp_path: Path) -> None:
    cfg = tmp_path / "u.yaml"
    cfg.write_text("service:\n  edge_port: 6000\n")
    assert load_settings(cfg).service.edge_port == 6000


def test_bad_inputs_are_clear(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        load_settings(tmp_path / "missing.toml")
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_assignments(["nonsense"])
    with pytest.raises(ValueError):
        load_settings(overrides={"seeds": {"train": [0, 10], "evaluation": [5, 20]}})
    with pytest.raises(ValueError, match="unknown LiDAR preset"):
        Settings().sim.preset("nope")
