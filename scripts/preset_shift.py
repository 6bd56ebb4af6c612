"""How far the light LiDAR preset moves the latents of encoders pre-trained on paper-preset scans.

    .venv/bin/python scripts/preset_shift.py [SEEDS]

Two worlds on the same validation layout, driven identically by the expert; every 6th slot both
UGVs scan in each world (paper and light preset) and the trained encoders encode the scans.
Prints the mean squared latent distance paper vs light as a fraction of the paper latents' total
variance (the share of the latent "signal" the preset change moves).
"""

from __future__ import annotations

import sys

import numpy as np
import torch


def main(n_seeds: int = 3) -> None:
    from simulator.expert import ExpertController
    from simulator.quiet import quiet_stdout
    from simulator.world import WarehouseWorld
    from ugv_client.artifacts_loader import load_encoder
    from ugvedge.config import ROLES, Settings

    torch.set_num_threads(1)
    s = Settings()
    encs = {r: load_encoder(s, r) for r in ROLES}
    presets = ("paper", "light")
    with quiet_stdout():
        worlds = {p: WarehouseWorld(s.sim.model_copy(update={"lidar_preset": p})) for p in presets}
    lat: dict[str, dict[str, list]] = {r: {p: [] for p in presets} for r in ROLES}
    for seed in list(s.seeds.range("validation"))[50 : 50 + n_seeds]:
        experts = {}
        for p, w in worlds.items():
            with quiet_stdout():
                w.reset(seed)
            experts[p] = ExpertController(s.sim)
        for slot in range(120):
            for p, w in worlds.items():
                if slot % 6 == 0:
                    for r in ROLES:
                        lat[r][p].append(encs[r].encode(w.scan(r)))
                cmd = experts[p].act(w.state())
                for r in ROLES:
                    w.set_command(r, *cmd[r], w.sim_time)
                w.step_slot()
            if any(w.outcome() is not None for w in worlds.values()):
                break
    for r in ROLES:
        a, b = np.asarray(lat[r]["paper"]), np.asarray(lat[r]["light"])
        d2 = float(((a - b) ** 2).sum(axis=1).mean())
        var = float(a.var(axis=0).sum())
        print(
            f"{r}: {len(a)} scan pairs, mean |x_paper - x_light|^2 {d2:.4f}, total variance "
            f"{var:.4f}, ratio {d2 / var:.4f}"
        )
    for w in worlds.values():
        w.close()


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 3)
