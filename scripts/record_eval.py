"""Store the figures of finished `ugvedge eval` JSONs in the evaluated policies' manifest meta
(what `ugvedge eval --record` does at the end of a run). Usage: record_eval.py EVAL.json ..."""

from __future__ import annotations

import json
import sys

from ugvedge.config import load_settings
from ugvedge_cli.eval_pipeline import record_in_manifest

if __name__ == "__main__":
    settings = load_settings()
    for path in sys.argv[1:]:
        with open(path) as f:
            out = json.load(f)
        print(path, "->", record_in_manifest(settings, out) or "not a policies evaluation")
