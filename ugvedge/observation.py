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
  The paper's levels (the gains of the levels and markov modes) map to 0, 1/6, ..., 1; rayleigh
  gains (continuous, unbounded) map onto the same scale and saturate outside the level range,
  which holds ~99% of them over the warehouse floor by the calibration (docs/CHANNEL.md).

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
    obs = _control_from(lat, goal, sim)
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
    obs = _k_from(lat, gain_db_front, gain_db_rear, channel)
    return obs[0] if single else obs


def policy_observations(
    x_front: np.ndarray,
    x_rear: np.ndarray,
    goal: np.ndarray,
    gain_db_front: np.ndarray,
    gain_db_rear: np.ndarray,
    sim: SimSettings | None = None,
    channel: ChannelSettings | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(s1 = s2, s3) of a (B, d) batch, the latents checked and clipped once for both (the
    edge's batches); equal to ``control_observation`` and ``k_observation``."""
    lat, _ = _latents(x_front, x_rear)
    return _control_from(lat, goal, sim), _k_from(lat, gain_db_front, gain_db_rear, channel)


def _control_from(
    lat: np.ndarray, goal: Sequence[float] | np.ndarray, sim: SimSettings | None
) -> np.ndarray:
    g = np.atleast_2d(normalize_goal(goal, sim))
    if g.shape[0] != lat.shape[0]:
        raise ValueError(f"goal batch {g.shape[0]} does not match latent batch {lat.shape[0]}")
    return np.concatenate([lat, g], axis=1)


def _k_from(
    lat: np.ndarray,
    gain_db_front: float | np.ndarray,
    gain_db_rear: float | np.ndarray,
    channel: ChannelSettings | None,
) -> np.ndarray:
    gf = normalize_gain_db(gain_db_front, channel).reshape(-1, 1)
    gr = normalize_gain_db(gain_db_rear, channel).reshape(-1, 1)
    if not gf.shape[0] == gr.shape[0] == lat.shape[0]:
        raise ValueError(
            f"gain batches ({gf.shape[0]}, {gr.shape[0]}) do not match latent batch {lat.shape[0]}"
        )
    return np.concatenate([lat, gf, gr], axis=1)


def observation_bounds(kind: str, latent_dim: int = LATENT_DIM) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) float32 bounds of the "control" or "k" observation, for gymnasium Boxes."""
    if kind == "control":
        low = np.concatenate([np.zeros(2 * latent_dim + 1), -np.ones(2)])
    elif kind == "k":
        low = np.zeros(2 * latent_dim + 2)
    else:
        raise ValueError(f"kind must be 'control' or 'k', got {kind!r}")
    return low.astype(np.float32), np.ones_like(low, dtype=np.float32)


def _one_action(action01: float | Sequence[float] | np.ndarray, n: int) -> np.ndarray:
    """One slot's n action values as a (1, n) batch (NaN and clipping: ``_batch_actions01``)."""
    a = np.asarray(action01, dtype=np.float64).reshape(-1)
    if a.shape != (n,):
        raise ValueError(f"expected {n} normalized action value(s), got shape {a.shape}")
    return a.reshape(1, n)


def _batch_actions01(actions01: np.ndarray, n: int) -> np.ndarray:
    """(B, n) normalized actions, float64, clipped to [0, 1]; NaN refused."""
    a = np.asarray(actions01, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != n:
        raise ValueError(f"expected (B, {n}) normalized actions, got shape {a.shape}")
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
    if slot is None:
        return float(sim.v_front_mps)
    return float(front_speeds_mps(np.asarray([slot]), sim)[0])


def front_speeds_mps(slots: np.ndarray, sim: SimSettings) -> np.ndarray:
    """``front_speed_mps`` of each slot in ``slots`` (B,), float64."""
    s = np.asarray(slots, dtype=np.int64).reshape(-1)
    n = int(sim.front_ramp_slots)
    if n <= 0:
        return np.full(s.shape, float(sim.v_front_mps))
    if s.size and int(s.min()) < 0:
        raise ValueError(f"slot must be >= 0, got {int(s.min())}")
    return float(sim.v_front_mps) * np.minimum(1.0, (s + 1) / n)


def _speeds(slots: np.ndarray | None, b: int, sim: SimSettings) -> np.ndarray:
    if slots is None:
        return np.full(b, float(sim.v_front_mps))
    v = front_speeds_mps(slots, sim)
    if v.shape != (b,):
        raise ValueError(f"expected {b} slots, got shape {v.shape}")
    return v


def front_command(
    action01: float | Sequence[float] | np.ndarray, sim: SimSettings, slot: int | None = None
) -> tuple[float, float]:
    """pi1's action in [0, 1] -> (linear = front_speed_mps(slot), angular in [-w_max, w_max])."""
    a = _one_action(action01, 1)
    lin, ang = front_commands(a, sim, None if slot is None else np.asarray([slot]))
    return float(lin[0]), float(ang[0])


def front_commands(
    actions01: np.ndarray, sim: SimSettings, slots: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``front_command`` for a batch: (B, 1) or (B,) actions and (B,) slots -> (linear, angular)
    arrays (B,). The edge calls this once per inference batch."""
    a = _batch_actions01(np.asarray(actions01, dtype=np.float64).reshape(-1, 1), 1)[:, 0]
    return _speeds(slots, a.shape[0], sim), (2.0 * a - 1.0) * sim.w_max_radps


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
    a = _one_action(action01, 2)
    lin, ang = rear_commands(a, sim, None if slot is None else np.asarray([slot]))
    return float(lin[0]), float(ang[0])


def rear_commands(
    actions01: np.ndarray, sim: SimSettings, slots: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``rear_command`` for a batch: (B, 2) actions and (B,) slots -> (linear, angular) (B,)."""
    a = _batch_actions01(actions01, 2)
    lin = _speeds(slots, a.shape[0], sim) + (2.0 * a[:, 1] - 1.0) * sim.rear_dv_max_mps
    return np.clip(lin, 0.0, sim.v_max_mps), (2.0 * a[:, 0] - 1.0) * sim.w_max_radps


def rear_action01(
    linear: float, angular: float, sim: SimSettings, slot: int | None = None
) -> np.ndarray:
    """The inverse of ``rear_command`` (clipped to [0, 1]): [angular, linear] action."""
    a_ang = (float(angular) / sim.w_max_radps + 1.0) / 2.0
    a_lin = ((float(linear) - front_speed_mps(slot, sim)) / sim.rear_dv_max_mps + 1.0) / 2.0
    return np.clip(np.array([a_ang, a_lin], dtype=np.float64), 0.0, 1.0)
