"""The committed generated protobuf code must equal a fresh run of scripts/gen_protos.sh."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
GENERATED = sorted(p.name for p in (ROOT / "ugvedge" / "v1").glob("*_pb2*.py*"))


def test_generated_code_is_fresh(tmp_path: Path) -> None:
    assert len(GENERATED) == 9, GENERATED  # {common,edge,world}_pb2{.py,.pyi,_grpc.py}
    subprocess.run(
        ["bash", str(ROOT / "scripts" / "gen_protos.sh"), str(tmp_path)],
        check=True,
        capture_output=True,
        env=dict(os.environ, PYTHON=sys.executable),
    )
    fresh = sorted(p.name for p in (tmp_path / "ugvedge" / "v1").iterdir())
    assert fresh == GENERATED, "regenerate: PYTHON=.venv/bin/python scripts/gen_protos.sh"
    stale = [
        name
        for name in GENERATED
        if (tmp_path / "ugvedge" / "v1" / name).read_bytes()
        != (ROOT / "ugvedge" / "v1" / name).read_bytes()
    ]
    assert not stale, f"stale: {stale}; run PYTHON=.venv/bin/python scripts/gen_protos.sh"
