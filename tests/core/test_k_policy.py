"""The smooth k head: a near-uniform start, SB3 save/load round trip, the edge's fast path."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO

from edge_service.policies import deterministic_action
from ugvedge.k_policy import SmoothKPolicy, SmoothLogits, k_basis, median_k_index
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


def test_deterministic_k_is_the_median_not_the_argmax() -> None:
    # a broad distribution with one slightly higher end: the argmax sits at that end, the
    # median in the middle, where the mass is
    n = 127
    logits = torch.zeros(1, 2 * n)
    logits[0, 0] = 0.5  # front: k index 0 marginally most likely
    logits[0, n + 100 :] = 3.0  # rear: the mass lies in 100..126
    idx = median_k_index(logits, 2, n)
    assert logits[0, :n].argmax().item() == 0
    assert 55 <= idx[0, 0].item() <= 70  # ~uniform: the middle
    assert 100 <= idx[0, 1].item() <= 126
    # the cumulative rule: smallest index whose cumulative probability reaches 1/2
    one = torch.full((1, 3), -1e9)
    one[0, 1] = 0.0
    assert median_k_index(one, 1, 3).tolist() == [[1]]


def test_predict_and_the_edge_path_both_serve_the_median(tmp_path: Path) -> None:
    env = _KEnv()
    env.reset(seed=1)
    model = PPO(SmoothKPolicy, env, n_steps=64, batch_size=64, seed=1, device="cpu")
    obs = torch.from_numpy(np.stack([env.observation_space.sample() for _ in range(5)]))
    with torch.no_grad():
        logits = model.policy.action_net(model.policy.mlp_extractor.forward_actor(obs))
    want = median_k_index(logits, 2, 127).numpy()
    pred, _ = model.predict(obs.numpy(), deterministic=True)
    assert np.array_equal(pred, want)
    assert np.array_equal(deterministic_action(model, obs), want)
