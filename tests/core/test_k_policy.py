"""The smooth k head: a near-uniform start, SB3 save/load round trip, the edge's fast path."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO

from edge_service.policies import deterministic_action
from ugvedge.k_policy import SmoothKPolicy, SmoothLogits, k_basis
from ugvedge.spaces import k_action_space, k_observation_space


class _KEnv(gym.Env):
    observation_space = k_observation_space()
    action_space = k_action_space()

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        # cheaper for small k: the shape of r3's latency term
        r = -float(np.sum(action)) / 254.0
        return self.observation_space.sample(), r, False, False, {}


def test_basis_is_smooth_and_bounded() -> None:
    b = k_basis(127)
    assert b.shape == (127, 16)
    assert np.allclose(np.abs(b).max(axis=0), 1.0)
    # neighbouring k share almost the same features
    assert np.abs(np.diff(b, axis=0)).max() < 0.2


def test_logits_shape_and_equal_sizes_required() -> None:
    head = SmoothLogits(8, np.array([127, 127]))
    assert head(torch.zeros(3, 8)).shape == (3, 254)
    try:
        SmoothLogits(8, np.array([127, 5]))
    except ValueError as exc:
        assert "equal-sized" in str(exc)
    else:
        raise AssertionError("unequal categoricals accepted")


def test_starts_near_uniform_learns_small_k_and_round_trips(tmp_path: Path) -> None:
    env = _KEnv()
    env.reset(seed=0)
    model = PPO(SmoothKPolicy, env, n_steps=256, batch_size=64, seed=0, device="cpu")
    obs = torch.from_numpy(np.stack([env.observation_space.sample() for _ in range(4)]))
    ent0 = model.policy.get_distribution(obs).entropy().mean().item()
    assert ent0 > 0.99 * 2 * np.log(127)  # near uniform over both UGVs' 127 choices
    model.learn(2048)
    acts = deterministic_action(model, obs)
    assert acts.shape == (4, 2) and acts.max() < 63  # moved towards the cheap end
    model.save(tmp_path / "pi3.zip")
    back = PPO.load(tmp_path / "pi3.zip", device="cpu")
    assert isinstance(back.policy, SmoothKPolicy)
    pred, _ = back.predict(obs.numpy(), deterministic=True)
    assert np.array_equal(pred, deterministic_action(back, obs))
    assert np.array_equal(pred, acts)
