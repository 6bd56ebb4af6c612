"""The phase-1 and phase-2 gymnasium envs: check_env clean, seeded, registered."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from training.envs import K_SELECT_ID, PAIR_CONTROL_ID, KSelectEnv, PairControlEnv
from training.pair_loop import untrained_pair
from ugvedge.config import Settings


@pytest.fixture(scope="module")
def control_policy_paths(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    from edge_service.policies import make_untrained_policy

    d = tmp_path_factory.mktemp("pol")
    return {
        pi: str(make_untrained_policy(pi, Path(d) / f"{pi}.zip", net_arch=[16]))
        for pi in ("pi1", "pi2")
    }


@pytest.mark.parametrize("controlled", ["front", "rear"])
def test_pair_control_env_check_env(tiny_settings: Settings, controlled: str) -> None:
    env = PairControlEnv(tiny_settings, controlled=controlled, untrained=True, lidar_preset="tiny")
    try:
        check_env(env, skip_render_check=True)
        obs, info = env.reset(seed=5)
        assert obs.shape == (259,) and env.observation_space.contains(obs)
        assert 1 <= info["k"]["front"] <= 127
        _, r, term, trunc, info = env.step(env.action_space.sample())
        assert np.isfinite(r) and "expert_action01" in info
        assert info["expert_action01"]["rear"].shape == (2,)
    finally:
        env.close()


def _k_select(settings: Settings, paths: dict, **kwargs) -> KSelectEnv:
    """KSelect with the module's untrained control policies at the tiny LiDAR preset."""
    return KSelectEnv(
        settings,
        pi1_path=paths["pi1"],
        pi2_path=paths["pi2"],
        untrained=True,
        lidar_preset="tiny",
        **kwargs,
    )


def test_k_select_env_check_env(tiny_settings: Settings, control_policy_paths) -> None:
    env = _k_select(tiny_settings, control_policy_paths)
    try:
        check_env(env, skip_render_check=True)
        obs, _ = env.reset(seed=1)
        assert obs.shape == (258,)
        _, r, *_rest, info = env.step(np.array([4, 9]))
        assert info["k"] == {"front": 5, "rear": 10}  # action + 1, for the next slot
        assert env.pair.k == {"front": 5, "rear": 10}
        assert np.isfinite(r)
    finally:
        env.close()


def test_k_select_shaping_is_the_potential_difference(
    tiny_settings: Settings, control_policy_paths
) -> None:
    """reward = r3 + terminal + gamma * Phi(s') - Phi(s), Phi = -w6 * d_box / (1 - gamma)."""
    gamma = 0.9
    w6 = tiny_settings.reward.w6
    env = _k_select(tiny_settings, control_policy_paths, shaping_gamma=gamma)
    try:
        env.reset(seed=3)
        phi = env._phi
        assert phi < 0.0  # the box starts away from the zone
        for _ in range(5):
            _, r, term, trunc, info = env.step(np.array([19, 19]))
            phi_next = -w6 * info["d_box"] / (1.0 - gamma)
            rw = tiny_settings.reward
            terminal = 0.0
            if "reason" in info:  # the episode ended: its terminal term (phase 2's bonus)
                terminal = rw.k_success_bonus if info["success"] else -rw.failure_penalty
            expected = info["r3"] + terminal + gamma * phi_next - phi
            assert r == pytest.approx(expected, abs=1e-9)
            phi = phi_next
            if term or trunc:
                break
    finally:
        env.close()
    with pytest.raises(ValueError, match="shaping_gamma"):
        KSelectEnv(tiny_settings, policies=object(), shaping_gamma=1.0)


def test_envs_are_seeded_and_registered(tiny_settings: Settings) -> None:
    assert PAIR_CONTROL_ID in gym.registry and K_SELECT_ID in gym.registry
    pair = untrained_pair(tiny_settings, lidar_preset="tiny", corpus_slots=5)
    env = gym.make(PAIR_CONTROL_ID, settings=tiny_settings, pair=pair)
    try:
        runs = []
        for _ in range(2):
            obs, info = env.reset(seed=11)
            seq = [obs]
            for _ in range(4):
                obs, *_ = env.step(np.array([0.5], np.float32))
                seq.append(obs)
            runs.append((info["world_seed"], np.stack(seq)))
        assert runs[0][0] == runs[1][0]
        np.testing.assert_array_equal(runs[0][1], runs[1][1])
        _, info2 = env.reset(options={"world_seed": 100_000})
        assert info2["world_seed"] == 100_000
    finally:
        env.close()
