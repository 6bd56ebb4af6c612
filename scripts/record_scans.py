"""Record real LiDAR scans from expert rollouts into models/sample_scans.npz.

Other parts need real scans (never random points): the encoder benchmark times a real
20,000-ray scan, and tests want realistic point clouds. This rolls the privileged expert out on
evaluation seeds (no latency) at the paper preset and keeps the front and rear scans of a few
slots along the route.

File layout (np.load(path)): for i in range(len(z["slot"])):
    z[f"front_{i}"], z[f"rear_{i}"]  (N, 3) float32, robot frame (x fwd, y left, z up)
    z["seed"][i], z["slot"][i], z["sim_time_s"][i], z["goal"][i] (front goal vector, 3 float32)
plus z["preset"], z["rays"], z["frame"].

Usage: .venv/bin/python scripts/record_scans.py [--seeds 2] [--slots 0,60,120,180] [--out PATH]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from simulator.quiet import quiet_stdout  # noqa: E402
from ugvedge.artifacts import ArtifactStore  # noqa: E402
from ugvedge.config import load_settings  # noqa: E402

MAX_BYTES = 5 * 1024 * 1024


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=2, help="first N evaluation seeds")
    ap.add_argument("--slots", default="0,60,120,180", help="slots to record (comma-separated)")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--out", default=None, help="default: <models_dir>/sample_scans.npz")
    ap.add_argument("--no-register", action="store_true", help="do not touch models/manifest.json")
    args = ap.parse_args()

    settings = load_settings(overrides={"sim": {"lidar_preset": args.preset}})
    sim = settings.sim
    wanted = sorted({int(s) for s in args.slots.split(",") if s.strip()})
    out = Path(args.out) if args.out else ROOT / settings.paths.models_dir / "sample_scans.npz"
    seeds = list(settings.seeds.range("evaluation"))[: args.seeds]

    with quiet_stdout():
        from simulator.expert import ExpertController
        from simulator.world import WarehouseWorld

        world = WarehouseWorld(sim, mode="direct")
    arrays: dict[str, np.ndarray] = {}
    meta_seed: list[int] = []
    meta_slot: list[int] = []
    meta_time: list[float] = []
    meta_goal: list[tuple[float, float, float]] = []
    try:
        for seed in seeds:
            with quiet_stdout():
                world.reset(seed)
            expert = ExpertController(sim)
            while world.slot <= wanted[-1] and world.outcome() is None:
                if world.slot in wanted:
                    i = len(meta_slot)
                    with quiet_stdout():
                        arrays[f"front_{i}"] = world.scan("front").astype(np.float32)
                        arrays[f"rear_{i}"] = world.scan("rear").astype(np.float32)
                        goal = world.goal_vector()
                    meta_seed.append(seed)
                    meta_slot.append(world.slot)
                    meta_time.append(world.sim_time)
                    meta_goal.append(goal)
                    print(
                        f"seed {seed} slot {world.slot}: front {len(arrays[f'front_{i}'])} pts, "
                        f"rear {len(arrays[f'rear_{i}'])} pts",
                        file=sys.stderr,
                    )
                with quiet_stdout():
                    for role, (lin, ang) in expert.act(world.state()).items():
                        world.set_command(role, lin, ang, world.sim_time)
                    world.step_slot()
            if world.outcome() is not None and world.slot <= wanted[-1]:
                print(
                    f"seed {seed}: episode ended at slot {world.slot}: {world.outcome()}",
                    file=sys.stderr,
                )
    finally:
        with quiet_stdout():
            world.close()
    if not meta_slot:
        print("error: no scans recorded", file=sys.stderr)
        return 1
    arrays.update(
        seed=np.asarray(meta_seed, dtype=np.int64),
        slot=np.asarray(meta_slot, dtype=np.int64),
        sim_time_s=np.asarray(meta_time, dtype=np.float64),
        goal=np.asarray(meta_goal, dtype=np.float32),
        preset=np.asarray(args.preset),
        rays=np.asarray(sim.preset().rays, dtype=np.int64),
        frame=np.asarray("robot (base_link): x forward, y left, z up; metres; misses dropped"),
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **arrays)  # type: ignore[arg-type]
    size = out.stat().st_size
    print(f"wrote {out} ({size / 1e6:.2f} MB, {len(meta_slot)} slots x 2 scans)", file=sys.stderr)
    if size > MAX_BYTES:
        print(f"error: {out} is over {MAX_BYTES} bytes; record fewer slots", file=sys.stderr)
        return 1
    if not args.no_register:
        store = ArtifactStore(ROOT / settings.paths.models_dir)
        store.register(
            "sample_scans",
            out,
            kind="data",
            meta={
                "what": "real LiDAR scans from expert rollouts (front and rear UGV)",
                "preset": args.preset,
                "rays": int(sim.preset().rays),
                "seeds": sorted(set(meta_seed)),
                "slots": sorted(set(meta_slot)),
                "scans": 2 * len(meta_slot),
                "command": "python scripts/record_scans.py " + " ".join(sys.argv[1:]),
            },
        )
        print("registered artifact 'sample_scans' in models/manifest.json", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
