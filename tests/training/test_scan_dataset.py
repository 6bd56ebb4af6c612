"""Scan dataset: a tiny noisy rollout, its shard round trip, seeding and the seed split."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from training.scan_dataset import (
    ShardError,
    collect,
    episode_seeds,
    load_role_split,
    read_shard,
    run_episode,
    shard_path,
    write_shard,
)
from training.scan_targets import target_names
from ugvedge.config import ROLES, Settings


@pytest.fixture(scope="module")
def tiny_record(tiny_settings: Settings):  # type: ignore[no-untyped-def]
    return run_episode(tiny_settings, episode_seeds(tiny_settings, "train", 1)[0], "train")


def test_rollout_records_preprocessed_clouds_and_targets(tiny_record, tiny_settings) -> None:  # type: ignore[no-untyped-def]
    rec = tiny_record
    every = tiny_settings.pretrain.record_every
    assert rec.samples >= 3 and rec.length <= tiny_settings.sim.max_slots
    assert np.all(np.diff(rec.slots) % every == 0)
    assert rec.names == target_names(tiny_settings.pretrain.sectors)
    for role in ROLES:
        assert len(rec.clouds[role]) == rec.samples
        assert rec.targets[role].shape == (rec.samples, len(rec.names))
        assert np.isfinite(rec.targets[role]).all()
        for c in rec.clouds[role]:
            # the encoder's preprocessing output: capped, cropped, float32
            assert c.dtype == np.float32 and 0 < len(c) <= tiny_settings.encoder.max_points
            r = np.linalg.norm(c, axis=1)
            assert r.min() >= tiny_settings.encoder.range_min_m - 0.2
    # the rear sees the front ahead of it, the front sees the rear behind
    i = rec.names.index("partner_x")
    assert (rec.targets["rear"][:, i] > 1.0).all() and (rec.targets["front"][:, i] < -1.0).all()
    assert rec.goal.shape == (rec.samples, 3)


def test_shard_round_trip(tiny_record, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    path = write_shard(tiny_record, shard_path(tmp_path, "train", tiny_record.seed))
    back = read_shard(path)
    assert back.seed == tiny_record.seed and back.names == tiny_record.names
    assert back.outcome == tiny_record.outcome and back.length == tiny_record.length
    np.testing.assert_array_equal(back.slots, tiny_record.slots)
    np.testing.assert_array_equal(back.goal, tiny_record.goal)
    for role in ROLES:
        np.testing.assert_array_equal(back.targets[role], tiny_record.targets[role])
        for a, b in zip(back.clouds[role], tiny_record.clouds[role], strict=True):
            np.testing.assert_array_equal(a, b)
    split = load_role_split([path, path], "front")
    assert len(split) == 2 * tiny_record.samples and (split.seeds == tiny_record.seed).all()
    bad = tmp_path / "bad.npz"
    np.savez(bad, x=np.zeros(3))
    with pytest.raises(ShardError, match="not a"):
        read_shard(bad)


def test_rollouts_are_seeded_and_collect_resumes(
    tiny_settings: Settings, tiny_record, tmp_path: Path
) -> None:  # type: ignore[no-untyped-def]
    again = run_episode(tiny_settings, tiny_record.seed, "train")
    assert again.noise_scale == tiny_record.noise_scale
    np.testing.assert_array_equal(again.targets["rear"], tiny_record.targets["rear"])
    seen: list[object] = []
    paths = collect(tiny_settings, tmp_path, "validation", 1, progress=seen.append)
    assert seen[0] is not None  # rolled out
    mtime = paths[0].stat().st_mtime_ns
    collect(tiny_settings, tmp_path, "validation", 1, progress=seen.append)
    assert seen[1] is None and paths[0].stat().st_mtime_ns == mtime  # kept, not recollected


def test_split_by_seed_ranges(tiny_settings: Settings) -> None:
    train = set(episode_seeds(tiny_settings, "train", 50))
    val = set(episode_seeds(tiny_settings, "validation", 50))
    assert not train & val
    lo, hi = tiny_settings.seeds.validation
    assert all(lo <= s < hi for s in val)
    with pytest.raises(ValueError, match="fewer than"):
        episode_seeds(tiny_settings, "validation", hi - lo + 1)
