"""Wall time and slots of whole in-process episodes (InProcessPair.run_episode, the shipped
pi1/pi2, fixed:20, light preset, levels channel, one torch thread, one ray thread).

It uses only APIs that exist on both sides of the slot-path speed work, so it can time an
older tree against the current one on the same machine, interleaved:

    git worktree add /tmp/old_tree <commit>
    (cd /tmp/old_tree && PYTHONPATH=$PWD /work/main/.venv/bin/python \
        /work/main/tools/perf/inprocess_slot_rate.py 200000,200001)
    PYTHONPATH=$PWD .venv/bin/python tools/perf/inprocess_slot_rate.py 200000,200001 [embree]

Prints one JSON list per run: seed, slots, wall_s, outcome.
"""

import json
import sys
import time

import torch


def main() -> None:
    torch.set_num_threads(1)
    from edge_service.strategies import parse_strategy
    from training.evaluate import load_policy_set
    from training.pair_loop import InProcessPair
    from ugvedge.config import load_settings

    backend = sys.argv[2] if len(sys.argv) > 2 else None
    over: dict = {"channel": {"mode": "levels"}, "sim": {"lidar_threads": 1}}
    if backend:
        over["sim"]["lidar_backend"] = backend
    s = load_settings(overrides=over)
    pair = InProcessPair.from_artifacts(s, lidar_preset="light")
    pol = load_policy_set(s, None, None, False)
    strat = parse_strategy("fixed:20", k_min=1, k_max=127)
    out = []
    for seed in [int(x) for x in sys.argv[1].split(",")]:
        t = time.perf_counter()
        st = pair.run_episode(seed, controller="policies", policies=pol, strategy=strat)
        wall = time.perf_counter() - t
        out.append(
            {"seed": seed, "slots": st.slots, "wall_s": wall, "success": st.success,
             "reason": st.reason}
        )  # fmt: skip
    print(json.dumps(out))


if __name__ == "__main__":
    main()
