"""`ugvedge bench slot`: the slot stage by stage, in-process (shipped artifacts) and distributed
(real child processes, stand-in models), its JSON keys, the chart, and clear refusals."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ugvedge.stats import bucket_quantile
from ugvedge_cli.bench.slot import (
    DistributedRun,
    WorldSlot,
    distributed_rows,
    stage_table,
)
from ugvedge_cli.main import app

TOP_KEYS = {
    "mode",
    "lidar_preset",
    "slots",
    "warmup_slots",
    "seeds",
    "slot_ms_p50",
    "slot_ms_p99",
    "slot_ms_mean",
    "over_slot_fraction",
    "realtime_miss_fraction",
    "stages",
    "share_basis",
    "settings",
    "machine",
}
STAGE_KEYS = {"p50_ms", "p99_ms", "mean_ms", "share", "slots", "what"}
SETTINGS_KEYS = {
    "lidar_preset",
    "rays",
    "lidar_backend",
    "lidar_threads",
    "encoder_torch_threads",
    "slot_s",
    "episode_cap_slots",
    "controller",
    "strategy",
}
MACHINE_KEYS = {"cpu_count", "cpu", "loadavg_start", "loadavg_end", "torch"}
INPROCESS_STAGES = {
    "physics",
    "scan.front",
    "scan.rear",
    "preprocess.front",
    "preprocess.rear",
    "encode.front",
    "encode.rear",
    "codec.front",
    "codec.rear",
    "frame.front",
    "frame.rear",
    "channel",
    "edge_inference",
    "other",
}
DISTRIBUTED_STAGES = {
    "physics",
    "scan.front",
    "grpc.status.front",
    "grpc.scan.front",
    "preprocess.rear",
    "encode.front",
    "encode.rear",
    "codec.front",
    "frame.rear",
    "uplink_hold.front",
    "pair_wait.rear",
    "edge_round_trip.front",
    "grpc.drive.rear",
    "edge.slot",
    "edge.inference",
}


def _check_common(data: dict, slots: int) -> None:
    assert data.keys() >= TOP_KEYS
    assert data["slots"] == slots and data["lidar_preset"] == "tiny"
    assert 0 < data["slot_ms_p50"] <= data["slot_ms_p99"]
    assert data["settings"].keys() >= SETTINGS_KEYS
    assert data["settings"]["rays"] == 1024
    assert data["machine"].keys() >= MACHINE_KEYS
    assert len(data["machine"]["loadavg_start"]) == 3 and data["machine"]["cpu_count"] >= 1
    for name, st in data["stages"].items():
        assert st.keys() >= STAGE_KEYS, name
        assert 0 <= st["p50_ms"] <= st["p99_ms"], name
        assert st["what"], name


@pytest.mark.slow
def test_inprocess_json_has_every_key_and_shares_add_up(tmp_path: Path) -> None:
    out, png = tmp_path / "slot.json", tmp_path / "slot.png"
    args = [
        "bench",
        "slot",
        "--lidar-preset",
        "tiny",
        "--slots",
        "4",
        "--warmup",
        "1",
        "--seeds",
        "2",
        "--json",
        str(out),
        "--png",
        str(png),
    ]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    _check_common(data, 4)
    assert data["mode"] == "inprocess" and data["realtime_miss_fraction"] is None
    assert data["stages"].keys() >= INPROCESS_STAGES
    assert data["settings"]["controller"] == "policies" and data["settings"]["strategy"] == "drl"
    assert data["settings"]["torch_threads"] >= 1
    # in-process stages do not overlap and "other" is the rest: the shares cover the slot
    assert sum(st["share"] for st in data["stages"].values()) == pytest.approx(1.0, abs=0.01)
    # 4 + 1 slots over 2 seeds: each episode capped at ceil(5 / 2) + 1 slots
    assert data["settings"]["episode_cap_slots"] == 4 and len(data["seeds"]) == 2
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # before/after from the two JSONs
    cmp_png = tmp_path / "cmp.png"
    res = CliRunner().invoke(
        app,
        [
            "bench",
            "slot",
            "--compare",
            str(out),
            str(out),
            "--png",
            str(cmp_png),
            "--labels",
            "a,b",
        ],
    )
    assert res.exit_code == 0, res.output
    assert cmp_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_distributed_with_stand_ins(tmp_path: Path) -> None:
    out = tmp_path / "dist.json"
    args = [
        "--set",
        f"paths.runs_dir={tmp_path / 'runs'}",
        "--set",
        f"paths.models_dir={tmp_path / 'no-models'}",
        "bench",
        "slot",
        "--mode",
        "distributed",
        "--allow-stand-ins",
        "--lidar-preset",
        "tiny",
        "--slots",
        "4",
        "--warmup",
        "1",
        "--seeds",
        "1",
        "--timeout",
        "240",
        "--json",
        str(out),
    ]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    _check_common(data, 4)
    assert data["mode"] == "distributed" and data["realtime_miss_fraction"] is None
    assert data["stages"].keys() >= DISTRIBUTED_STAGES
    assert data["stand_ins"] and data["settings"]["realtime"] is False
    assert data["slots_closed_without_both_commands"] == 0
    assert data["proxy"]["frames"] >= 1 and data["proxy"]["hold_ms_mean"] >= 0
    run_dir = Path(data["run_dir"])
    lines = (run_dir / "ugv-front.jsonl").read_text().splitlines()
    first = json.loads(lines[0])
    assert {"episode", "slot", "t_scan", "t_downlink", "t_driven", "t_up_s"} <= first.keys()
    assert {"preprocess.front", "encode.front", "codec.front", "frame.front"} <= first[
        "stages"
    ].keys()


def test_refuses_bad_arguments_clearly(tmp_path: Path) -> None:
    runner = CliRunner()
    cases = [
        (["--mode", "bogus"], "--mode must be one of inprocess, distributed"),
        (["--lidar-preset", "nope"], "unknown LiDAR preset 'nope'"),
        (["--realtime"], "--realtime paces the served world: it needs --mode distributed"),
        (["--mode", "distributed", "--controller", "expert"], "in-process only"),
        (["--controller", "joystick"], "--controller must be one of policies, expert"),
        (["--strategy", "fixed:9999"], "--strategy"),
        (["--compare", str(tmp_path / "a.json"), str(tmp_path / "b.json")], "give --png PATH"),
        (
            [
                "--compare",
                str(tmp_path / "a.json"),
                str(tmp_path / "b.json"),
                "--png",
                str(tmp_path / "x.png"),
            ],
            "cannot read",
        ),
    ]
    for extra, message in cases:
        res = runner.invoke(app, ["bench", "slot", *extra])
        assert res.exit_code == 2, (extra, res.output)
        assert message in res.output, (extra, res.output)
    res = runner.invoke(app, ["bench", "slot", "--slots", "0"])
    assert res.exit_code == 2 and "--slots" in res.output


def test_stage_table_shares_and_percentiles() -> None:
    rows = [{"a": 0.010, "b": 0.030}, {"a": 0.020}, {"a": 0.030, "b": 0.010}]
    table = stage_table(rows, [0.05, 0.05, 0.05], ["b", "a"])
    assert list(table) == ["b", "a"]  # the given order
    assert table["a"]["p50_ms"] == 20.0 and table["a"]["slots"] == 3
    assert table["b"]["slots"] == 2 and table["b"]["mean_ms"] == 20.0
    assert table["a"]["share"] == pytest.approx(0.060 / 0.150, abs=1e-4)  # rounded to 4
    assert table["b"]["share"] == pytest.approx(0.040 / 0.150, abs=1e-4)  # 0 where absent


def test_hist_quantile_interpolates_like_prometheus() -> None:
    buckets = [(0.001, 0.0), (0.002, 50.0), (0.005, 100.0), (float("inf"), 100.0)]
    assert bucket_quantile(buckets, 0.5) == pytest.approx(0.002)
    assert bucket_quantile(buckets, 0.25) == pytest.approx(0.0015)
    assert bucket_quantile(buckets, 0.99) == pytest.approx(0.002 + 0.003 * 0.98)
    assert bucket_quantile([(float("inf"), 0.0)], 0.5) is None


def _ugv(role: str, t0: float, *, framed: float, t_up: float, dl: float, driven: float) -> dict:
    return {
        "role": role,
        "episode": 1,
        "slot": 1,
        "t_scan": t0,
        "t_scanned": t0 + 0.004,
        "t_framed": framed,
        "t_up_s": t_up,
        "t_downlink": dl,
        "t_driven": driven,
        "stages": {f"encode.{role}": 0.02},
    }


def test_distributed_rows_account_for_waits_and_physics() -> None:
    # slot 1 begins at 10.000; both scans cast in 3 ms; the rear's frame reaches the edge 5 ms
    # after the front's; the rear's Drive closes the slot and waits out its 6 ms of physics
    w = WorldSlot(
        1,
        7,
        1,
        begin=10.000,
        scan_s={"front": 0.003, "rear": 0.003},
        commands={"front", "rear"},
        physics=(10.060, 10.066),
    )
    front = _ugv("front", 10.001, framed=10.030, t_up=0.002, dl=10.045, driven=10.047)
    rear = _ugv("rear", 10.002, framed=10.035, t_up=0.002, dl=10.058, driven=10.068)
    run = DistributedRun([w], {(1, 1, "front"): front, (1, 1, "rear"): rear}, {}, {})
    rows, walls, info = distributed_rows(run, slot_s=0.1, realtime=False)
    row = rows[0]
    assert walls == [pytest.approx(0.066)]  # lock-step: begin -> physics done
    assert row["physics"] == pytest.approx(0.006)
    assert row["grpc.scan.front"] == pytest.approx(0.001)  # 4 ms RPC - 3 ms cast
    assert row["pair_wait.front"] == pytest.approx(0.005) and row["pair_wait.rear"] == 0.0
    assert row["edge_round_trip.front"] == pytest.approx(0.015 - 0.002 - 0.005)
    assert row["grpc.drive.front"] == pytest.approx(0.002)
    assert row["grpc.drive.rear"] == pytest.approx(0.010 - 0.006)  # its physics taken out
    assert info["realtime_misses"] is None
    # the same stamps paced at wall clock: the slot's work needed 68 + 6 ms, within 100 ms
    rows, walls, info = distributed_rows(run, slot_s=0.1, realtime=True)
    assert walls == [pytest.approx(0.074)] and info["realtime_misses"] == 0
    # a slot the world closed without the rear's command is a miss
    w.commands = {"front"}
    _, _, info = distributed_rows(run, slot_s=0.1, realtime=True)
    assert info["realtime_misses"] == 1 and info["slots_closed_without_both_commands"] == 1
