"""freeze_startup_heap: the startup heap leaves the collector's generations (own process)."""

from __future__ import annotations

import json
import subprocess
import sys


def test_freeze_moves_the_startup_heap_out_of_the_collector() -> None:
    code = (
        "import gc, json; import numpy;"
        "from ugvedge.gc_tuning import freeze_startup_heap;"
        "before = gc.get_freeze_count(); info = freeze_startup_heap();"
        "print(json.dumps([before, info['frozen_objects'], len(gc.get_objects(generation=2))]))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    before, frozen, gen2 = json.loads(out.stdout.strip().splitlines()[-1])
    assert before == 0 and frozen > 10_000  # numpy + ugvedge alone are tens of thousands
    assert gen2 < frozen / 100  # next to nothing left for a full collection to walk
