"""Event-loop time the fleet publisher spends per turn building pair views (edge_service/fleet.py
builds at most 64 per turn, then yields): a real edge with stand-in models, N pairs created on
its loop, the median of 20 timings of one 64-view turn (pair_view + JSON), as docs/SCALING.md
cites it.

Usage: .venv/bin/python tools/perf/fleet_view_cost.py [PAIRS]
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from edge_service.background import EdgeInThread
from edge_service.fleet import _VIEWS_PER_TURN
from edge_service.loading import load_models
from edge_service.stand_in import build_stand_in_models
from ugvedge.config import load_settings


def main(pairs: int) -> None:
    d = Path(tempfile.mkdtemp(prefix="fleet-view-cost-"))
    build_stand_in_models(d / "models", load_settings(), seed=0, net_arch=[16])
    s = load_settings(
        overrides={
            "paths": {"models_dir": str(d / "models"), "db_path": str(d / "edge.sqlite3")},
            "service": {"edge_port": 0, "admin_port": 0, "host": "127.0.0.1"},
            "edge": {"admin_token": "fleet-view-cost-token-000"},
        }
    )
    codecs, policies = load_models(s)
    with EdgeInThread(s, codecs=codecs, policies=policies) as edge:

        def one_turn() -> list[float]:
            svc = edge.service
            for i in range(pairs):
                svc.pairs.pair(f"p{i}")
            states = list(svc.pairs.pairs.values())[:_VIEWS_PER_TURN]
            out = []
            for _ in range(20):
                t = time.perf_counter()
                [(p.pair_id, p.last_seen, json.dumps(svc.pair_view(p))) for p in states]
                out.append(time.perf_counter() - t)
            return out

        times = edge.call_soon(one_turn)
    med = statistics.median(times) * 1000
    turns = -(-pairs // _VIEWS_PER_TURN)
    print(f"{_VIEWS_PER_TURN} views per turn: median {med:.2f} ms; {pairs} pairs = {turns} turns")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 200)
