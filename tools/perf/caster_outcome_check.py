"""Episode outcomes of two ray casters on the same seeds, paired.

Reads two `ugvedge frontier` record files of one strategy (one JSON object per episode, one run
with `sim.lidar_backend=pybullet`, one with `embree`) and reports, on the seeds both ran: how
many episodes end identically (same outcome, same slot count), success of each with Wilson
intervals, the exact McNemar p value on success, and paired bootstrap intervals and p values of
the per-episode r3 per step and slot count. The casters differ by float rounding in a few rays
per scan, so a chaotic episode may diverge; the question is whether the outcomes differ
statistically.

    .venv/bin/python tools/perf/caster_outcome_check.py \
        docs/results/frontier/markov-light/drl.jsonl \
        docs/results/frontier/markov-light-embree/drl.jsonl [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ugvedge.stats import bootstrap_mean_ci, mcnemar_exact_p, paired_bootstrap_p, wilson_interval


def _records(path: Path) -> dict[int, dict]:
    out: dict[int, dict] = {}
    for line in path.read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            out[int(rec["seed"])] = rec
    return out


def compare(a: dict[int, dict], b: dict[int, dict]) -> dict:
    """Paired figures of b against a on their common seeds."""
    seeds = sorted(set(a) & set(b))
    if not seeds:
        raise ValueError("the two record files share no seed")
    sa = np.array([bool(a[s]["success"]) for s in seeds])
    sb = np.array([bool(b[s]["success"]) for s in seeds])
    same = sum(
        a[s]["reason"] == b[s]["reason"] and int(a[s]["slots"]) == int(b[s]["slots"]) for s in seeds
    )
    d_r3 = np.array([b[s]["r3_per_step"] - a[s]["r3_per_step"] for s in seeds])
    d_slots = np.array([float(b[s]["slots"]) - float(a[s]["slots"]) for s in seeds])
    n = len(seeds)
    only_a, only_b = int(np.sum(sa & ~sb)), int(np.sum(~sa & sb))
    return {
        "seeds": n,
        "identical_outcome_and_slots": int(same),
        "same_outcome": int(sum(a[s]["reason"] == b[s]["reason"] for s in seeds)),
        "success_a": int(sa.sum()),
        "success_b": int(sb.sum()),
        "ci95_a": wilson_interval(int(sa.sum()), n),
        "ci95_b": wilson_interval(int(sb.sum()), n),
        "only_a_succeeded": only_a,
        "only_b_succeeded": only_b,
        "mcnemar_p": mcnemar_exact_p(only_b, only_a),
        "r3_diff_mean": float(d_r3.mean()),
        "r3_diff_ci95": bootstrap_mean_ci(d_r3),
        "r3_p": paired_bootstrap_p(d_r3),
        "slots_diff_mean": float(d_slots.mean()),
        "slots_diff_ci95": bootstrap_mean_ci(d_slots),
        "slots_p": paired_bootstrap_p(d_slots),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("a", type=Path, help="records of the reference caster (pybullet)")
    ap.add_argument("b", type=Path, help="records of the other caster (embree)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args()
    try:
        res = compare(_records(args.a), _records(args.b))
    except (OSError, ValueError, KeyError) as exc:
        print(f"caster_outcome_check: {exc}", file=sys.stderr)
        return 2
    res = {"a": str(args.a), "b": str(args.b), **res}
    text = json.dumps(res, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
