"""`ugvedge bench codec` writes the JSON other tools read, on synthetic or a given corpus."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from ugvedge_cli.main import app

KEYS = {
    "encode_us_p50",
    "decode_us_p50",
    "roundtrip_max_abs_err_k128",
    "k",
    "corpus",
    "corpus_size",
    "frame_bits_front",
    "paper_bits",
}


def test_bench_codec_synthetic_to_file(tmp_path: Path) -> None:
    out = tmp_path / "codec.json"
    res = CliRunner().invoke(app, ["bench", "codec", "--iters", "20", "--json", str(out)])
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    assert data.keys() >= KEYS
    assert data["corpus"] == "synthetic-lowrank" and "synthetic" in data["note"]
    assert data["roundtrip_max_abs_err_k128"] < 1e-5
    assert data["k"] == 127 and data["paper_bits"] == 4064
    assert data["encode_us_p50"] > 0 and data["decode_us_p50"] > 0


def test_bench_codec_given_corpus_and_errors(tmp_path: Path) -> None:
    corpus = tmp_path / "latents.npz"
    np.savez(corpus, latents=np.random.default_rng(0).random((300, 128)).astype(np.float32))
    res = CliRunner().invoke(
        app,
        [
            "bench",
            "codec",
            "--iters",
            "20",
            "--corpus",
            str(corpus),
            "--codec",
            "prefix",
            "--k",
            "19",
            "--json",
            "-",
        ],
    )
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["corpus"] == str(corpus) and data["corpus_size"] == 300 and data["k"] == 19
    assert data["codec"] == "prefix"
    bad = CliRunner().invoke(app, ["bench", "codec", "--k", "128", "--json", "-"])
    assert bad.exit_code == 2 and "--k must be in 1..127" in bad.output
    missing = CliRunner().invoke(app, ["bench", "codec", "--corpus", str(tmp_path / "no.npz")])
    assert missing.exit_code == 2 and "not found" in missing.output
