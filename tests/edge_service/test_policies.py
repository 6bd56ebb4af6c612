"""Served policies: spaces checked at load, deterministic fast forward == SB3 predict,
artifacts verified, untrained stand-ins labelled."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from edge_service.policies import (
    POLICY_NAMES,
    ActorForward,
    PolicyError,
    PolicySet,
    deterministic_action,
    load_ppo,
    make_untrained_policy,
    register_untrained_policies,
)
from ugvedge.artifacts import ArtifactStore
from ugvedge.spaces import POLICY_SPACES


def test_fast_forward_equals_sb3_predict(models_dir) -> None:
    store = ArtifactStore(models_dir)
    rng = np.random.default_rng(0)
    for name in POLICY_NAMES:
        model = load_ppo(name, store.path(name))
        obs_space = POLICY_SPACES[name][0]()
        obs = rng.uniform(obs_space.low, obs_space.high, size=(33, *obs_space.shape))
        obs = obs.astype(np.float32)
        want, _ = model.predict(obs, deterministic=True)
        got = deterministic_action(model, torch.from_numpy(obs))
        assert np.array_equal(want, got), name


def _shipped_models_dir():
    from pathlib import Path

    d = Path(__file__).resolve().parents[2] / "models"
    return d if (d / "manifest.json").exists() else None


@pytest.mark.parametrize("which", ["stand-in", "shipped"])
def test_actor_forward_is_bit_identical_to_the_modules(models_dir, which) -> None:
    mdir = models_dir if which == "stand-in" else _shipped_models_dir()
    if mdir is None:
        pytest.skip("no shipped models in this checkout")
    store = ArtifactStore(mdir)
    rng = np.random.default_rng(1)
    for name in POLICY_NAMES:
        model = load_ppo(name, store.path(name))
        fwd = ActorForward(model)
        assert fwd.ops is not None, f"{name}: the direct path is not used"
        obs_space = POLICY_SPACES[name][0]()
        for batch in (1, 7, 64):
            obs = torch.from_numpy(
                rng.uniform(obs_space.low, obs_space.high, (batch, *obs_space.shape)).astype(
                    np.float32
                )
            )
            p = model.policy
            with torch.inference_mode():
                want = p.action_net(p.mlp_extractor.forward_actor(p.extract_features(obs)))
                got = fwd(obs)
            assert torch.equal(want, got), (name, batch)


def test_policy_set_batches_and_maps_k(models_dir) -> None:
    ps = PolicySet.from_artifacts(ArtifactStore(models_dir), {p: p for p in POLICY_NAMES})
    assert not ps.trained and set(ps.versions) == set(POLICY_NAMES)
    a1, a2 = ps.control(np.full((5, 259), 0.5, np.float32))
    assert a1.shape == (5,) and a2.shape == (5, 2)
    assert ((a1 >= 0) & (a1 <= 1)).all() and ((a2 >= 0) & (a2 <= 1)).all()
    ks = ps.k(np.full((5, 258), 0.5, np.float32))
    assert ks.shape == (5, 2) and ks.min() >= 1 and ks.max() <= 127


def test_wrong_spaces_refused(tmp_path) -> None:
    from stable_baselines3 import PPO

    class Env(gym.Env):
        observation_space = gym.spaces.Box(0, 1, (10,), np.float32)
        action_space = gym.spaces.Box(0, 1, (1,), np.float32)

        def reset(self, *, seed=None, options=None):
            return self.observation_space.sample(), {}

        def step(self, a):
            return self.observation_space.sample(), 0.0, True, False, {}

    PPO("MlpPolicy", Env(), n_steps=64, batch_size=64, device="cpu").save(tmp_path / "bad.zip")
    with pytest.raises(PolicyError, match="observation space"):
        load_ppo("pi1", tmp_path / "bad.zip")
    path = make_untrained_policy("pi2", tmp_path / "pi2.zip", net_arch=[8])
    with pytest.raises(PolicyError, match="action space"):
        load_ppo("pi1", path)  # a pi2 (2 actions) served as pi1 (1 action)


def test_tampered_or_missing_artifact_refused(tmp_path) -> None:
    store = ArtifactStore(tmp_path)
    register_untrained_policies(store, net_arch=[8])
    path = store.path("pi1")
    path.write_bytes(path.read_bytes() + b"x")
    with pytest.raises(PolicyError, match="sha256"):
        PolicySet.from_artifacts(store, {p: p for p in POLICY_NAMES})
    with pytest.raises(PolicyError, match="not registered"):
        PolicySet.from_artifacts(ArtifactStore(tmp_path / "empty"), {p: p for p in POLICY_NAMES})


def test_stand_ins_never_overwrite_trained_policies(tmp_path) -> None:
    store = ArtifactStore(tmp_path)
    real = make_untrained_policy("pi1", tmp_path / "pi1.zip", net_arch=[8])
    store.register("pi1", real, "sb3_ppo", {"trained": True})
    with pytest.raises(PolicyError, match="already holds a trained"):
        register_untrained_policies(store, net_arch=[8])
