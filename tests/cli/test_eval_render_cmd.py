"""`ugvedge eval` and `ugvedge render` end to end (small), plus their input errors."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from ugvedge_cli.main import app


def test_eval_writes_the_summary_json(tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    r = CliRunner().invoke(
        app,
        [
            "eval",
            "--controller",
            "expert",
            "--episodes",
            "2",
            "--seeds",
            "eval",
            "--json",
            str(out),
        ],
    )
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    for key in ("episodes", "success_rate", "ci95", "reasons", "mean_slots", "per_episode"):
        assert key in data
    assert data["episodes"] == 2 and data["seeds"] == [200_000, 200_001]
    assert sum(data["reasons"].values()) == 2
    lo, hi = data["ci95"]
    assert 0.0 <= lo <= data["success_rate"] <= hi <= 1.0


def test_eval_and_render_refuse_bad_input(tmp_path: Path) -> None:
    runner = CliRunner()
    for args, needle in [
        (["eval", "--seeds", "nope", "--episodes", "1"], "--seeds"),
        (["eval", "--controller", "nope", "--episodes", "1"], "unknown --controller"),
        (["eval", "--seeds", "validation", "--episodes", "5000"], "exceeds"),
        (["render", "--seed", "1", "--out", str(tmp_path / "x.jpg")], ".png"),
    ]:
        r = runner.invoke(app, args)
        assert r.exit_code == 2, (args, r.output)
        assert needle in r.output


def test_render_writes_png_and_gif(tmp_path: Path) -> None:
    png, gif = tmp_path / "ep.png", tmp_path / "ep.gif"
    r = CliRunner().invoke(
        app,
        [
            "render",
            "--seed",
            "200005",
            "--out",
            str(png),
            "--gif",
            str(gif),
            "--px-per-m",
            "10",
            "--gif-every",
            "20",
            "--json",
            str(tmp_path / "ep.json"),
        ],
    )
    assert r.exit_code == 0, r.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert gif.read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    summary = json.loads((tmp_path / "ep.json").read_text())
    assert summary["seed"] == 200_005 and summary["reason"] == "success"
