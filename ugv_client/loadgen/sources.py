"""Frame sources of the load generator: what a pair sends in each slot.

A source gives, for a role, a frame index and the k in force, the latent coefficients (already
encoded, length k) and the front's goal vector. ``follows_edge_k`` says whether the k in force is
the one the edge last sent (closed loop, as the UGV clients) or the source's own draw.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

TRACE_FORMAT = "ugvedge.latent_traces/1"
SOURCES = ("synthetic", "trace")  # run by the workers; "sim" pairs are real UGV processes
_SYNTHETIC_GOAL = (5.0, 0.1, -0.05)


class TraceError(ValueError):
    """A trace file that is missing or not of the expected format."""


@dataclass(frozen=True)
class LatentTrace:
    """Both UGVs' PointNet++ latents and the front's goal vector for every slot of real
    simulator rollouts (``models/latent_traces.npz``, format ``ugvedge.latent_traces/1``)."""

    front: np.ndarray  # (T, d) float32
    rear: np.ndarray  # (T, d) float32
    goal: np.ndarray  # (T, 3) float32

    @classmethod
    def load(cls, path: str | Path) -> LatentTrace:
        p = Path(path)
        if not p.is_file():
            raise TraceError(f"latent trace not found: {p}")
        with np.load(p, allow_pickle=False) as z:
            if "format" not in z or str(z["format"]) != TRACE_FORMAT:
                raise TraceError(f"{p} is not a {TRACE_FORMAT} file")
            front, rear, goal = z["front"], z["rear"], z["goal"]
        if not (len(front) == len(rear) == len(goal) > 0) or goal.shape[1:] != (3,):
            raise TraceError(f"{p}: front/rear/goal lengths or shapes disagree")
        return cls(front.astype(np.float32), rear.astype(np.float32), goal.astype(np.float32))

    def __len__(self) -> int:
        return len(self.front)


class FrameSource:
    """What a load-generator pair sends; subclasses give ``latent`` (and ``goal``)."""

    name = ""
    encoder_version = ""
    follows_edge_k = False

    def check_join(self, role: str, reply: Any) -> str | None:
        """Why the edge's Join reply cannot be served by this source (None: it can)."""
        return None

    def pair_offset(self, rng: np.random.Generator) -> int:
        """Where a new pair starts in the source (its frame index of slot 0)."""
        return 0

    def draw_k(self, rng: np.random.Generator, k_min: int, k_max: int) -> int:
        return int(rng.integers(k_min, k_max + 1))

    def latent(self, role: str, index: int, k: int) -> np.ndarray:
        raise NotImplementedError

    def goal(self, index: int) -> tuple[float, float, float]:
        return _SYNTHETIC_GOAL


class SyntheticSource(FrameSource):
    """Random latent coefficients (a fixed pool of 256 vectors) at a random k per frame."""

    name = "synthetic"

    def __init__(self, k_max: int, seed: int) -> None:
        self.pool = np.random.default_rng(seed).normal(size=(256, k_max)).astype(np.float32)

    def latent(self, role: str, index: int, k: int) -> np.ndarray:
        return self.pool[index % len(self.pool), :k]


class TraceSource(FrameSource):
    """A recorded latent trace, LSA-encoded with the k the edge sent (the edge's own bases)."""

    name = "trace"
    encoder_version = "trace"
    follows_edge_k = True

    def __init__(self, trace_path: str | Path, codec_paths: dict[str, str]) -> None:
        from ugvedge.codec import load_codec

        self.trace = LatentTrace.load(trace_path)
        self.codecs = {r: load_codec(p) for r, p in codec_paths.items()}

    def check_join(self, role: str, reply: Any) -> str | None:
        c = self.codecs[role]
        if (reply.codec_id, reply.codec_version) != (c.codec_id, c.version):
            return f"edge codec {reply.codec_version} differs"
        return None

    def pair_offset(self, rng: np.random.Generator) -> int:
        return int(rng.integers(0, len(self.trace)))

    def latent(self, role: str, index: int, k: int) -> np.ndarray:
        i = index % len(self.trace)
        x = self.trace.front[i] if role == "front" else self.trace.rear[i]
        return self.codecs[role].encode(x, k)

    def goal(self, index: int) -> tuple[float, float, float]:
        g = self.trace.goal[index % len(self.trace)]
        return (float(g[0]), float(g[1]), float(g[2]))


def make_source(
    name: str,
    *,
    k_max: int,
    seed: int,
    trace_path: str | None = None,
    codec_paths: dict[str, str] | None = None,
) -> FrameSource:
    """The source ``name`` (one of ``SOURCES``)."""
    if name == "synthetic":
        return SyntheticSource(k_max, seed)
    if name == "trace":
        if not trace_path or not codec_paths:
            raise ValueError("the trace source needs trace_path and codec_paths")
        return TraceSource(trace_path, codec_paths)
    raise ValueError(f"frame source must be one of {SOURCES}, got {name!r}")
