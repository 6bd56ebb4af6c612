"""pi3's policy: SB3's actor-critic with a smooth categorical head over k = 1..127.

A plain MultiDiscrete head has 127 independent logits per UGV: what a rollout teaches about
k = 10 says nothing about k = 11, and each logit sees ~1/127 of the samples. The latency term
of r3 is small and smooth in k, so that head random-walks (the first pi3 run: mean k 50-72
after 24k steps). Here each UGV's logits are a linear function of the actor latent through a
fixed basis over k: Legendre polynomials (global trends, e.g. "smaller k is cheaper" in one
coefficient) plus Gaussian bumps (local preferences). The action space, the distribution
(MultiCategorical) and the serving path (``policy.action_net``) are unchanged.

k is ordinal, so the deterministic k (validation, the edge) is each UGV's distribution median
(``median_k_index``), not its argmax: a broad distribution with a slight tilt and a few bumps
has its argmax at whichever bump or end is marginally highest (k = 1 one moment, 127 the next),
while its median moves smoothly with the observation. Sampling (training) is unchanged.

Lives in ``ugvedge`` because both training and the edge unpickle models that reference it.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn


def k_basis(n: int, n_poly: int = 4, n_bumps: int = 12) -> np.ndarray:
    """(n, n_poly + n_bumps) float32 basis over the n choices, columns scaled to max |.| = 1."""
    t = np.linspace(-1.0, 1.0, n)
    cols = [np.polynomial.legendre.Legendre.basis(d)(t) for d in range(1, n_poly + 1)]
    centres = np.linspace(-1.0, 1.0, n_bumps)
    width = (centres[1] - centres[0]) if n_bumps > 1 else 1.0
    cols += [np.exp(-0.5 * ((t - c) / width) ** 2) for c in centres]
    b = np.stack(cols, axis=1)
    return (b / np.abs(b).max(axis=0, keepdims=True)).astype(np.float32)


def median_k_index(logits: torch.Tensor, dims: int, n: int) -> torch.Tensor:
    """(B, dims * n) logits of ``dims`` categoricals over n ordered choices -> (B, dims) int64:
    per categorical the smallest index whose cumulative probability reaches 1/2."""
    probs = torch.softmax(logits.reshape(logits.shape[0], dims, n), dim=-1)
    below = (torch.cumsum(probs, dim=-1) < 0.5).sum(dim=-1)
    return below.clamp(max=n - 1).to(torch.int64)


class SmoothLogits(nn.Module):
    """Actor latent -> concatenated logits of len(nvec) categoricals of equal size n."""

    def __init__(self, latent_dim: int, nvec: np.ndarray, n_poly: int = 4, n_bumps: int = 12):
        super().__init__()
        nvec = np.asarray(nvec).reshape(-1)
        if len(set(nvec.tolist())) != 1:
            raise ValueError(f"SmoothLogits needs equal-sized categoricals, got {nvec}")
        self.dims, self.n = len(nvec), int(nvec[0])
        basis = torch.from_numpy(k_basis(self.n, n_poly, n_bumps))
        self.register_buffer("basis", basis)
        self.coef = nn.Linear(latent_dim, self.dims * basis.shape[1])

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        c = self.coef(latent).view(latent.shape[0], self.dims, -1)
        return torch.einsum("bdj,nj->bdn", c, self.basis).reshape(latent.shape[0], -1)


class SmoothKPolicy(ActorCriticPolicy):
    """ActorCriticPolicy whose action_net is ``SmoothLogits`` (MultiDiscrete spaces only)."""

    def __init__(self, *args: Any, n_poly: int = 4, n_bumps: int = 12, **kwargs: Any) -> None:
        self.n_poly, self.n_bumps = n_poly, n_bumps
        super().__init__(*args, **kwargs)

    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)
        nvec = getattr(self.action_space, "nvec", None)
        if nvec is None:
            raise ValueError("SmoothKPolicy needs a MultiDiscrete action space")
        self.action_net = SmoothLogits(
            self.mlp_extractor.latent_dim_pi, nvec, self.n_poly, self.n_bumps
        )
        if self.ortho_init:  # small output init as SB3 does: a near-uniform start
            self.action_net.apply(partial(self.init_weights, gain=0.01))
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )

    def _predict(self, observation: Any, deterministic: bool = False) -> torch.Tensor:
        """Sampled actions as SB3 draws them; deterministic ones are the medians."""
        if not deterministic:
            return super()._predict(observation, deterministic=False)
        features = self.extract_features(observation, self.pi_features_extractor)
        head = self.action_net
        if not isinstance(features, torch.Tensor) or not isinstance(head, SmoothLogits):
            raise TypeError("SmoothKPolicy needs one actor feature tensor and a SmoothLogits head")
        logits = head(self.mlp_extractor.forward_actor(features))
        return median_k_index(logits, head.dims, head.n)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(n_poly=self.n_poly, n_bumps=self.n_bumps)
        return data
