"""The frontier: aggregation and tests on hand-made per-episode records (a unit test of the
statistics, not a result), resume, the plan's order, the CLI's errors; one tiny real run."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from training.frontier import (
    FrontierError,
    FrontierPlan,
    RecordStore,
    assemble_frontier,
    canonical_strategies,
    default_strategies,
    frontier_table,
    nearest_fixed,
    pending_tasks,
    plan_tasks,
    table_note,
    update_doc,
)
from ugvedge.config import Settings
from ugvedge.stats import mcnemar_exact_p, wilson_interval
from ugvedge_cli.main import app

SEEDS = list(range(200_000, 200_020))


def rec(
    strategy: str,
    seed: int,
    success: bool,
    t_up_ms: float,
    r3: float,
    *,
    k: float = 8.0,
    slots: int = 100,
    bits: float = 1000.0,
) -> dict[str, Any]:
    """One per-episode record as the frontier writes it (EpisodeStats.summary() + strategy)."""
    return {
        "strategy": strategy,
        "seed": seed,
        "success": success,
        "reason": "success" if success else "box_dropped",
        "slots": slots,
        "mean_k_front": k,
        "mean_k_rear": k,
        "mean_t_up_ms": t_up_ms,
        "max_t_up_ms": 3 * t_up_ms,
        "bits_per_slot": bits,
        "paper_bits_per_slot": 64 * k,
        "final_box_to_zone_m": 0.1,
        "wall_s": 1.0,
        "r3_per_step": r3,
    }


def _store(records: list[dict[str, Any]]) -> dict[str, dict[int, dict[str, Any]]]:
    out: dict[str, dict[int, dict[str, Any]]] = {}
    for r in records:
        out.setdefault(r["strategy"], {})[r["seed"]] = r
    return out


def synthetic() -> dict[str, dict[int, dict[str, Any]]]:
    """Four fixed k and drl on 20 seeds. drl vs fixed:8: drl alone succeeds on seeds 0-3,
    fixed:8 alone on seeds 4-5 (b = 4, c = 2); drl's r3 is 0.01 higher on every seed."""
    recs = []
    for i, seed in enumerate(SEEDS):
        base_r3 = -0.3 + 0.002 * (i % 7)
        recs.append(rec("fixed:2", seed, i % 5 != 0, 5.0, base_r3 - 0.02, k=2, bits=600))
        recs.append(rec("fixed:8", seed, i >= 4 and i not in (6, 7), 10.0, base_r3, bits=1000))
        recs.append(rec("fixed:32", seed, i != 19, 20.0, base_r3 + 0.005, k=32, bits=2600))
        recs.append(rec("fixed:64", seed, i not in (18, 19), 30.0, base_r3, k=64, bits=4600))
        drl_ok = i not in (4, 5, 6, 7)
        recs.append(rec("drl", seed, drl_ok, 9.0, base_r3 + 0.01, k=7.0, bits=950))
    return _store(recs)


def test_assembly_statistics_and_keys() -> None:
    names = ["fixed:2", "fixed:8", "fixed:32", "fixed:64", "drl"]
    out = assemble_frontier(synthetic(), names, n_boot=2000, meta={"channel_mode": "markov"})
    rows = {r["name"]: r for r in out["strategies"]}
    assert [r["name"] for r in out["strategies"]] == names
    required = {
        "name",
        "episodes",
        "success_rate",
        "ci95",
        "mean_k_front",
        "mean_k_rear",
        "bits_per_slot",
        "mean_max_t_up_ms",
        "r3_per_step",
        "r3_ci95",
    }
    assert all(required <= set(r) for r in out["strategies"])
    drl = rows["drl"]
    assert drl["episodes"] == 20 and drl["success_rate"] == 16 / 20
    assert drl["ci95"] == [round(x, 4) for x in wilson_interval(16, 20)]
    assert drl["mean_max_t_up_ms"] == pytest.approx(9.0)
    assert drl["r3_ci95"][0] < drl["r3_per_step"] < drl["r3_ci95"][1]

    p = out["paired"]
    assert p["drl_vs"] == "fixed:8"  # |10 - 9| beats |5 - 9|
    assert p["nearest_fixed"] == ["fixed:8", "fixed:2"]
    assert (p["only_this_succeeded"], p["only_other_succeeded"]) == (4, 2)
    assert p["p_value"] == pytest.approx(mcnemar_exact_p(4, 2)) == pytest.approx(44 / 64)
    assert p["seeds"] == 20 and p["r3_diff_mean"] == pytest.approx(0.01)
    assert p["p_value_r3"] == pytest.approx(1 / 2001)  # a constant shift: no resample reaches it
    assert set(p["vs_all"]) == {"fixed:2", "fixed:32", "fixed:64"} | {"fixed:8"}

    front = {f["name"]: f for f in out["frontier"]}
    assert [f["k"] for f in out["frontier"]] == [2, 8, 32, 64]
    # fixed:2 (80% at 5 ms) beats fixed:8 (70% at 10 ms); fixed:32 (95%) beats fixed:64 (90%)
    assert front["fixed:8"]["dominated_by"] == ["fixed:2"]
    assert front["fixed:64"]["dominated"] and front["fixed:64"]["dominated_by"] == ["fixed:32"]
    assert not front["fixed:2"]["dominated"] and not front["fixed:32"]["dominated"]
    # fixed:2 reaches drl's 80% at 5 ms <= drl's 9 ms: drl is not above the frontier
    assert rows["fixed:2"]["success_rate"] == 0.8
    assert out["drl_above_frontier"] is False
    assert out["settings"] == {"channel_mode": "markov"}
    json.dumps(out)  # serializable as is


def test_drl_above_frontier_and_missing_drl() -> None:
    data = synthetic()
    for seed in SEEDS[:10]:  # fixed:2 now only 50%: nothing reaches drl's 80% by 9 ms
        data["fixed:2"][seed]["success"] = False
    out = assemble_frontier(data, ["fixed:2", "fixed:8", "fixed:32", "drl"], n_boot=200)
    assert out["drl_above_frontier"] is True and out["above_frontier"] == {"drl": True}
    none = assemble_frontier(data, ["fixed:2", "fixed:8"], n_boot=200)
    assert none["paired"]["drl_vs"] is None and none["drl_above_frontier"] is None


def test_slot_weighted_latency_and_planned_seeds() -> None:
    data = _store(
        [
            rec("fixed:4", 1, True, 10.0, -0.2, slots=100),
            rec("fixed:4", 2, False, 20.0, -0.4, slots=300),
            rec("fixed:4", 3, True, 99.0, -0.9, slots=50),  # recorded, not planned
        ]
    )
    out = assemble_frontier(data, ["fixed:4"], planned={"fixed:4": [1, 2]}, n_boot=200)
    (row,) = out["strategies"]
    assert row["episodes"] == 2
    assert row["mean_max_t_up_ms"] == pytest.approx((100 * 10 + 300 * 20) / 400)
    assert row["r3_per_step"] == pytest.approx(-0.3)  # mean of the episodes' means


def test_nearest_fixed_ties_and_adaptive_excluded() -> None:
    rows: list[dict[str, Any]] = [
        {"name": "fixed:4", "kind": "fixed", "k": 4, "mean_max_t_up_ms": 8.0},
        {"name": "fixed:6", "kind": "fixed", "k": 6, "mean_max_t_up_ms": 12.0},
        {"name": "full", "kind": "adaptive", "k": None, "mean_max_t_up_ms": 10.0},
    ]
    assert nearest_fixed(rows, 10.0) == ["fixed:4"]  # a tie goes to the cheaper k
    assert nearest_fixed(rows, 11.0, n=2) == ["fixed:6", "fixed:4"]


def test_plan_interleaves_by_seed_block() -> None:
    tasks = plan_tasks(["a", "b"], [10, 11, 12, 13, 14], {"a": 5, "b": 2}, block=2)
    assert tasks == [
        ("a", 10), ("a", 11), ("b", 10), ("b", 11),
        ("a", 12), ("a", 13),
        ("a", 14),
    ]  # fmt: skip
    with pytest.raises(FrontierError):
        plan_tasks(["a"], [1, 2], {"a": 3}, block=1)
    plan = FrontierPlan(["a", "b"], [1, 2, 3], {"a": 3, "b": 1}, block=10)
    assert plan.planned == {"a": [1, 2, 3], "b": [1]}


def test_resume_skips_recorded_pairs(tmp_path: Path) -> None:
    store = RecordStore(tmp_path / "run")
    run = {"channel_mode": "markov", "settings_sha256": "x"}
    store.check_run(run, resume=True)
    tasks = plan_tasks(["fixed:8", "drl"], [1, 2, 3], {"fixed:8": 3, "drl": 3}, block=3)
    store.append(rec("fixed:8", 1, True, 5.0, -0.1))
    store.append(rec("drl", 2, True, 5.0, -0.1))
    # a run killed mid-write leaves half a line: it is skipped and its episode runs again
    with store.path_for("drl").open("a") as f:
        f.write('{"strategy": "drl", "seed": 3, "succ')
    assert store.path_for("fixed:8").name == "fixed_8.jsonl"
    done = store.load()
    assert pending_tasks(tasks, done) == [("fixed:8", 2), ("fixed:8", 3), ("drl", 1), ("drl", 3)]
    store.append(rec("drl", 3, False, 5.0, -0.2))  # starts on a line of its own
    assert set(store.load()["drl"]) == {2, 3}
    # the same run resumes; another run's settings over these records are refused
    store.check_run(run, resume=True)
    with pytest.raises(FrontierError, match="settings_sha256"):
        store.check_run({**run, "settings_sha256": "y"}, resume=True)
    store.check_run({**run, "settings_sha256": "y"}, resume=False)  # --no-resume: start over
    store.clear(["fixed:8", "drl"])
    assert store.load() == {}


def test_a_retrained_pi3_reruns_only_the_strategies_that_read_it(tmp_path: Path) -> None:
    store = RecordStore(tmp_path / "run")
    arts = {"pi1": "a", "pi2": "b", "pi3": "old0000000"}
    run = {"settings_sha256": "x", "artifacts_sha256": arts}
    store.check_run(run, resume=True)
    store.append(rec("fixed:8", 1, True, 5.0, -0.1))
    store.append(rec("drl", 1, True, 5.0, -0.1))
    retrained = {**run, "artifacts_sha256": {**arts, "pi3": "new1111111"}}
    assert store.check_run(retrained, resume=True) == ["drl"]
    assert set(store.load()) == {"fixed:8"}  # drl runs again, fixed:8 did not read pi3
    assert (tmp_path / "run" / "drl.jsonl.pi3-old00000").exists()
    # a run that loads no pi3 keeps the recorded one's hash for the drl records
    store.append(rec("drl", 1, True, 5.0, -0.1))
    no_pi3 = {**run, "artifacts_sha256": {"pi1": "a", "pi2": "b"}}
    assert store.check_run(no_pi3, resume=True) == []
    kept = json.loads((tmp_path / "run" / "run.json").read_text())
    assert kept["artifacts_sha256"]["pi3"] == "new1111111"
    assert set(store.load()) == {"fixed:8", "drl"}
    # any other artifact changed is still refused
    with pytest.raises(FrontierError, match="artifacts_sha256"):
        store.check_run({**retrained, "artifacts_sha256": {**arts, "pi1": "z"}}, resume=True)


def test_strategy_names_are_canonical() -> None:
    s = Settings()
    assert canonical_strategies([" FIXED:8", "budget", "drl"], s, budget_ms=(5.0, 20.0)) == [
        "fixed:8",
        "budget:5",
        "budget:20",
        "drl",
    ]
    with pytest.raises(FrontierError, match="twice"):
        canonical_strategies(["fixed:8", "fixed:08"], s)
    names = default_strategies()
    assert names[:12] == [f"fixed:{k}" for k in (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64, 127)]
    assert names[12:] == ["full", "random", "greedy", "drl", "budget:5", "budget:20"]
    assert canonical_strategies(names, s) == names


def test_table_and_doc_sections(tmp_path: Path) -> None:
    out = assemble_frontier(
        synthetic(),
        ["fixed:2", "fixed:8", "fixed:32", "fixed:64", "drl"],
        n_boot=200,
        meta={"channel_mode": "markov", "lidar_preset": "light"},
    )
    table = frontier_table(out)
    lines = table.splitlines()
    assert lines[0].startswith("| strategy | episodes | success |")
    assert lines[2].startswith("| fixed:2 |") and lines[6].startswith("| drl |")
    assert "dominated" in lines[5] and "not above" in lines[6]
    assert "drl vs fixed:8" in table and "McNemar p = 0.688" in table
    doc = tmp_path / "FRONTIER.md"
    update_doc(doc, out, "first\n")
    update_doc(doc, {**out, "settings": {"channel_mode": "levels", "lidar_preset": "light"}}, "L\n")
    update_doc(doc, out, "second\n")  # replaces its own section only
    text = doc.read_text()
    assert "second" in text and "first" not in text and "L\n" in text
    assert text.count("<!-- frontier:markov-light:start -->") == 1
    embree = {
        "settings": {
            "channel_mode": "markov",
            "lidar_preset": "light",
            "overrides": {"sim": {"lidar_backend": "embree"}},
        }
    }
    update_doc(doc, {**out, **embree}, "E\n")  # another caster: a section of its own
    text = doc.read_text()
    assert "<!-- frontier:markov-light-embree:start -->\nE\n" in text and "second" in text
    assert "LiDAR light (embree rays)" in table_note({**out, **embree}, "x.json")


def test_render_from_json_into_readme_and_doc(tmp_path: Path) -> None:
    out = assemble_frontier(
        synthetic(), ["fixed:8", "drl"], n_boot=200, meta={"channel_mode": "markov"}
    )
    src = tmp_path / "frontier.json"
    src.write_text(json.dumps(out))
    readme = tmp_path / "README.md"
    readme.write_text("# x\n\n<!-- results:start -->\nold\n<!-- results:end -->\ntail\n")
    res = CliRunner().invoke(
        app,
        [
            "frontier",
            "--from-json",
            str(src),
            "--readme",
            str(readme),
            "--doc",
            str(tmp_path / "docs" / "FRONTIER.md"),
            "--png",
            str(tmp_path / "docs" / "f.png"),
        ],
    )
    assert res.exit_code == 0, res.output
    text = readme.read_text()
    assert "old" not in text and "| drl |" in text and text.endswith("tail\n")
    page = (tmp_path / "docs" / "FRONTIER.md").read_text()
    assert "| fixed:8 |" in page and "](f.png)" in page
    assert (tmp_path / "docs" / "f.png").stat().st_size > 0


def test_cli_help_and_clear_errors(tmp_path: Path) -> None:
    run = CliRunner()
    res = run.invoke(app, ["frontier", "--help"])
    assert res.exit_code == 0 and "--episodes-for" in res.output and "--resume" in res.output
    bad = run.invoke(app, ["frontier", "--strategies", "fixed:4,bogus", "--out-dir", str(tmp_path)])
    assert bad.exit_code == 2 and "unknown strategy 'bogus'" in bad.output
    bad_k = run.invoke(app, ["frontier", "--strategies", "fixed:500"])
    assert bad_k.exit_code == 2 and "fixed:K needs 1 <= K <= 127" in bad_k.output
    bad_n = run.invoke(app, ["frontier", "--strategies", "drl", "--episodes-for", "fixed:4=9"])
    assert bad_n.exit_code == 2 and "not among the strategies" in bad_n.output
    far = run.invoke(app, ["frontier", "--strategies", "drl", "--seed-start", "5"])
    assert far.exit_code == 2 and "outside the evaluation split" in far.output
    assert not any(tmp_path.iterdir())  # nothing ran, nothing written


@pytest.mark.slow
def test_tiny_real_frontier_run(tmp_path: Path) -> None:
    """Two strategies, two episodes each, through the shipped artifacts; then a resume that
    finds everything recorded."""
    out_dir = tmp_path / "records"
    args = [
        "--set",
        "sim.max_slots=20",
        "frontier",
        "--lidar-preset",
        "tiny",
        "--strategies",
        "fixed:8,drl",
        "--episodes",
        "2",
        "--n-boot",
        "500",
        "--no-progress",
        "--out-dir",
        str(out_dir),
        "--json",
        str(tmp_path / "frontier.json"),
        "--k-gain-png",
        str(tmp_path / "k_gain.png"),
    ]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    out = json.loads((tmp_path / "frontier.json").read_text())
    assert [r["name"] for r in out["strategies"]] == ["fixed:8", "drl"]
    for r in out["strategies"]:
        assert r["episodes"] == 2 and r["mean_max_t_up_ms"] > 0 and r["r3_per_step"] < 0
    assert out["strategies"][0]["mean_k_front"] == 8.0
    assert out["paired"]["drl_vs"] == "fixed:8" and out["paired"]["seeds"] == 2
    assert out["settings"]["lidar_preset"] == "tiny"
    assert out["settings"]["artifacts"]["pi3"]["sha256"]
    assert (out_dir / "frontier.png").stat().st_size > 0
    lines = (out_dir / "drl.jsonl").read_text().splitlines()
    assert len(lines) == 2
    # adaptive strategies carry k against the gain seen (19 pairs per 20-slot episode); a
    # fixed k does not need it
    assert sum(sum(json.loads(x)["k_by_gain"]["front"]["n"]) for x in lines) == 2 * 19
    assert "k_by_gain" not in json.loads((out_dir / "fixed_8.jsonl").read_text().splitlines()[0])
    assert "k_by_gain" not in out["strategies"][0] and out["strategies"][1]["k_by_gain"]
    assert (tmp_path / "k_gain.png").stat().st_size > 0
    again = CliRunner().invoke(app, args)  # resumed: both pairs recorded, nothing runs again
    assert again.exit_code == 0, again.output
    assert (out_dir / "drl.jsonl").read_text().splitlines() == lines
    assert json.loads((tmp_path / "frontier.json").read_text())["strategies"] == out["strategies"]


def test_plot_draws_the_budget_family_and_a_floored_budget_apart(tmp_path: Path) -> None:
    """budget:MS rules form one curve ordered by MS; budget:MS:KMIN is a point of its own."""
    from training.frontier import _marker, plot_frontier

    store = synthetic()
    for name, t_up in (("budget:5", 4.0), ("budget:20", 12.0), ("budget:5:8", 8.0)):
        store[name] = {
            s: {**r, "strategy": name, "mean_t_up_ms": t_up} for s, r in store["drl"].items()
        }
    names = ["fixed:8", "fixed:32", "drl", "budget:5", "budget:20", "budget:5:8"]
    out = assemble_frontier(store, names, n_boot=200)
    assert plot_frontier(out, tmp_path / "f.png").stat().st_size > 0
    assert _marker("budget:5:8") != _marker("budget:5") == _marker("budget:20")
