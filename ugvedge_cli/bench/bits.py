"""`ugvedge bench bits`: bits per slot per UGV for what a user could send instead of our latent.

On real recorded simulator scans (``models/sample_scans.npz``, hash-checked when it is the
registered artifact), per scan and role:

* raw: the scan as float32 x, y, z (N x 3 x 32 bits, N = points actually returned); the paper's
  nominal raw size (20,000 x 3 x 32) is reported beside it as the ratio denominator of DESIGN.md;
* zstd (lossless) at a few levels on those float32 bytes;
* Draco (DracoPy) point-cloud coding at a few quantization bit depths, point order preserved
  (which is also the smaller encoding here); lossy: the max point displacement is reported;
* the 128-d latent of the trained encoder (float32 / float16);
* the trained LSA codec's k components for k in 1, 19, 22, 64, 127: payload bits (n_b * k, the
  paper's count) and the real serialized ``UplinkFrame`` bits (``ugvedge.frames.frame_bits``:
  slot, k, payload, and the goal vector on the front's frames).

Ratios are bits / raw bits of the same scan (and / the nominal 20,000-point scan).

Frame overhead: ``overhead_bytes_front`` / ``overhead_bytes_rear`` are the most bytes a frame
spends on anything but its k values, over the reported k and every slot of an episode (the
slot's varint grows with it). Beside them, ``per_frame_session_overhead_bytes_*``: the same for
a layout that repeats the session in every frame (token, pair id, role, codec id and version,
dtype, a double scan time, the goal as a message), computed from protobuf's wire format: what
binding the session once per stream saves.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from ugvedge.config import ROLES
from ugvedge_cli.bench import app
from ugvedge_cli.common import fail, settings_from, write_json

REPORT_K = (1, 19, 22, 64, 127)
ZSTD_LEVELS = (3, 19)
DRACO_QBITS = (11, 14)
DRACO_LEVEL = 7
NOMINAL_POINTS = 20_000


def _load_scans(path: Path) -> list[tuple[str, str, np.ndarray]]:
    """[(key, role, scan)] from a recorded .npz (arrays named front_i / rear_i or front / rear)."""
    if not path.is_file():
        fail(
            f"recorded scans not found: {path} (record them with "
            "`.venv/bin/python scripts/record_scans.py`, or pass --scans PATH)"
        )
    try:
        with np.load(path, allow_pickle=False) as z:
            out = []
            for key in z.files:
                role = key.split("_", 1)[0]
                if role in ROLES and (key == role or key[len(role) + 1 :].isdigit()):
                    arr = np.asarray(z[key])
                    if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0:
                        fail(f"{path}[{key!r}] is not a non-empty (N, 3) point array")
                    out.append((key, role, arr.astype(np.float32, copy=False)))
    except (OSError, ValueError) as exc:
        fail(f"cannot read recorded scans {path}: {exc}")
    if not out:
        fail(f"{path} holds no front_*/rear_* scans")
    return out


@app.command("bits")
def bench_bits(
    ctx: typer.Context,
    json_path: Annotated[
        str | None, typer.Option("--json", help="write the result JSON here ('-' = stdout)")
    ] = None,
    scans_path: Annotated[
        Path | None,
        typer.Option(
            "--scans", help="recorded scans .npz (default: <models_dir>/sample_scans.npz)"
        ),
    ] = None,
    markdown: Annotated[
        bool, typer.Option("--markdown/--no-markdown", help="print the markdown table")
    ] = True,
) -> None:
    """Bits per slot per UGV: raw scan, zstd, Draco, 128-d latent, LSA latent at several k."""
    import DracoPy
    import torch
    import zstandard

    from ugv_client.artifacts_loader import ModelArtifactError, load_encoder, load_role_codec
    from ugvedge.artifacts import ArtifactError, ArtifactStore
    from ugvedge.frames import build_uplink_frame, frame_bits, paper_bits

    settings = settings_from(ctx)
    torch.set_num_threads(settings.encoder.torch_threads)
    models_dir = Path(settings.paths.models_dir)
    store = ArtifactStore(models_dir)
    if scans_path is None:
        default = models_dir / "sample_scans.npz"
        try:
            path = store.path("sample_scans") if store.has("sample_scans") else default
        except ArtifactError as exc:
            fail(str(exc))
        source = f"{path} (registered artifact)" if store.has("sample_scans") else str(path)
    else:
        path, source = scans_path, str(scans_path)
    scans = _load_scans(Path(path))
    try:
        encoders = {r: load_encoder(settings, r) for r in ROLES}
        codecs = {r: load_role_codec(settings, r, codec_id="lsa") for r in ROLES}
    except ModelArtifactError as exc:
        fail(str(exc))

    rows: dict[str, dict[str, list[float]]] = {}
    extra: dict[str, list[float]] = {}

    def add(name: str, role: str, bits: float) -> None:
        rows.setdefault(name, {r: [] for r in ROLES})[role].append(float(bits))

    raw_bits: dict[str, list[float]] = {r: [] for r in ROLES}
    for _key, role, scan in scans:
        raw = scan.astype("<f4").tobytes()
        raw_bits[role].append(len(raw) * 8)
        add("raw float32 (N x 3 x 32)", role, len(raw) * 8)
        for lvl in ZSTD_LEVELS:
            comp = zstandard.ZstdCompressor(level=lvl).compress(raw)
            add(f"zstd level {lvl} (lossless)", role, len(comp) * 8)
        for q in DRACO_QBITS:
            enc = DracoPy.encode(
                scan, quantization_bits=q, compression_level=DRACO_LEVEL, preserve_order=True
            )
            dec = np.asarray(DracoPy.decode(enc).points, dtype=np.float32)
            name = f"Draco {q}-bit quantization (lossy)"
            add(name, role, len(enc) * 8)
            extra.setdefault(name, []).append(float(np.linalg.norm(dec - scan, axis=1).max()))
        x = encoders[role].encode(scan)
        add("latent x, 128 x float32", role, 128 * 32)
        add("latent x, 128 x float16", role, 128 * 16)
        goal = (5.0, 0.1, -0.2) if role == "front" else None
        for k in REPORT_K:
            z = codecs[role].encode(x, k)
            for dtype in ("float32", "float16"):
                frame = build_uplink_frame(
                    role=role, slot=123, latent_z=z, dtype=dtype, goal=goal, episode_seed=0
                )
                add(f"LSA k={k} {dtype} payload (n_b*k)", role, paper_bits(k, dtype))
                add(f"LSA k={k} {dtype} UplinkFrame", role, frame_bits(frame))

    raw_mean = {r: float(np.mean(raw_bits[r])) for r in ROLES if raw_bits[r]}
    nominal = NOMINAL_POINTS * 3 * 32
    table = []
    for name, per_role in rows.items():
        entry: dict[str, Any] = {"method": name}
        for r in ROLES:
            if per_role[r]:
                mean = float(np.mean(per_role[r]))
                entry[f"bits_{r}"] = round(mean, 1)
                entry[f"ratio_vs_raw_{r}"] = round(mean / raw_mean[r], 6)
        both = [b for r in ROLES for b in per_role[r]]
        entry["bits_mean"] = round(float(np.mean(both)), 1)
        entry["ratio_vs_raw"] = round(
            float(np.mean([b / raw_mean[r] for r in ROLES for b in per_role[r]])), 6
        )
        entry["ratio_vs_nominal_20k"] = round(entry["bits_mean"] / nominal, 6)
        if name in extra:
            entry["max_point_error_m"] = round(float(np.max(extra[name])), 5)
        table.append(entry)
    result = {
        "scan_source": source,
        "scans": {r: sum(1 for _k, rr, _s in scans if rr == r) for r in ROLES},
        "points_mean": {r: round(raw_mean[r] / 96.0, 1) for r in raw_mean},
        "nominal_raw_bits": nominal,
        "encoder_sha256": {r: store.entry(f"encoder_{r}")["sha256"][:16] for r in ROLES},
        "codec_versions": {r: codecs[r].version for r in ROLES},
        "frame_notes": "UplinkFrame bits = len(SerializeToString()) * 8 without the channel stamp"
        " and emulation bookkeeping; the session is bound per stream (metadata); front frames"
        " carry the 3-float goal vector, rear frames none",
        **frame_overheads(settings.sim.max_slots, {r: codecs[r].version for r in ROLES}),
        "zstd_levels": list(ZSTD_LEVELS),
        "draco": {"quantization_bits": list(DRACO_QBITS), "compression_level": DRACO_LEVEL},
        "rows": table,
    }
    write_json(result, json_path)
    if markdown and json_path != "-":
        typer.echo(markdown_table(table))


def markdown_table(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| method | bits front | bits rear | ratio vs raw | ratio vs 20k-pt raw | note |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        note = f"max err {r['max_point_error_m'] * 100:.2f} cm" if "max_point_error_m" in r else ""
        lines.append(
            f"| {r['method']} | {r.get('bits_front', float('nan')):,.0f} | "
            f"{r.get('bits_rear', float('nan')):,.0f} | {r['ratio_vs_raw']:.5f} | "
            f"{r['ratio_vs_nominal_20k']:.5f} | {note} |"
        )
    return "\n".join(lines)


def frame_overheads(max_slots: int, codec_versions: dict[str, str]) -> dict[str, Any]:
    """Non-payload bytes per frame, worst case over ``REPORT_K`` x float32/float16 and slots
    0..max_slots-1, for the frame as sent and for a per-frame-session layout (module doc)."""
    from ugvedge.frames import frame_bits_for_k
    from ugvedge.payload import BITS_PER_VALUE

    slots = (0, max_slots - 1)
    out: dict[str, Any] = {}
    for role in ROLES:
        lean = legacy = 0
        for k in REPORT_K:
            for dtype, bits in BITS_PER_VALUE.items():
                payload = k * bits // 8
                for slot in slots:
                    lean = max(lean, frame_bits_for_k(role, k, dtype, slot) // 8 - payload)
                    legacy = max(
                        legacy,
                        per_frame_session_bytes(role, k, payload, slot, codec_versions[role])
                        - payload,
                    )
        out[f"overhead_bytes_{role}"] = lean
        out[f"per_frame_session_overhead_bytes_{role}"] = legacy
    out["overhead_slots"] = list(slots)
    return out


def _varint_len(n: int) -> int:
    length = 1
    while n >= 0x80:
        n >>= 7
        length += 1
    return length


def _field(payload_len: int) -> int:
    """Bytes of a length-delimited field with a one-byte tag."""
    return 1 + _varint_len(payload_len) + payload_len


def per_frame_session_bytes(
    role: str, k: int, payload: int, slot: int, codec_version: str, pair_id: str = "pair-0000"
) -> int:
    """Serialized bytes of a frame that repeats the session in every frame: token (32 chars),
    pair id, role enum, slot, k, payload, dtype enum, codec id ("lsa") and version, the goal as
    a message of three floats (front), and a double scan time."""
    size = _field(32) + _field(len(pair_id)) + 2  # token, pair id, role
    size += (1 + _varint_len(slot) if slot else 0) + 1 + _varint_len(k)
    size += _field(payload) + 2 + _field(3) + _field(len(codec_version))  # dtype, codec
    if role == "front":
        size += _field(3 * 5)  # GoalVector: three float fields, tag + 4 bytes each
    return size + 9  # scan_time_s: tag + fixed64
