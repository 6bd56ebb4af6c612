"""The ``sim`` frame source: real worlds and UGV client processes (the stack launcher starts
them with `ugvedge up`'s commands); their frames are counted into a ``LoadResult`` from the
stats JSON each `ugvedge ugv --json` process writes when it stops."""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

from ugv_client.loadgen.driver import LoadResult


def sim_result(stats_paths: Iterable[str | Path]) -> LoadResult:
    """The frames of stopped UGV processes: sent, answered (a round trip was timed), and the
    one in flight when a process was stopped (``awaiting_downlink``), which is not lost."""
    res = LoadResult()
    for path in stats_paths:
        p = Path(path)
        st = json.loads(p.read_text()) if p.exists() else {}
        rtts = [float(x) for x in st.get("rtt_s", [])]
        res.frames_sent += int(st.get("frames_sent", 0))
        res.frames_answered += len(rtts)
        res.frames_in_flight_at_stop += int(bool(st.get("awaiting_downlink")))
        res.rtt_s.extend(rtts)
    return res
