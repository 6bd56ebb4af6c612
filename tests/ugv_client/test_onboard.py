"""OnboardStack: the one per-slot UGV step (scan -> latent -> LSA k -> frame)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ugv_client.encoder import OnboardEncoder
from ugv_client.loadgen import LatentTrace, TraceError
from ugv_client.onboard import CodecMismatchError, OnboardStack
from ugvedge.artifacts import ArtifactStore
from ugvedge.codec import load_codec
from ugvedge.config import load_settings
from ugvedge.frames import decode_frame_latent, frame_bits, frame_goal, frame_position

SCANS = Path(__file__).resolve().parents[2] / "models" / "sample_scans.npz"


@pytest.fixture(scope="module")
def scan() -> np.ndarray:
    """A real LiDAR scan recorded from an expert rollout (models/sample_scans.npz)."""
    with np.load(SCANS) as z:
        key = next(k for k in z.files if z[k].ndim == 2 and z[k].shape[1] == 3)
        return z[key].astype(np.float32)


def _stack(models: Path, role: str) -> OnboardStack:
    s = load_settings()
    codec = load_codec(ArtifactStore(models).path(f"codec_lsa_{role}"))
    return OnboardStack(role, OnboardEncoder.untrained(s, role), codec)


def test_step_builds_a_frame_the_edge_decodes(stand_in_models: Path, scan: np.ndarray) -> None:
    stack = _stack(stand_in_models, "front")
    goal = (5.0, 0.2, -0.1)
    kw = dict(slot=4, goal=goal, episode_seed=7, position_xy=(3.5, -1.0))
    step = stack.step(scan, k=9, **kw)
    x = stack.latent(scan)
    assert np.array_equal(step.latent, x)
    assert step.frame.k == 9 and step.frame.slot == 4
    assert step.frame.emulation.episode_seed == 7
    assert frame_position(step.frame) == (3.5, -1.0)
    decoded = decode_frame_latent(step.frame, stack.codec, stack.dtype, 1, 127)
    expected = stack.codec.decode(stack.codec.encode(x, 9), 9)
    np.testing.assert_allclose(decoded, expected, atol=1e-6)
    assert frame_goal(step.frame, "front") == pytest.approx(goal)
    b = stack.binding("t" * 32, "p")  # the session fields travel once, with the stream
    assert (b.role, b.codec_id, b.codec_version, b.dtype) == (
        "front",
        stack.codec.codec_id,
        stack.codec.version,
        stack.dtype,
    )
    # more components -> more bits on the uplink
    big = stack.frame(x, k=100, **kw)
    assert len(big.payload) - len(step.frame.payload) == 91 * 4
    assert frame_bits(big) - frame_bits(step.frame) >= 91 * 32


def test_rear_sends_no_goal_and_codec_mismatch_is_refused(stand_in_models: Path) -> None:
    stack = _stack(stand_in_models, "rear")
    x = np.full(128, 0.5, np.float32)
    f = stack.frame(x, k=3, slot=0, goal=(1, 2, 3), episode_seed=0)
    assert len(f.goal) == 0
    stack.check_codec("lsa", stack.codec.version)
    with pytest.raises(CodecMismatchError, match="ship the same models"):
        stack.check_codec("lsa", "0" * 16)
    with pytest.raises(ValueError, match="encoder is the"):
        OnboardStack("front", stack.encoder, stack.codec)


def test_trace_format_is_checked(tmp_path: Path) -> None:
    with pytest.raises(TraceError, match="not found"):
        LatentTrace.load(tmp_path / "none.npz")
    bad = tmp_path / "bad.npz"
    np.savez(bad, front=np.zeros((2, 128)))
    with pytest.raises(TraceError, match="not a"):
        LatentTrace.load(bad)
