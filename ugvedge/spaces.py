"""Observation and action spaces of the three served policies, defined once.

The edge checks loaded policies against these and the training envs declare them, so a policy
trained on one shape can never be served on another. Sizes follow DESIGN.md section 8:
pi1/pi2 see [x~_front (128), x~_rear (128), goal vector (3)] = 259 values; pi3 sees
[x~_front, x~_rear, g_front, g_rear] = 258 values and picks (k_front, k_rear) = action + 1.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ugvedge.observation import CONTROL_OBS_DIM, K_OBS_DIM, observation_bounds

K_CHOICES = 127  # pi3 picks k in 1..127 as action index 0..126

__all__ = ["CONTROL_OBS_DIM", "K_OBS_DIM", "K_CHOICES", "POLICY_SPACES", "spaces_only_env"]


def control_observation_space() -> spaces.Box:
    """s1 = s2 = [x~_front, x~_rear, goal], normalized as ugvedge.observation builds it."""
    low, high = observation_bounds("control")
    return spaces.Box(low, high, shape=(CONTROL_OBS_DIM,), dtype=np.float32)


def k_observation_space() -> spaces.Box:
    """s3 = [x~_front, x~_rear, g_front, g_rear], normalized as ugvedge.observation builds it."""
    low, high = observation_bounds("k")
    return spaces.Box(low, high, shape=(K_OBS_DIM,), dtype=np.float32)


def front_action_space() -> spaces.Box:
    """pi1: normalized front angular speed in [0, 1]."""
    return spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32)


def rear_action_space() -> spaces.Box:
    """pi2: normalized rear [angular, linear] in [0, 1]."""
    return spaces.Box(0.0, 1.0, shape=(2,), dtype=np.float32)


def k_action_space() -> spaces.MultiDiscrete:
    """pi3: (k_front - 1, k_rear - 1), each in 0..126."""
    return spaces.MultiDiscrete([K_CHOICES, K_CHOICES])


def k_from_action(action: np.ndarray) -> np.ndarray:
    """pi3 action index -> k (action + 1), as int64."""
    return np.asarray(action, dtype=np.int64) + 1


POLICY_SPACES = {
    "pi1": (control_observation_space, front_action_space),
    "pi2": (control_observation_space, rear_action_space),
    "pi3": (k_observation_space, k_action_space),
}


def spaces_only_env(pi: str) -> gym.Env:
    """An env that only carries ``pi``'s served spaces: SB3 builds a model's policy and buffer
    from an env's spaces, where the caller steps the episodes itself (phase-1 PPO, pi3's
    behaviour-cloned warm start). Stepping it is an error."""
    obs_fn, act_fn = POLICY_SPACES[pi]

    class _Spaces(gym.Env):
        observation_space = obs_fn()
        action_space = act_fn()

        def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple:
            super().reset(seed=seed)
            return self.observation_space.sample(), {}

        def step(self, action: object) -> tuple:  # pragma: no cover - never stepped
            raise RuntimeError(f"a spaces-only {pi} env is never stepped")

    return _Spaces()
