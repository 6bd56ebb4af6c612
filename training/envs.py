"""Gymnasium environments of the two training phases, on top of ``InProcessPair``.

``ugvedge/PairControl-v0`` (phase 1): one UGV's control policy is the agent.
  observation s = control_observation (259: x~f, x~r, normalized goal vector), action = pi1's
  (1,) or pi2's (2,) normalized action in [0, 1]; the other UGV is driven by ``partner``
  ("expert": the privileged controller, or a callable obs -> action01, e.g. a frozen policy).
  k is varied so the policies are robust to what pi3 will later choose: ``k_mode="episode"``
  draws (k_f, k_r) uniform in k_min..k_max per episode, ``"slot"`` per slot, ``"fixed:K"``.
  Commands take effect T_up after the scan (the channel is active), so k changes the physics.
  Reward: r1 (front) or r2 (rear) + terminal terms (training/rewards.py). ``info`` carries the
  expert's normalized action for both roles ("expert_action01") for DAgger-style labels.

``ugvedge/KSelect-v0`` (phase 2): pi3 is the agent; pi1*, pi2* are frozen and run through the
  edge's ``infer_batch``. observation s3 = k_observation (258), action MultiDiscrete([127, 127])
  -> (k_f, k_r) = action + 1 for the NEXT slot, exactly as the edge's drl strategy answers.
  Reward r3 of the next slot: -(w6 * d_box(s_{t+1}) + w7 * max T_up(t+1)) normalized, the T_up
  being that of the frames sent with the chosen k, + terminal terms (``k_success_bonus``).
  ``shaping_gamma`` (phase-2 training sets it to PPO's gamma) adds the potential-based term
  gamma * Phi(s_{t+1}) - Phi(s_t), Phi = -w6 * d_box / D / (1 - gamma) (Ng et al. 1999: the
  optimal policy is unchanged; Phi of the final state is kept, so failing far from the zone is
  not rewarded). It turns the w6 level, which s3 cannot see (no goal distance in it), into
  progress per slot, so that the critic's return does not depend on where in the route a slot
  is and the w7 latency term is not drowned by value error. ``info["r3"]`` is the paper's
  r3 alone (what the CSV and the figures report).

Episodes draw their layout seed from ``split`` with the env's seeded RNG (``reset(seed=...)``);
``options={"world_seed": S}`` forces a layout (evaluation).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from training.pair_loop import InProcessPair, SlotFrames
from training.rewards import control_rewards, k_reward, terminal_reward
from ugvedge.config import ROLES, Settings, load_settings
from ugvedge.spaces import (
    control_observation_space,
    front_action_space,
    k_action_space,
    k_observation_space,
    rear_action_space,
)

PAIR_CONTROL_ID = "ugvedge/PairControl-v0"
K_SELECT_ID = "ugvedge/KSelect-v0"


def expert_action01(
    commands: dict[str, tuple[float, float]], sim: Any, slot: int | None = None
) -> dict[str, np.ndarray]:
    """Commands {role: (linear, angular)} of ``slot`` -> the policies' [0, 1] actions: the
    inverse of ugvedge.observation.front_command / rear_command (clipped to [0, 1])."""
    from ugvedge.observation import rear_action01

    wf = commands["front"][1]
    lin_r, wr = commands["rear"]
    a1 = np.clip([(wf / sim.w_max_radps + 1.0) / 2.0], 0.0, 1.0)
    a2 = rear_action01(lin_r, wr, sim, slot)
    return {"front": a1.astype(np.float32), "rear": a2.astype(np.float32)}


def _make_pair(
    settings: Settings,
    pair: InProcessPair | None,
    models_dir: str | None,
    lidar_preset: str | None,
    coherence_slots: int,
    untrained: bool,
) -> InProcessPair:
    if pair is not None:
        return pair
    if untrained:
        from training.pair_loop import untrained_pair

        return untrained_pair(settings, lidar_preset=lidar_preset, coherence_slots=coherence_slots)
    return InProcessPair.from_artifacts(
        settings, models_dir=models_dir, lidar_preset=lidar_preset, coherence_slots=coherence_slots
    )


class _PairEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        settings: Settings | None,
        pair: InProcessPair | None,
        models_dir: str | None,
        lidar_preset: str | None,
        split: str,
        coherence_slots: int,
        untrained: bool,
        render_mode: str | None,
    ) -> None:
        self.settings = settings or load_settings()
        self.pair = _make_pair(
            self.settings, pair, models_dir, lidar_preset, coherence_slots, untrained
        )
        self.split = split
        self._seeds = self.settings.seeds.range(split)  # type: ignore[arg-type]
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.frames: SlotFrames | None = None
        self.world_seed: int | None = None
        self._expert: Any = None

    def _layout_seed(self, options: dict[str, Any] | None) -> int:
        if options and "world_seed" in options:
            return int(options["world_seed"])
        return int(self._seeds[int(self.np_random.integers(len(self._seeds)))])

    def expert(self) -> Any:
        if self._expert is None:
            from simulator.expert import ExpertController

            self._expert = ExpertController(self.pair.sim)
        return self._expert

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        from simulator.render import topdown_rgb

        return topdown_rgb(self.pair.world)

    def close(self) -> None:
        self.pair.close()


class PairControlEnv(_PairEnv):
    """Phase 1: pi1 ("front") or pi2 ("rear") as the agent; see the module docstring."""

    def __init__(
        self,
        settings: Settings | None = None,
        *,
        controlled: str = "front",
        partner: str | Callable[[np.ndarray], np.ndarray] = "expert",
        k_mode: str = "episode",
        pair: InProcessPair | None = None,
        models_dir: str | None = None,
        lidar_preset: str | None = None,
        split: str = "train",
        coherence_slots: int = 1,
        untrained: bool = False,
        render_mode: str | None = None,
    ) -> None:
        if controlled not in ROLES:
            raise ValueError(f"controlled must be one of {ROLES}, got {controlled!r}")
        if k_mode not in ("episode", "slot") and not k_mode.startswith("fixed:"):
            raise ValueError(f"k_mode must be episode, slot or fixed:K, got {k_mode!r}")
        super().__init__(
            settings, pair, models_dir, lidar_preset, split, coherence_slots, untrained, render_mode
        )
        self.controlled = controlled
        self.partner = partner
        self.k_mode = k_mode
        self.observation_space = control_observation_space()
        self.action_space = front_action_space() if controlled == "front" else rear_action_space()

    def _draw_k(self) -> tuple[int, int]:
        c = self.settings.codec
        if self.k_mode.startswith("fixed:"):
            k = int(self.k_mode.split(":", 1)[1])
            return k, k
        kf, kr = self.np_random.integers(c.k_min, c.k_max + 1, size=2)
        return int(kf), int(kr)

    def _obs(self) -> np.ndarray:
        assert self.frames is not None
        return self.frames.control_obs(self.settings)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.world_seed = self._layout_seed(options)
        self.frames = self.pair.reset(self.world_seed, k_initial=self._draw_k())
        return self._obs(), {"world_seed": self.world_seed, "k": dict(self.frames.k)}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        from ugvedge.observation import front_command, rear_command

        assert self.frames is not None, "reset() first"
        fr = self.frames
        sim = self.pair.sim
        obs = self._obs()
        expert_cmd = self.pair.expert_commands(fr, self.expert())
        labels = expert_action01(expert_cmd, sim, fr.slot)
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        commands = dict(expert_cmd)
        if self.controlled == "front":
            commands["front"] = front_command(a, sim, fr.slot)
        else:
            commands["rear"] = rear_command(a, sim, fr.slot)
        other = "rear" if self.controlled == "front" else "front"
        if callable(self.partner):
            pa = np.asarray(self.partner(obs), dtype=np.float32).reshape(-1)
            commands[other] = (
                front_command(pa, sim, fr.slot)
                if other == "front"
                else rear_command(pa, sim, fr.slot)
            )
        outcome = self.pair.apply(fr, commands)
        st = self.pair.world.state()
        terms = control_rewards(st, self.settings.reward, sim)
        reward = terms.r1 if self.controlled == "front" else terms.r2
        reward += terminal_reward(outcome, self.settings.reward)
        terminated = outcome is not None and outcome.reason != "timeout"
        truncated = outcome is not None and outcome.reason == "timeout"
        info: dict[str, Any] = {
            "expert_action01": labels,
            "r1": terms.r1,
            "r2": terms.r2,
            "k": dict(fr.k),
            "t_up_s": dict(fr.t_up_s),
        }
        if outcome is not None:
            info.update(success=outcome.success, reason=outcome.reason)
            next_obs = obs  # the episode is over: no further scan is taken
        else:
            if self.k_mode == "slot":
                self.pair.set_k(*self._draw_k())
            self.frames = self.pair.sense()
            next_obs = self._obs()
        return next_obs, float(reward), terminated, truncated, info


class KSelectEnv(_PairEnv):
    """Phase 2: pi3 as the agent with frozen pi1*, pi2*; see the module docstring."""

    def __init__(
        self,
        settings: Settings | None = None,
        *,
        policies: Any = None,
        pi1_path: str | None = None,
        pi2_path: str | None = None,
        pair: InProcessPair | None = None,
        models_dir: str | None = None,
        lidar_preset: str | None = None,
        split: str = "train",
        coherence_slots: int = 1,
        untrained: bool = False,
        render_mode: str | None = None,
        shaping_gamma: float | None = None,
    ) -> None:
        super().__init__(
            settings, pair, models_dir, lidar_preset, split, coherence_slots, untrained, render_mode
        )
        from edge_service.strategies import DrlStrategy, FixedStrategy

        if shaping_gamma is not None and not 0.0 < shaping_gamma < 1.0:
            raise ValueError(f"shaping_gamma must be in (0, 1), got {shaping_gamma}")
        self.shaping_gamma = shaping_gamma
        self._phi = 0.0
        if policies is None:
            policies = control_policies(pi1_path, pi2_path, self.settings, models_dir)
        self.policies = policies
        c = self.settings.codec
        self._commands_only = FixedStrategy(c.k_max, spec="full")  # k comes from the agent
        self._drl = DrlStrategy(c.k_min, c.k_max)
        self.observation_space = k_observation_space()
        self.action_space = k_action_space()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.world_seed = self._layout_seed(options)
        self.frames = self.pair.reset(self.world_seed)
        self._phi = self._potential(self.pair.world.state())
        return self.frames.k_obs(self.settings), {"world_seed": self.world_seed}

    def _potential(self, st: Any) -> float:
        """Phi(s) = -w6 * d_box(s) / D / (1 - gamma): see ``shaping`` in the module docstring."""
        if self.shaping_gamma is None:
            return 0.0
        _, d_box, _ = k_reward(st, (0.0, 0.0), self.settings.reward, self.pair.sim)
        return -self.settings.reward.w6 * d_box / (1.0 - self.shaping_gamma)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        assert self.frames is not None, "reset() first"
        fr = self.frames
        a = np.asarray(action, dtype=np.int64).reshape(-1)
        next_k = self._drl.choose(
            pair_id=self.pair.pair_id,
            slot=fr.slot,
            gains_db=(fr.gain_db["front"], fr.gain_db["rear"]),
            pi3_k=(int(a[0]) + 1, int(a[1]) + 1),
        )
        job = self.pair.edge_slot(fr, self.policies, self._commands_only)
        outcome = self.pair.apply(fr, job.commands)
        self.pair.set_k(*self.pair.k_after(fr, next_k))
        st = self.pair.world.state()
        rw = self.settings.reward
        info: dict[str, Any] = {"k": {"front": next_k[0], "rear": next_k[1]}}
        if outcome is None:
            self.frames = self.pair.sense()
            r3, d_box, t_norm = k_reward(
                st, (self.frames.t_up_s["front"], self.frames.t_up_s["rear"]), rw, self.pair.sim
            )
            obs = self.frames.k_obs(self.settings)
            info["t_up_s"] = dict(self.frames.t_up_s)
        else:
            r3, d_box, t_norm = k_reward(st, (0.0, 0.0), rw, self.pair.sim)
            obs = fr.k_obs(self.settings)
            info.update(success=outcome.success, reason=outcome.reason)
        reward = r3 + terminal_reward(outcome, rw, success_bonus=rw.k_success_bonus)
        if self.shaping_gamma is not None:  # potential-based: the optimal pi3 is unchanged
            phi = self._potential(st)
            reward += self.shaping_gamma * phi - self._phi
            self._phi = phi
        info.update(r3=r3, d_box=d_box, t_up_norm=t_norm)
        terminated = outcome is not None and outcome.reason != "timeout"
        truncated = outcome is not None and outcome.reason == "timeout"
        if not math.isfinite(reward):
            raise RuntimeError(f"non-finite reward {reward}")
        return obs, float(reward), terminated, truncated, info


def control_policies(
    pi1_path: str | None,
    pi2_path: str | None,
    settings: Settings,
    models_dir: str | None = None,
) -> Any:
    """A PolicySet with pi1, pi2 loaded (from paths, else the registered artifacts) and no pi3:
    what phase 2 freezes."""
    from edge_service.policies import PolicySet, load_ppo
    from ugvedge.artifacts import ArtifactStore

    store = ArtifactStore(models_dir or settings.paths.models_dir)
    names = settings.edge.policy_artifacts
    p1 = pi1_path or str(store.path(names["pi1"]))
    p2 = pi2_path or str(store.path(names["pi2"]))
    return PolicySet(load_ppo("pi1", p1), load_ppo("pi2", p2), None)


def register_envs() -> None:
    """Register the ids with gymnasium (idempotent)."""
    for env_id, entry in (
        (PAIR_CONTROL_ID, "training.envs:PairControlEnv"),
        (K_SELECT_ID, "training.envs:KSelectEnv"),
    ):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry, max_episode_steps=None)


register_envs()
