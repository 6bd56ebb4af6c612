"""The three served SB3 PPO policies, loaded from versioned artifacts and run deterministically.

pi1: s1 (259) -> front angular in [0, 1]; pi2: s2 (259) -> rear [angular, linear] in [0, 1];
pi3: s3 (258) -> MultiDiscrete([127, 127]), k = action + 1. Spaces come from ugvedge.spaces;
a model whose spaces disagree is refused at load time, not at the first slot.

``make_untrained_policy`` builds a fresh, correctly shaped PPO model for tests and the load
benchmark only: its manifest meta says ``"trained": false`` and the edge logs a warning when it
serves one. It never writes into models/ (callers pass a temporary folder).
"""

from __future__ import annotations

import logging
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ugvedge.artifacts import ArtifactError, ArtifactStore
from ugvedge.k_policy import SmoothKPolicy, median_k_index
from ugvedge.spaces import POLICY_SPACES, k_from_action

log = logging.getLogger(__name__)

POLICY_NAMES = ("pi1", "pi2", "pi3")
POLICY_KIND = "sb3_ppo"


class PolicyError(RuntimeError):
    """A policy that cannot be loaded or does not have the spaces the edge serves."""


def _check_spaces(name: str, model: Any) -> None:
    obs_fn, act_fn = POLICY_SPACES[name]
    want_obs: Any = obs_fn()
    want_act: Any = act_fn()
    got_obs: Any = model.observation_space
    got_act: Any = model.action_space
    if type(got_obs) is not type(want_obs) or got_obs.shape != want_obs.shape:
        raise PolicyError(f"{name}: observation space {got_obs} but the edge builds {want_obs}")
    if type(got_act) is not type(want_act) or got_act.shape != want_act.shape:
        raise PolicyError(f"{name}: action space {got_act} but the edge expects {want_act}")
    if isinstance(want_act, gym.spaces.MultiDiscrete) and not np.array_equal(
        got_act.nvec, want_act.nvec
    ):
        raise PolicyError(f"{name}: action nvec {got_act.nvec}, expected {want_act.nvec}")
    if isinstance(want_act, gym.spaces.Box) and not (
        np.allclose(got_act.low, want_act.low) and np.allclose(got_act.high, want_act.high)
    ):
        raise PolicyError(f"{name}: action bounds {got_act} but the edge maps [0, 1]")


def load_ppo(name: str, path: str | Path) -> Any:
    """Load one PPO policy on CPU and check its spaces."""
    from stable_baselines3 import PPO

    try:
        model = PPO.load(str(path), device="cpu")
    except Exception as exc:  # SB3 raises many kinds for a bad zip
        raise PolicyError(f"{name}: cannot load PPO model from {path}: {exc}") from exc
    _check_spaces(name, model)
    model.policy.set_training_mode(False)
    return model


@dataclass
class PolicySet:
    """pi1, pi2, pi3 with their artifact versions; ``control``/``k`` take batches."""

    pi1: Any
    pi2: Any
    pi3: Any
    versions: dict[str, str] = field(default_factory=dict)
    meta: dict[str, dict[str, Any]] = field(default_factory=dict)

    @classmethod
    def from_artifacts(cls, store: ArtifactStore, names: dict[str, str]) -> PolicySet:
        """Load the policies registered as ``names[pi]`` (SHA-256 verified by the store)."""
        models: dict[str, Any] = {}
        versions: dict[str, str] = {}
        meta: dict[str, dict[str, Any]] = {}
        for pi in POLICY_NAMES:
            art = names.get(pi, pi)
            try:
                path = store.path(art)
                entry = store.entry(art)
            except ArtifactError as exc:
                raise PolicyError(
                    f"{pi}: {exc}. Train the policies (`ugvedge train all`) or point "
                    "--models-dir at a directory holding them."
                ) from exc
            models[pi] = load_ppo(pi, path)
            versions[pi] = f"{art}@{str(entry.get('sha256', ''))[:16]}"
            meta[pi] = dict(entry.get("meta", {}))
            if meta[pi].get("trained") is False:
                log.warning("serving %s from %s: UNTRAINED model (tests/benchmarks only)", pi, path)
        return cls(models["pi1"], models["pi2"], models["pi3"], versions, meta)

    @property
    def trained(self) -> bool:
        return all(self.meta.get(pi, {}).get("trained", True) is not False for pi in POLICY_NAMES)

    def weights(self) -> dict[str, float]:
        """(w6, w7) pi3 was trained with, from its manifest meta (empty if not recorded)."""
        m = self.meta.get("pi3", {})
        return {w: float(m[w]) for w in ("w6", "w7") if w in m}

    def control(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, 259) -> pi1 actions (B,) and pi2 actions (B, 2), deterministic, in [0, 1]."""
        t = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))
        a1 = deterministic_action(self.pi1, t)
        a2 = deterministic_action(self.pi2, t)
        return a1.astype(np.float64).reshape(-1), a2.astype(np.float64)

    def k(self, obs: np.ndarray) -> np.ndarray:
        """(B, 258) -> (B, 2) int64 (k_front, k_rear) in 1..127, deterministic."""
        t = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))
        return k_from_action(deterministic_action(self.pi3, t).reshape(-1, 2))


def deterministic_action(model: Any, obs: torch.Tensor) -> np.ndarray:
    """What ``model.predict(obs, deterministic=True)`` returns for a batch of raw observations,
    minus its per-call overhead (input re-checks, re-setting eval mode on every module): the
    policy's own deterministic forward, then the same clip to a Box action space. Equality with
    ``predict`` is asserted in the tests. Models are in eval mode since ``load_ppo``."""
    return _actor(model).act(obs)


class ActorForward:
    """A model's deterministic action path (features -> actor MLP -> action head -> mode) as
    direct torch calls, with everything about the model that does not change looked up once.

    Why: for a batch of a dozen slots, ``nn.Module.__call__`` dispatch (hooks, ``__getattr__``)
    and the per-call type checks cost more than the matrix products (~100 us against ~65 us per
    policy at B = 16). The functions the modules call are called here in the same order
    (``F.linear``, ``torch.tanh``/``torch.relu``), so the result is bit-identical (tested).
    Anything other than a flatten extractor and a Linear/Tanh/ReLU actor MLP runs through the
    modules unchanged; distributions other than Gaussian/categorical through SB3's ``_predict``.
    """

    def __init__(self, model: Any) -> None:
        from stable_baselines3.common.distributions import (
            CategoricalDistribution,
            DiagGaussianDistribution,
            MultiCategoricalDistribution,
        )
        from stable_baselines3.common.torch_layers import FlattenExtractor

        policy = self.policy = model.policy
        dist = policy.action_dist
        # the distributions' modes straight from the action head: the Gaussian's mean, each
        # categorical's argmax logit (what the distribution objects would return)
        self.mode: str | None = None
        self.bounds: np.ndarray | None = None
        if isinstance(dist, DiagGaussianDistribution):
            self.mode = "mean"
        elif isinstance(dist, CategoricalDistribution):
            self.mode = "argmax"
        elif isinstance(dist, MultiCategoricalDistribution):
            self.mode = "multi_argmax"
            self.bounds = np.cumsum(dist.action_dims)[:-1]
            if len(set(dist.action_dims)) == 1:  # equal sizes: one argmax over a reshaped view
                self.mode = "grid_argmax"
                self.grid = (len(dist.action_dims), int(dist.action_dims[0]))
            if isinstance(policy, SmoothKPolicy):  # ordinal k: the median (ugvedge.k_policy)
                self.mode = "grid_median"
                self.grid = (policy.action_net.dims, policy.action_net.n)
        space = model.action_space
        self.clip = (space.low, space.high) if isinstance(space, gym.spaces.Box) else None
        self.ops: list[Any] | None = None
        fe = policy.pi_features_extractor
        net = getattr(policy.mlp_extractor, "policy_net", None)
        if isinstance(fe, FlattenExtractor) and isinstance(net, torch.nn.Sequential):
            ops: list[Any] = []
            for layer in net:
                if type(layer) is torch.nn.Linear:
                    ops.append((layer.weight, layer.bias))
                elif type(layer) is torch.nn.Tanh:
                    ops.append(torch.tanh)
                elif type(layer) is torch.nn.ReLU:
                    ops.append(torch.relu)
                else:
                    break
            else:
                self.ops = ops
        head = policy.action_net
        self.head: Any = (head.weight, head.bias) if type(head) is torch.nn.Linear else head

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        """The action head's output (call under ``torch.inference_mode``)."""
        if self.ops is None or obs.dim() != 2 or obs.dtype != torch.float32:
            p = self.policy
            features = p.extract_features(obs, p.pi_features_extractor)
            return p.action_net(p.mlp_extractor.forward_actor(features))
        h = obs
        for op in self.ops:
            h = torch.nn.functional.linear(h, *op) if isinstance(op, tuple) else op(h)
        if isinstance(self.head, tuple):
            return torch.nn.functional.linear(h, *self.head)
        return self.head(h)

    def act(self, obs: torch.Tensor) -> np.ndarray:
        with torch.inference_mode():
            if self.mode is None:
                actions = self.policy._predict(obs, deterministic=True).cpu().numpy()
            else:
                out = self(obs)
                if self.mode == "mean":
                    actions = out.numpy()
                elif self.mode == "argmax":
                    actions = out.argmax(dim=1).numpy()
                elif self.mode == "grid_median":
                    actions = median_k_index(out, *self.grid).numpy()
                elif self.mode == "grid_argmax":  # first maximum on ties, as numpy's argmax
                    actions = out.reshape(out.shape[0], *self.grid).argmax(dim=2).numpy()
                else:
                    logits = out.numpy()
                    assert self.bounds is not None
                    actions = np.stack(
                        [p.argmax(axis=1) for p in np.split(logits, self.bounds, axis=1)], axis=1
                    )
        if self.clip is not None:
            actions = np.clip(actions, *self.clip)
        return actions


_ACTORS: weakref.WeakKeyDictionary[Any, ActorForward] = weakref.WeakKeyDictionary()


def _actor(model: Any) -> ActorForward:
    fwd = _ACTORS.get(model)
    if fwd is None:
        fwd = _ACTORS[model] = ActorForward(model)
    return fwd


def make_untrained_policy(
    name: str, path: str | Path, *, seed: int = 0, net_arch: list[int] | None = None
) -> Path:
    """A fresh (random-init) PPO model with the served spaces of ``name``, saved to ``path``.

    For tests and the load benchmark: the inference cost equals a trained model's of the same
    architecture, its actions mean nothing."""
    from stable_baselines3 import PPO

    obs_fn, act_fn = POLICY_SPACES[name]

    class _ShapeOnlyEnv(gym.Env):  # PPO needs an env to learn its spaces; it is never stepped
        observation_space = obs_fn()
        action_space = act_fn()

        def reset(self, *, seed: int | None = None, options: dict | None = None):
            super().reset(seed=seed)
            return self.observation_space.sample(), {}

        def step(self, action: Any):  # pragma: no cover - never called
            return self.observation_space.sample(), 0.0, True, False, {}

    kwargs: dict[str, Any] = {}
    if net_arch is not None:
        kwargs["policy_kwargs"] = {"net_arch": list(net_arch)}
    model = PPO(
        "MlpPolicy", _ShapeOnlyEnv(), device="cpu", seed=seed, n_steps=64, batch_size=64, **kwargs
    )
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    model.save(str(p))
    out = p if p.suffix == ".zip" else p.with_suffix(p.suffix + ".zip")
    return out


def register_untrained_policies(
    store: ArtifactStore, *, seed: int = 0, net_arch: list[int] | None = None
) -> dict[str, str]:
    """Build and register untrained pi1..pi3 in ``store`` (a temporary models dir); returns the
    artifact names. Refuses a directory whose manifest already holds trained policies."""
    names: dict[str, str] = {}
    for i, pi in enumerate(POLICY_NAMES):
        if store.has(pi) and store.meta(pi).get("trained") is not False:
            raise PolicyError(f"{store.models_dir} already holds a trained {pi}; use a temp dir")
        path = make_untrained_policy(
            pi, store.models_dir / f"{pi}_untrained.zip", seed=seed + i, net_arch=net_arch
        )
        store.register(
            pi,
            path,
            POLICY_KIND,
            {"trained": False, "purpose": "tests/benchmarks", "seed": seed + i},
        )
        names[pi] = pi
    return names
