"""Policy inputs and outputs, built once for the edge and the training envs (DESIGN.md section 8).

Observations (float32, every entry bounded):
- ``control_observation`` (s1 = s2, for pi1 and pi2): [x~f (128), x~r (128), goal (3)] = 259.
- ``k_observation`` (s3, for pi3): [x~f (128), x~r (128), g^f, g^r] = 258.

Normalization:
- x~ is clipped to [0, 1]. The encoder's x lies in [0, 1]^128, so clipping a reconstruction to
  that box can only move it closer to the true x (projection onto a convex set holding it).
- goal distance: d / ``sim.goal_distance_scale_m`` (20 m default), clipped to [0, 1];
  bearing and heading error: wrapped to [-pi, pi) and divided by pi, so in [-1, 1].
- channel gain: (g_dB - min(levels_db)) / (max(levels_db) - min(levels_db)), clipped to [0, 1].
  The paper's levels map to 0, 1/6, ..., 1; rayleigh gains (continuous, unbounded) map onto the
  same scale and saturate outside the level range.

Actions: normalized actions in [0, 1] (clipped when outside; NaN refused) map linearly to
angular [-w_max, w_max] (``sim.w_max_radps``); the front UGV drives at the constant
``sim.v_front_mps`` after a soft start (``front_speed_mps``); the rear's linear action is a
correction of +-``sim.rear_dv_max_mps`` around that speed, clipped to [0, v_max].
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from ugvedge.config import ChannelSettings, SimSettings

LATENT_DIM = 128
GOAL_DIM = 3
CONTROL_OBS_DIM = 2 * LATENT_DIM + GOAL_DIM  # 259
K_OBS_DIM = 2 * LATENT_DIM + 2  # 258


@lru_cache(maxsize=1)
def _default_sim() -> SimSettings:
    return SimSettings()


@lru_cache(maxsize=1)
def _default_channel() -> ChannelSettings:
    return ChannelSettings()


def _latents(x_front: np.ndarray, x_rear: np.ndarray) -> tuple[np.ndarray, bool]:
    """Both latents as (B, d) float32 clipped to [0, 1]; also whether the input was one sample."""
    xf = np.asarray(x_front, dtype=np.float32)
    xr = np.asarray(x_rear, dtype=np.float32)
    if xf.shape != xr.shape or xf.ndim not in (1, 2):
        raise ValueError(
            f"x_front and x_rear must both be (d,) or (B, d), got {xf.shape} and {xr.shape}"
        )
    single = xf.ndim == 1
    both = np.concatenate([np.atleast_2d(xf), np.atleast_2d(xr)], axis=1)
    if not np.isfinite(both).all():
        raise ValueError("latents must be finite")
    return np.clip(both, 0.0, 1.0), single


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(angle, dtype=np.float64) + math.pi) % (2.0 * math.pi) - math.pi


def normalize_goal(
    goal: Sequence[float] | np.ndarray, sim: SimSettings | None = None
) -> np.ndarray:
    """(distance_m, bearing_rad, heading_error_rad) -> [0,1] x [-1,1] x [-1,1] float32 (see module
    docstring); accepts (3,) or (B, 3)."""
    sim = sim or _default_sim()
    g = np.asarray(goal, dtype=np.float64)
    if g.shape[-1:] != (GOAL_DIM,) or g.ndim not in (1, 2) or not np.isfinite(g).all():
        raise ValueError(f"goal must be finite with shape (3,) or (B, 3), got {g.shape}")
    out = np.empty_like(g)
    out[..., 0] = np.clip(g[..., 0] / sim.goal_distance_scale_m, 0.0, 1.0)
    out[..., 1:] = np.clip(wrap_angle(g[..., 1:]) / math.pi, -1.0, 1.0)
    return out.astype(np.float32)


def normalize_gain_db(
    gain_db: float | np.ndarray, channel: ChannelSettings | None = None
) -> np.ndarray:
    """g_dB -> [0, 1] over the configured level range (see module docstring)."""
    channel = channel or _default_channel()
    lo, hi = min(channel.levels_db), max(channel.levels_db)
    g = np.asarray(gain_db, dtype=np.float64)
    if np.isnan(g).any():
        raise ValueError("channel gain must not be NaN")
    if hi <= lo:
        return np.full(g.shape, 0.5, dtype=np.float32)
    return np.clip((g - lo) / (hi - lo), 0.0, 1.0).astype(np.float32)


def control_observation(
    x_front: np.ndarray,
    x_rear: np.ndarray,
    goal: Sequence[float] | np.ndarray,
    sim: SimSettings | None = None,
) -> np.ndarray:
    """s1 = s2 = [x~f, x~r, normalized goal]: (259,) float32, or (B, 259) for batched inputs."""
    lat, single = _latents(x_front, x_rear)
    g = np.atleast_2d(normalize_goal(goal, sim))
    if g.shape[0] != lat.shape[0]:
        raise ValueError(f"goal batch {g.shape[0]} does not match latent batch {lat.shape[0]}")
    obs = np.concatenate([lat, g], axis=1)
    return obs[0] if single else obs


def k_observation(
    x_front: np.ndarray,
    x_rear: np.ndarray,
    gain_db_front: float | np.ndarray,
    gain_db_rear: float | np.ndarray,
    channel: ChannelSettings | None = None,
) -> np.ndarray:
    """s3 = [x~f, x~r, normalized g^f, normalized g^r]: (258,) float32, or (B, 258) batched."""
    lat, single = _latents(x_front, x_rear)
    gf = normalize_gain_db(gain_db_front, channel).reshape(-1, 1)
    gr = normalize_gain_db(gain_db_rear, channel).reshape(-1, 1)
    if not gf.shape[0] == gr.shape[0] == lat.shape[0]:
        raise ValueError(
            f"gain batches ({gf.shape[0]}, {gr.shape[0]}) do not match latent batch {lat.shape[0]}"
        )
    obs = np.concatenate([lat, gf, gr], axis=1)
    return obs[0] if single else obs


def observation_bounds(kind: str, latent_dim: int = LATENT_DIM) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) float32 bounds of the "control" or "k" observation, for gymnasium Boxes."""
    if kind == "control":
        low = np.concatenate([np.zeros(2 * latent_dim + 1), -np.ones(2)])
    elif kind == "k":
        low = np.zeros(2 * latent_dim + 2)
    else:
        raise ValueError(f"kind must be 'control' or 'k', got {kind!r}")
    return low.astype(np.float32), np.ones_like(low, dtype=np.float32)


def _actions01(action01: float | Sequence[float] | np.ndarray, n: int) -> np.ndarray:
    a = np.asarray(action01, dtype=np.float64).reshape(-1)
    if a.shape != (n,):
        raise ValueError(f"expected {n} normalized action value(s), got shape {a.shape}")
    if np.isnan(a).any():
        raise ValueError("action must not be NaN")
    return np.clip(a, 0.0, 1.0)


def front_speed_mps(slot: int | None, sim: SimSettings) -> float:
    """The front UGV's commanded forward speed in ``slot``: v_front after a soft start.

    Why: the two UGVs' first commands land T_up after the first scan, and at -30 dB a full frame
    takes ~170 ms while the partner's may take ~2 ms. A front that sets off at full speed opens
    the clamp by ~8 cm before the rear moves (the box falls in 14-20% of episodes at k = 127);
    ramping over ``sim.front_ramp_slots`` keeps that gap to millimetres. ``slot=None``: cruise.
    """
    n = int(sim.front_ramp_slots)
    if slot is None or n <= 0:
        return float(sim.v_front_mps)
    if slot < 0:
        raise ValueError(f"slot must be >= 0, got {slot}")
    return float(sim.v_front_mps) * min(1.0, (int(slot) + 1) / n)


def front_command(
    action01: float | Sequence[float] | np.ndarray, sim: SimSettings, slot: int | None = None
) -> tuple[float, float]:
    """pi1's action in [0, 1] -> (linear = front_speed_mps(slot), angular in [-w_max, w_max])."""
    (a,) = _actions01(action01, 1)
    return front_speed_mps(slot, sim), float((2.0 * a - 1.0) * sim.w_max_radps)


def rear_command(
    action01: Sequence[float] | np.ndarray, sim: SimSettings, slot: int | None = None
) -> tuple[float, float]:
    """pi2's action [angular, linear] in [0, 1]^2 -> (linear, angular in [-w_max, w_max]).

    Linear = the convoy speed the edge commands the front in this slot (``front_speed_mps``)
    plus pi2's correction (2 a - 1) * ``sim.rear_dv_max_mps``, clipped to [0, v_max]. Why a
    correction and not an absolute speed: the convoy speed is the edge's own command, known
    exactly, while a single LiDAR scan cannot show it (during the soft start it changes every
    slot); pi2 learns what the scan can show, the spacing and clamp corrections.
    """
    a_ang, a_lin = _actions01(action01, 2)
    lin = front_speed_mps(slot, sim) + (2.0 * a_lin - 1.0) * sim.rear_dv_max_mps
    lin = min(max(lin, 0.0), sim.v_max_mps)
    return float(lin), float((2.0 * a_ang - 1.0) * sim.w_max_radps)


def rear_action01(
    linear: float, angular: float, sim: SimSettings, slot: int | None = None
) -> np.ndarray:
    """The inverse of ``rear_command`` (clipped to [0, 1]): [angular, linear] action."""
    a_ang = (float(angular) / sim.w_max_radps + 1.0) / 2.0
    a_lin = ((float(linear) - front_speed_mps(slot, sim)) / sim.rear_dv_max_mps + 1.0) / 2.0
    return np.clip(np.array([a_ang, a_lin], dtype=np.float64), 0.0, 1.0)
