"""`ugvedge bench codec`: per-frame cost of stage-2 compression and framing; round-trip error."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from ugvedge.codec import CodecError, LsaCodec, PrefixCodec, fit_codec
from ugvedge.frames import build_uplink_frame, decode_frame_latent, frame_bits, paper_bits
from ugvedge.payload import pack_payload, unpack_payload
from ugvedge.stats import quantiles
from ugvedge_cli.bench import app
from ugvedge_cli.common import fail, settings_from, write_json

SYNTHETIC_ROWS = 4096
SYNTHETIC_RANK = 16


def synthetic_lowrank_corpus(rows: int, dim: int, rank: int, seed: int) -> np.ndarray:
    """Latent-like rows in [0, 1]^dim: a sigmoid of a rank-``rank`` mixture plus small noise.
    Used only until real encoder latents exist; codec timing does not depend on the content."""
    rng = np.random.default_rng(seed)
    factors = rng.normal(size=(rows, rank))
    mixing = rng.normal(size=(rank, dim)) / np.sqrt(rank)
    noise = 0.05 * rng.normal(size=(rows, dim))
    return (1.0 / (1.0 + np.exp(-(factors @ mixing + noise)))).astype(np.float32)


def _load_corpus(path: Path, key: str | None) -> np.ndarray:
    if not path.is_file():
        fail(f"corpus file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            keys = list(data.keys())
            if key is None:
                if len(keys) == 1:
                    key = keys[0]
                elif "latents" in keys:
                    key = "latents"
                else:
                    fail(f"{path} holds {keys}; choose one with --corpus-key")
            if key not in keys:
                fail(f"{path} has no array {key!r} (has {keys})")
            return np.asarray(data[key], dtype=np.float32)
    except (OSError, ValueError) as exc:
        fail(f"cannot read corpus {path}: {exc}")


def _percentiles_us(fn: Callable[[], object], iters: int) -> dict[str, float]:
    for _ in range(min(200, iters)):  # warm-up
        fn()
    samples = np.empty(iters, dtype=np.float64)
    clock = time.perf_counter_ns
    for i in range(iters):
        t0 = clock()
        fn()
        samples[i] = clock() - t0
    return quantiles(samples, (0.5, 0.99), scale=1e-3)  # ns -> us


@app.command("codec")
def bench_codec(
    ctx: typer.Context,
    json_path: Annotated[
        str | None, typer.Option("--json", help="write the result JSON here ('-' = stdout)")
    ] = None,
    corpus_path: Annotated[
        Path | None,
        typer.Option("--corpus", help=".npz with an (N, 128) latent matrix; default: synthetic"),
    ] = None,
    corpus_key: Annotated[
        str | None, typer.Option("--corpus-key", help="array name in --corpus")
    ] = None,
    codec_id: Annotated[
        str | None, typer.Option("--codec", help="lsa or prefix (default: settings)")
    ] = None,
    k: Annotated[
        int | None, typer.Option("--k", help="components per frame (default: codec.k_max)")
    ] = None,
    iters: Annotated[
        int, typer.Option("--iters", min=10, help="timed calls per measurement")
    ] = 2000,
    seed: Annotated[int, typer.Option("--seed", help="seed of synthetic corpus and vectors")] = 0,
) -> None:
    """Time the codec, payload packing and frame checks; report round-trip error and frame size.

    One latent vector per call, as on the UGV and per frame at the edge.
    """
    s = settings_from(ctx)
    codec_id = codec_id or s.codec.codec
    k = s.codec.k_max if k is None else k
    dim = s.codec.latent_dim
    if corpus_path is not None:
        corpus = _load_corpus(corpus_path, corpus_key)
        corpus_label = str(corpus_path)
    else:
        corpus = synthetic_lowrank_corpus(SYNTHETIC_ROWS, dim, SYNTHETIC_RANK, seed)
        corpus_label = "synthetic-lowrank"
    if corpus.ndim != 2 or corpus.shape[1] != dim:
        fail(f"corpus must be (N, {dim}), got {corpus.shape}")
    if not s.codec.k_min <= k <= s.codec.k_max:
        fail(f"--k must be in {s.codec.k_min}..{s.codec.k_max}, got {k}")
    try:
        codec: LsaCodec | PrefixCodec = fit_codec(codec_id, corpus)
        lsa = codec if isinstance(codec, LsaCodec) else LsaCodec.fit(corpus)
    except CodecError as exc:
        fail(str(exc))

    rng = np.random.default_rng(seed + 1)
    x = corpus[int(rng.integers(len(corpus)))].copy()
    z = codec.encode(x, k)
    payload = pack_payload(z, s.codec.dtype)
    goal = (7.5, 0.3, -0.2)
    frame = build_uplink_frame(
        role="front", slot=123, latent_z=z, dtype=s.codec.dtype, goal=goal, episode_seed=0
    )
    rear = build_uplink_frame(
        role="rear", slot=123, latent_z=z, dtype=s.codec.dtype, goal=None, episode_seed=0
    )
    timings = {
        "encode": _percentiles_us(lambda: codec.encode(x, k), iters),
        "decode": _percentiles_us(lambda: codec.decode(z, k), iters),
        "encode_pack": _percentiles_us(
            lambda: pack_payload(codec.encode(x, k), s.codec.dtype), iters
        ),
        "unpack_decode": _percentiles_us(
            lambda: codec.decode(unpack_payload(payload, k, s.codec.dtype), k), iters
        ),
        "decode_frame": _percentiles_us(
            lambda: decode_frame_latent(frame, codec, s.codec.dtype, s.codec.k_min, s.codec.k_max),
            iters,
        ),
        "frame_bits": _percentiles_us(lambda: frame_bits(frame), iters),
    }

    sample = corpus[: min(len(corpus), 1024)]
    full = lsa.decode(lsa.encode(sample, dim), dim)
    rec = codec.decode(codec.encode(sample, k), k)
    rec16 = np.stack(
        [
            codec.decode(unpack_payload(pack_payload(zz, "float16"), k, "float16"), k)
            for zz in codec.encode(sample[:256], k)
        ]
    )
    rec32_256 = codec.decode(codec.encode(sample[:256], k), k)
    result: dict[str, Any] = {
        "benchmark": "codec",
        "codec": codec_id,
        "codec_version": codec.version,
        "k": k,
        "dtype": s.codec.dtype,
        "latent_dim": dim,
        "corpus": corpus_label,
        "corpus_size": int(len(corpus)),
        "iters": iters,
        "encode_us_p50": timings["encode"]["p50"],
        "decode_us_p50": timings["decode"]["p50"],
        "roundtrip_max_abs_err_k128": float(np.abs(full - sample).max()),
        "timings_us": timings,
        "reconstruction_rmse_at_k": float(np.sqrt(np.mean((rec - sample) ** 2))),
        "float16_vs_float32_max_abs_diff_at_k": float(np.abs(rec16 - rec32_256).max()),
        "explained_variance_at_k": float(codec.explained_variance_ratio()[k - 1]),
        "payload_bytes": len(payload),
        "frame_bits_front": frame_bits(frame),
        "frame_bits_rear": frame_bits(rear),
        "paper_bits": paper_bits(k, s.codec.dtype),
        "note": (
            "one latent vector per call, single process; timings are as measured on a shared "
            "machine and noisy. Codec speed depends only on shapes, not on the corpus content"
            + (
                "; the corpus is synthetic (no encoder latents yet), so the error and "
                "explained-variance figures describe that synthetic corpus only"
                if corpus_path is None
                else ""
            )
        ),
    }
    if json_path is None:
        for key in (
            "codec",
            "k",
            "corpus",
            "encode_us_p50",
            "decode_us_p50",
            "roundtrip_max_abs_err_k128",
            "frame_bits_front",
            "paper_bits",
        ):
            typer.echo(f"{key}: {result[key]}")
    else:
        write_json(result, json_path)
