"""`ugvedge channel calibrate` and `ugvedge channel plot` (small), plus their input errors."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from ugvedge_cli.main import app


def test_calibrate_prints_the_reference_distance_and_percentiles(tmp_path: Path) -> None:
    out = tmp_path / "cal.json"
    r = CliRunner().invoke(app, ["channel", "calibrate", "--layouts", "3", "--json", str(out)])
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    assert data["layouts"] == 6 and data["configured_reference_distance_m"] == 7.6
    assert data["reference_distance_for_target_m"] > 0
    p = data["gain"]["percentiles_db"]
    assert p["p5"] <= p["p50"] <= p["p95"]


def test_plot_writes_a_png(tmp_path: Path) -> None:
    out = tmp_path / "modes.png"
    r = CliRunner().invoke(app, ["channel", "plot", "--out", str(out), "--seed", "200001"])
    assert r.exit_code == 0, r.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = CliRunner().invoke(app, ["channel", "plot", "--out", str(tmp_path / "x.jpg")])
    assert bad.exit_code != 0 and ".png" in bad.output
