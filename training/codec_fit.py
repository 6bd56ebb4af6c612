"""Stage-2 bases: fit ``LsaCodec`` (and ``PrefixCodec`` for comparison) per role on latents of
held-out rollouts, save and register them, write the latent traces and the k-curves.

Data (all validation seeds, disjoint from the pre-training data and its validation episodes):

* corpus: ``pretrain.codec_episodes`` noisy-expert rollouts (same noise model as pre-training)
  from validation seed index ``codec_seed_offset``, a scan pair every ``record_every`` slots,
  encoded by the trained, hash-verified encoders;
* traces: ``codec_trace_episodes`` clean expert rollouts from ``trace_seed_offset``, EVERY slot:
  front/rear latents + the front's goal vector per slot (``models/latent_traces.npz``, replayed
  by the load test). They are never part of the fit, so they are the codecs' test set.

Metrics per codec and role for k = 1..127: explained-variance ratio of the corpus (cumulative)
and reconstruction MSE ``mean((x - decode(encode(x, k), k))^2)`` on the corpus and on the traces.
Both codecs keep exact k-term projections, so for all k at once the MSE is the mean of the
squared coefficients not sent (LSA: along V; prefix: coordinates past k, minus the mean).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from training.scan_dataset import EpisodeRecord, collect, read_shard, run_episode, write_shard
from ugv_client.loadgen.sources import TRACE_FORMAT
from ugvedge.codec import LsaCodec, PrefixCodec
from ugvedge.config import ROLES, Settings

log = logging.getLogger(__name__)

REPORT_K = (1, 19, 22, 64, 127)


def reconstruction_mse_curve(codec: LsaCodec | PrefixCodec, x: np.ndarray) -> np.ndarray:
    """MSE per element of reconstructing ``x`` (N, d) from k = 1..d components, shape (d,)."""
    a = np.asarray(x, dtype=np.float64)
    centred = a - codec.mean.astype(np.float64)
    coeff = centred @ codec.basis.astype(np.float64) if isinstance(codec, LsaCodec) else centred
    sq = (coeff**2).mean(axis=0)  # energy per component
    tail = np.cumsum(sq[::-1])[::-1]  # tail[j] = sum of components j.. (0-based)
    d = a.shape[1]
    left_out = np.concatenate([tail[1:], [0.0]])  # after sending k = j + 1 components
    return left_out / d


def encode_records(
    encoders: dict[str, Any], records: list[EpisodeRecord], batch: int = 1
) -> dict[str, np.ndarray]:
    """Latents (N, d) per role of every preprocessed cloud in ``records`` (in order). One
    cloud per call by default, as on board: batched FPS thrashes the CPU cache (see
    training/encoder_pretrain.py ``cached_groups``) and the latents are the same either way."""
    import torch

    out: dict[str, np.ndarray] = {}
    for role in ROLES:
        clouds = [c for rec in records for c in rec.clouds[role]]
        parts = []
        for lo in range(0, len(clouds), batch):
            parts.append(
                encoders[role].encode_clouds(
                    [torch.from_numpy(np.ascontiguousarray(c)) for c in clouds[lo : lo + batch]]
                )
            )
        dim = encoders[role].latent_dim
        out[role] = np.concatenate(parts) if parts else np.zeros((0, dim), np.float32)
    return out


def trace_records(
    settings: Settings, root: Path, n: int, offset: int, *, progress: Any = None
) -> list[EpisodeRecord]:
    """Clean expert rollouts recorded every slot (cached as shards under ``root``)."""
    seeds = list(settings.seeds.range("validation"))[offset : offset + n]
    if len(seeds) < n:
        raise ValueError(f"validation seeds hold fewer than {offset + n} seeds")
    recs = []
    for seed in seeds:
        path = root / "traces" / f"seed_{seed:06d}.npz"
        rec = None
        if path.is_file():
            try:
                rec = read_shard(path)
            except ValueError:
                rec = None
        if rec is None:
            rec = run_episode(settings, seed, "validation", noise=False, record_every=1)
            write_shard(rec, path)
        recs.append(rec)
        if progress:
            progress(1)
    return recs


def _curves(codec: LsaCodec | PrefixCodec, corpus: np.ndarray, traces: np.ndarray | None) -> dict:
    ev = codec.explained_variance_ratio()
    mse_c = reconstruction_mse_curve(codec, corpus)
    mse_t = reconstruction_mse_curve(codec, traces) if traces is not None and len(traces) else None
    return {"ev": ev, "mse_corpus": mse_c, "mse_traces": mse_t}


def _at_k(curve: np.ndarray | None, digits: int = 6) -> dict[str, float] | None:
    if curve is None:
        return None
    return {str(k): round(float(curve[k - 1]), digits) for k in REPORT_K if k <= len(curve)}


def plot_curves(curves: dict[str, dict[str, dict]], docs_dir: Path) -> tuple[Path, Path]:
    """docs/codec_explained_variance.png and docs/codec_reconstruction_mse.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    docs_dir.mkdir(parents=True, exist_ok=True)
    colors = {"front": "tab:blue", "rear": "tab:orange"}
    styles = {"lsa": "-", "prefix": "--"}
    ks = np.arange(1, 129)

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for role in ROLES:
        for cid in ("lsa", "prefix"):
            ev = curves[role][cid]["ev"]
            ax.plot(ks[: len(ev)], ev, styles[cid], color=colors[role], label=f"{cid} {role}")
    for k in (19, 22):
        ax.axvline(k, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("k (components sent)")
    ax.set_ylabel("explained variance ratio (cumulative)")
    ax.set_title("Latent corpus variance kept by k components (held-out rollouts)")
    ax.set_ylim(0, 1.01)
    ax.grid(alpha=0.3)
    ax.legend()
    ev_path = docs_dir / "codec_explained_variance.png"
    fig.tight_layout()
    fig.savefig(ev_path, dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for role in ROLES:
        for cid in ("lsa", "prefix"):
            c = curves[role][cid]
            held = c["mse_traces"] if c["mse_traces"] is not None else c["mse_corpus"]
            ax.semilogy(
                ks[:127],
                np.maximum(held[:127], 1e-12),
                styles[cid],
                color=colors[role],
                label=f"{cid} {role}",
            )
    for k in (19, 22):
        ax.axvline(k, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("k (components sent)")
    ax.set_ylabel("reconstruction MSE per latent entry")
    ax.set_title("Latent reconstruction error vs k (held-out latent traces)")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    mse_path = docs_dir / "codec_reconstruction_mse.png"
    fig.tight_layout()
    fig.savefig(mse_path, dpi=120)
    plt.close(fig)
    return ev_path, mse_path


def save_traces(
    path: Path, records: list[EpisodeRecord], latents: dict[str, np.ndarray], meta: dict[str, Any]
) -> Path:
    """models/latent_traces.npz: per slot front/rear latents, goal vector, slot, seed, episode."""
    episode = (
        np.concatenate([np.full(r.samples, i, dtype=np.int32) for i, r in enumerate(records)])
        if records
        else np.zeros(0, np.int32)
    )
    arrays = {
        "format": np.array(TRACE_FORMAT),
        "front": latents["front"].astype(np.float32),
        "rear": latents["rear"].astype(np.float32),
        "goal": np.concatenate([r.goal for r in records]).astype(np.float32),
        "slot": np.concatenate([r.slots for r in records]).astype(np.int32),
        "sim_time_s": np.concatenate([r.sim_time_s for r in records]).astype(np.float32),
        "seed": np.concatenate([np.full(r.samples, r.seed, np.int64) for r in records]),
        "episode": episode,
        "episode_seed": np.array([r.seed for r in records], dtype=np.int64),
        "episode_outcome": np.array([r.outcome for r in records]),
        "meta": np.array(json.dumps(meta)),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)  # type: ignore[arg-type]
    tmp.replace(path)
    return path


def fit_codecs(
    settings: Settings,
    *,
    run_dir: Path,
    models_dir: Path,
    docs_dir: Path,
    command: str,
    episodes: int | None = None,
    trace_episodes: int | None = None,
    register: bool = True,
    show_progress: bool = True,
) -> dict[str, Any]:
    """The whole of `ugvedge train codec`; returns a summary (also runs/codec/summary.json)."""
    import torch

    from training.encoder_pretrain import dataset_fingerprint, dump_json, progress_bar
    from ugv_client.artifacts_loader import encoder_artifact_name, load_encoder
    from ugvedge.artifacts import ArtifactStore, codec_artifact_name

    pt = settings.pretrain
    torch.set_num_threads(pt.torch_threads)
    n_corpus = episodes or pt.codec_episodes
    n_traces = pt.codec_trace_episodes if trace_episodes is None else trace_episodes
    store = ArtifactStore(models_dir)
    encoders = {role: load_encoder(settings, role, models_dir=models_dir) for role in ROLES}
    enc_sha = {role: store.entry(encoder_artifact_name(role))["sha256"] for role in ROLES}
    root = run_dir / f"codec_data_{dataset_fingerprint(settings)}"

    t0 = time.perf_counter()
    bar = progress_bar(total=n_corpus, desc="corpus rollouts", unit="ep", disable=not show_progress)
    paths = collect(
        settings,
        root,
        "validation",
        n_corpus,
        offset=pt.codec_seed_offset,
        progress=lambda _r: bar.update(1),
    )
    bar.close()
    corpus_recs = [read_shard(p) for p in paths]
    bar = progress_bar(total=n_traces, desc="trace rollouts", unit="ep", disable=not show_progress)
    traces = trace_records(settings, root, n_traces, pt.trace_seed_offset, progress=bar.update)
    bar.close()
    data_wall = time.perf_counter() - t0

    t1 = time.perf_counter()
    torch.set_num_threads(settings.encoder.torch_threads)  # the on-board setting
    corpus = encode_records(encoders, corpus_recs)
    trace_lat = encode_records(encoders, traces) if traces else None
    encode_wall = time.perf_counter() - t1

    seeds = [r.seed for r in corpus_recs]
    summary: dict[str, Any] = {
        "command": command,
        "corpus": {
            "episodes": len(corpus_recs),
            "seeds": [min(seeds), max(seeds)],
            "samples_per_role": int(len(corpus["front"])),
            "record_every_slots": pt.record_every,
        },
        "traces": {
            "episodes": len(traces),
            "seeds": [r.seed for r in traces],
            "slots": int(sum(r.samples for r in traces)),
            "outcomes": [r.outcome for r in traces],
        },
        "wall_s": {"rollouts": round(data_wall, 1), "encode": round(encode_wall, 1)},
        "encoder_sha256": enc_sha,
        "codecs": {},
    }
    curves: dict[str, dict[str, dict]] = {}
    for role in ROLES:
        curves[role] = {}
        held = trace_lat[role] if trace_lat is not None else None
        for cls in (LsaCodec, PrefixCodec):
            codec = cls.fit(corpus[role])
            c = _curves(codec, corpus[role], held)
            curves[role][cls.codec_id] = c
            name = codec_artifact_name(settings, role, cls.codec_id)
            path = codec.save(models_dir / f"{name}.npz")
            meta = {
                "role": role,
                "codec_id": cls.codec_id,
                "version": codec.version,
                "command": command,
                "corpus": {**summary["corpus"], "encoder_sha256": enc_sha[role]},
                "explained_variance_at_k": _at_k(c["ev"], 5),
                "reconstruction_mse_at_k": {
                    "corpus": _at_k(c["mse_corpus"], 8),
                    "held_out_traces": _at_k(c["mse_traces"], 8),
                },
            }
            if register:
                store.register(name, path, kind="codec", meta=meta)
            summary["codecs"][name] = {
                k: meta[k]
                for k in ("version", "explained_variance_at_k", "reconstruction_mse_at_k")
            }
    if traces and trace_lat is not None:
        tmeta = {
            "encoder_sha256": enc_sha,
            "codec_versions": {n: v["version"] for n, v in summary["codecs"].items()},
            "seeds": [r.seed for r in traces],
            "lidar_preset": pt.lidar_preset,
            "controller": "ExpertController (privileged, no noise, no latency)",
            "command": command,
        }
        tpath = save_traces(models_dir / "latent_traces.npz", traces, trace_lat, tmeta)
        if register:
            store.register(
                "latent_traces",
                tpath,
                kind="latent_traces",
                meta={
                    **tmeta,
                    "slots": summary["traces"]["slots"],
                    "outcomes": summary["traces"]["outcomes"],
                    "arrays": "front (T,128), rear (T,128) float32 latents; goal (T,3); slot,"
                    " sim_time_s,"
                    " seed, episode (T,); episode_seed, episode_outcome (E,)",
                },
            )
        summary["traces"]["path"] = str(tpath)
        summary["traces"]["bytes"] = tpath.stat().st_size
    ev_png, mse_png = plot_curves(curves, docs_dir)
    summary["plots"] = [str(ev_png), str(mse_png)]
    dump_json(run_dir / "summary.json", summary)
    return summary
