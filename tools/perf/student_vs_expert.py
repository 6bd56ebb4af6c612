"""Which student fails? Validation episodes where one role follows its trained student and the
other the privileged expert (or both students), with the mean |command error| against the expert.

    .venv/bin/python tools/perf/student_vs_expert.py runs/phase1/round0 rear 3

Prints one line per episode: who drives, seed, (k_f, k_r), outcome, slots, mean |err| of the
front angular, rear linear and rear angular commands. Uses the light LiDAR preset, as phase 1.
"""

from __future__ import annotations

import sys

import numpy as np
import torch


def main(student_dir: str, student: str, episodes: int) -> None:
    from edge_service.policies import PolicySet, load_ppo
    from edge_service.strategies import FixedStrategy
    from simulator.expert import ExpertController
    from training.pair_loop import InProcessPair
    from ugvedge.config import ROLES, Settings

    if student not in (*ROLES, "both"):
        raise SystemExit(f"student must be front, rear or both, got {student!r}")
    torch.set_num_threads(1)
    s = Settings()
    pair = InProcessPair.from_artifacts(s, lidar_preset="light")
    pol = PolicySet(
        load_ppo("pi1", f"{student_dir}/pi1.zip"), load_ppo("pi2", f"{student_dir}/pi2.zip"), None
    )
    expert = ExpertController(pair.sim)
    for seed in list(s.seeds.range("validation"))[:episodes]:
        rng = np.random.default_rng(seed)
        kf, kr = (int(v) for v in rng.integers(s.codec.k_min, s.codec.k_max + 1, size=2))
        frames = pair.reset(seed, k_initial=(kf, kr))
        hold = FixedStrategy(kf, spec="hold")
        outcome, errs = None, []
        while outcome is None:
            ce = pair.expert_commands(frames, expert)
            cs = pair.edge_slot(frames, pol, hold).commands
            errs.append(
                [
                    cs["front"][1] - ce["front"][1],
                    cs["rear"][0] - ce["rear"][0],
                    cs["rear"][1] - ce["rear"][1],
                ]
            )
            cmd = {r: cs[r] if student in (r, "both") else ce[r] for r in ROLES}
            outcome = pair.apply(frames, cmd)
            if outcome is None:
                frames = pair.sense()
        e = np.abs(np.asarray(errs)).mean(axis=0)
        print(
            f"{student} seed {seed} k ({kf},{kr}) {outcome.reason} after {pair.world.slot} slots;"
            f" mean |err| w_front {e[0]:.3f} v_rear {e[1]:.3f} w_rear {e[2]:.3f}",
            flush=True,
        )
    pair.close()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else 3)
