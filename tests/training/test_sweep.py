"""Table I sweep at a tiny budget through the CLI: one pi3 per setting with the phase-2
settings, paired evaluation with the frontier's figures and intervals, resume by setting."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from ugvedge_cli.main import app


def _args(tmp: Path, *extra: str) -> list[str]:
    sets = {
        "sim.max_slots": 10,
        "phase2.envs": 1,
        "phase2.n_steps": 8,
        "phase2.eval_every": 0,
        "phase2.gamma": 0.95,
        "paths.docs_dir": tmp / "docs",
    }
    out: list[str] = []
    for k, v in sets.items():
        out += ["--set", f"{k}={v}"]
    return [
        *out,
        "sweep",
        "--steps",
        "16",
        "-n",
        "2",
        "--lidar-preset",
        "tiny",
        "--workers",
        "1",
        "--weights",
        "0.9:0.1,0.5:0.5",
        "--runs-dir",
        str(tmp / "sweep"),
        *extra,
    ]


def test_tiny_sweep_table_with_intervals_and_resume(tmp_path: Path) -> None:
    (tmp_path / "README.md").write_text("# x\n\nhand-written\n")
    res = CliRunner().invoke(
        app,
        _args(
            tmp_path, "--json", str(tmp_path / "rows.json"), "--readme", str(tmp_path / "README.md")
        ),
    )
    assert res.exit_code == 0, res.output
    result = json.loads((tmp_path / "rows.json").read_text())
    rows = result["rows"]
    trend = result["trend_vs_w7"]
    assert trend["seeds"] == 2 and {"success", "mean_k_front", "mean_t_up_ms"} <= set(
        trend["metrics"]
    )
    for m in trend["metrics"].values():
        assert m["ci95"][0] <= m["slope"] <= m["ci95"][1] and 0 < m["p_value"] <= 1
    assert [(r["w6"], r["w7"]) for r in rows] == [(0.9, 0.1), (0.5, 0.5)]
    for r in rows:
        assert r["episodes"] == 2 and r["train_steps"] == 16
        assert r["ci95"][0] <= r["success_rate"] <= r["ci95"][1]
        assert r["r3_ci95"][0] <= r["r3_per_step"] <= r["r3_ci95"][1]
        assert r["k_front_ci95"][0] <= r["k_front_ci95"][1]
        assert r["mean_max_t_up_ms"] > 0
        assert len(r["pi3_sha256"]) == 64  # which pi3 each column measured
    # paired: every setting on the same evaluation seeds
    assert rows[0]["seeds"] == rows[1]["seeds"]
    # each setting trained with the phase-2 settings (gamma from --set), w6/w7 its own
    state = json.loads((tmp_path / "sweep" / "w6_0.5_w7_0.5" / "summary.json").read_text())
    assert state["timesteps"] == 16
    md = (tmp_path / "docs" / "table1.md").read_text()
    assert "gamma 0.95" in md and "success % (95% CI)" in md and "Trend against w7" in md
    assert (tmp_path / "docs" / "table1.png").stat().st_size > 0
    page = (tmp_path / "README.md").read_text()  # --readme: the table in its marked block
    assert page.startswith("# x\n") and "<!-- table1:start -->" in page and "| w6 |" in page
    assert "](docs/table1.png)" in page
    # resumed: both settings are finished, nothing trains or evaluates again
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "sweep").rglob("*.json")}
    again = CliRunner().invoke(app, _args(tmp_path, "--resume"))
    assert again.exit_code == 0, again.output
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "sweep").rglob("*.json")} == before


def test_bad_weights_are_a_clear_error(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["sweep", "--weights", "0.8-0.2"])
    assert res.exit_code == 2 and "w6:w7" in res.output
