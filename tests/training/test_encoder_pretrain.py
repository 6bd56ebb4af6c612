"""Pre-training: cached grouping equals the encoder's own forward; a few steps write a loadable
checkpoint; a run killed mid-epoch resumes to exactly the weights of an uninterrupted run."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from training import encoder_pretrain
from training.encoder_pretrain import TargetNormalizer, new_model, pretrain_encoders, train_role
from training.grouping import compute_groups, grouped_forward, stack_groups
from training.scan_dataset import collect, load_role_split
from ugv_client.artifacts_loader import load_encoder
from ugv_client.pointnet import pad_clouds
from ugvedge.artifacts import ArtifactStore
from ugvedge.config import Settings


@pytest.fixture(scope="module")
def tiny_splits(tiny_settings: Settings, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    root = tmp_path_factory.mktemp("data")
    train = collect(tiny_settings, root, "train", 2)
    val = collect(tiny_settings, root, "validation", 1)
    return load_role_split(train, "front"), load_role_split(val, "front")


def test_grouped_forward_equals_the_encoder_forward(tiny_settings: Settings, tiny_splits) -> None:  # type: ignore[no-untyped-def]
    train, _ = tiny_splits
    model = new_model(tiny_settings, "front", seed=3)
    clouds = [torch.from_numpy(c) for c in train.clouds[:5]]
    xyz, valid = pad_clouds(clouds)
    groups = stack_groups(compute_groups(model.cfg, clouds), len(model.cfg.sa_layers))
    for mode in ("eval", "train"):
        getattr(model, mode)()
        with torch.no_grad():
            ref = model(xyz, valid)
            got, _ = grouped_forward(model, xyz, groups)
        torch.testing.assert_close(got, ref, rtol=0, atol=1e-6)


def _kill_after(monkeypatch: pytest.MonkeyPatch, calls: int) -> None:
    """Make the optimizer step raise after ``calls`` steps, like a killed process."""
    real = torch.nn.utils.clip_grad_norm_
    count = {"n": 0}

    def clip(*args, **kwargs):  # type: ignore[no-untyped-def]
        count["n"] += 1
        if count["n"] > calls:
            raise KeyboardInterrupt("killed")
        return real(*args, **kwargs)

    monkeypatch.setattr(encoder_pretrain.nn.utils, "clip_grad_norm_", clip)


@pytest.mark.slow
def test_checkpoint_and_exact_resume(
    tiny_settings: Settings,
    tiny_splits,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,  # type: ignore[no-untyped-def]
) -> None:
    train, val = tiny_splits
    kw = {"epochs": 2, "seed": 0, "show_progress": False}
    full = train_role(tiny_settings, "front", train, val, tmp_path / "a", resume=False, **kw)
    assert full.steps >= 4 and len(full.history) == 2
    ck = torch.load(tmp_path / "a" / "front" / "checkpoint.pt", weights_only=False)
    assert ck["state"]["global_step"] == full.steps
    log = (tmp_path / "a" / "front" / "log.csv").read_text().splitlines()
    assert len(log) == 3 and "r2_partner_x" in log[0] and "rmse_free_00" in log[0]

    with monkeypatch.context() as m:
        _kill_after(m, 3)
        with pytest.raises(KeyboardInterrupt):
            train_role(tiny_settings, "front", train, val, tmp_path / "b", resume=False, **kw)
    ck = torch.load(tmp_path / "b" / "front" / "checkpoint.pt", weights_only=False)
    assert ck["state"]["global_step"] == 3
    resumed = train_role(tiny_settings, "front", train, val, tmp_path / "b", resume=True, **kw)
    for (name, a), (_, b) in zip(
        full.model.state_dict().items(), resumed.model.state_dict().items(), strict=True
    ):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6, msg=name)
    assert resumed.final["val_loss"] == pytest.approx(full.final["val_loss"], abs=1e-6)

    with pytest.raises(RuntimeError, match="drop --resume"):
        train_role(
            tiny_settings, "front", train, val, tmp_path / "b", resume=True, **{**kw, "epochs": 3}
        )


def test_normalizer_round_trip() -> None:
    t = np.array([[1.0, 5.0], [3.0, 5.0]])
    norm = TargetNormalizer.fit(t, ("a", "b"))
    z = norm.normalize(t)
    assert z[:, 0] == pytest.approx([-1.0, 1.0]) and z[:, 1] == pytest.approx([0.0, 0.0])
    np.testing.assert_allclose(norm.denormalize(z), t, atol=1e-6)
    back = TargetNormalizer.from_dict(norm.to_dict())
    np.testing.assert_allclose(back.std, norm.std)


@pytest.mark.slow
def test_pipeline_writes_registered_loadable_encoders(
    tiny_settings: Settings, tmp_path: Path
) -> None:
    models = tmp_path / "models"
    summary = pretrain_encoders(
        tiny_settings,
        run_dir=tmp_path / "run",
        models_dir=models,
        train_episodes=2,
        val_episodes=1,
        epochs=1,
        seed=0,
        resume=False,
        command="test",
        max_steps=2,
        show_progress=False,
    )
    assert set(summary["roles"]) == {"front", "rear"}
    store = ArtifactStore(models)
    assert store.verify_all() == {}
    for role in ("front", "rear"):
        meta = store.meta(f"encoder_{role}")
        assert meta["trained"] and meta["dataset"]["train_episodes"] == 2
        assert "partner_x" in meta["val_metrics"]["per_target"]
        enc = load_encoder(tiny_settings, role, models_dir=models)
        assert enc.trained and enc.role == role
