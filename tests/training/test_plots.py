"""Phase-1 PPO learning curves: which runs share a band."""

import json
from pathlib import Path

from training.plots import GROUP_KEY, _by_init, phase1_ppo_config, phase1_ppo_group


def _run(tmp: Path, name: str, config: dict, *, finished: bool) -> Path:
    d = tmp / name
    if finished:
        d.mkdir(parents=True)
        (d / "summary.json").write_text(json.dumps({"config": config}))
    else:
        ck = d / "checkpoints" / "ep000010"
        ck.mkdir(parents=True)
        (ck / "state.json").write_text(json.dumps({"config": config}))
        (d / "checkpoints" / "latest.json").write_text(json.dumps({"dir": "ep000010"}))
    return d


def test_runs_of_other_hyperparameters_get_their_own_curve(tmp_path: Path) -> None:
    a = _run(tmp_path, "a", {"learning_rate": 1e-4, "episodes_per_update": 1}, finished=True)
    b = _run(tmp_path, "b", {"learning_rate": 1e-4, "episodes_per_update": 1}, finished=False)
    c = _run(tmp_path, "c", {"learning_rate": 1e-5, "episodes_per_update": 2}, finished=False)
    groups = [phase1_ppo_group("dagger", phase1_ppo_config(d)) for d in (a, b, c)]
    assert groups == ["dagger, lr 0.0001, 1 ep/update"] * 2 + ["dagger, lr 1e-05, 2 ep/update"]
    runs = [[{"init": "dagger", GROUP_KEY: g}] for g in groups]
    by = _by_init(runs)
    assert sorted(len(v) for v in by.values()) == [1, 2]


def test_a_run_without_config_is_named_by_its_init(tmp_path: Path) -> None:
    assert phase1_ppo_config(tmp_path / "missing") == {}
    assert phase1_ppo_group("scratch", {}) == "scratch"
    assert list(_by_init([[{"init": "scratch"}]])) == ["scratch"]
