"""`ugvedge bench sim`: LiDAR scan, physics and slot timings on a real warehouse world.

One slot = 24 physics steps + the two UGVs' scans (what the world does per 0.1 s). The robots
drive under the privileged expert, so physics includes the real pushing contacts. Also timed: the
same preset's scan from *another process* through PyBullet shared memory (DESIGN.md section 2),
and 4,096 rays ("light") that way for comparison with the design card's figure.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import typer
from tqdm import tqdm

from ugvedge.stats import quantile
from ugvedge_cli.bench import app
from ugvedge_cli.common import fail, settings_from, write_json

_SHM_CLIENT = """
import json, sys, time
from simulator.quiet import quiet_stdout
with quiet_stdout():
    from simulator.shm_lidar import SharedMemoryLidar
    from ugvedge.config import SimSettings
    from ugvedge.stats import quantile
    sim = SimSettings.model_validate_json(sys.argv[2])
    out = {}
    for preset in sys.argv[3].split(","):
        with SharedMemoryLidar(int(sys.argv[1]), "front", sim, preset=preset) as lidar:
            lidar.scan()  # warm-up
            ts, n = [], 0
            for _ in range(int(sys.argv[4])):
                t = time.perf_counter()
                n = len(lidar.scan())
                ts.append(time.perf_counter() - t)
            out[preset] = {"rays": lidar.lidar.rays, "points": n,
                           "p50": 1e3 * quantile(ts, 0.5),
                           "p90": 1e3 * quantile(ts, 0.9)}
print(json.dumps(out))
"""


def _p(xs: list[float], q: float) -> float | None:
    """Nearest-rank ``q``-th percentile (0..100) of seconds, in ms."""
    v = quantile(xs, q / 100.0)
    return None if v is None else round(v * 1e3, 3)


@app.command("sim")
def sim(
    ctx: typer.Context,
    json_path: str | None = typer.Option(
        None, "--json", help="write the result here ('-' = stdout)"
    ),
    preset: str | None = typer.Option(
        None, "--preset", help="LiDAR preset (default: sim.lidar_preset)"
    ),
    slots: int = typer.Option(60, "--slots", min=5, help="slots to time"),
    seed: int | None = typer.Option(
        None, "--seed", help="world seed (default: first evaluation seed)"
    ),
    shm: bool = typer.Option(True, "--shm/--no-shm", help="also time scans through shared memory"),
) -> None:
    """Time scans (all threads and one), physics per slot and whole slots; JSON with --json."""
    s = settings_from(ctx, sim={"lidar_preset": preset})
    try:
        lidar_preset = s.sim.preset()
    except ValueError as exc:
        fail(str(exc))
    seed = s.seeds.evaluation[0] if seed is None else seed

    from simulator.quiet import quiet_stdout

    with quiet_stdout():
        from simulator.expert import ExpertController
        from simulator.lidar import Lidar
        from simulator.world import WarehouseWorld

        world = WarehouseWorld(s.sim, mode="direct")
    scan_all: list[float] = []
    scan_one: list[float] = []
    physics: list[float] = []
    slot_t: list[float] = []
    points: list[int] = []
    episodes = 1
    try:
        with quiet_stdout():
            world.reset(seed)
            expert = ExpertController(s.sim)
            one_thread = Lidar(
                world.client_id,
                lidar_preset,
                vfov_deg=s.sim.lidar_vfov_deg,
                min_range_m=s.sim.lidar_min_range_m,
                max_range_m=s.sim.lidar_max_range_m,
                num_threads=1,
            )
        for _ in tqdm(range(slots), desc="bench sim", unit="slot", file=sys.stderr):
            with quiet_stdout():
                t0 = time.perf_counter()
                front = world.scan("front")
                t1 = time.perf_counter()
                world.scan("rear")
                t2 = time.perf_counter()
                origin, quat = world.lidar_pose("front")
                t3 = time.perf_counter()
                one_thread.scan(origin, quat, {world.robot_body("front")})
                t4 = time.perf_counter()
                for role, (lin, ang) in expert.act(world.state()).items():
                    world.set_command(role, lin, ang, world.sim_time)
                t5 = time.perf_counter()
                world.step_slot()
                t6 = time.perf_counter()
                if world.outcome() is not None:
                    episodes += 1
                    world.reset(seed + episodes - 1)
            scan_all += [t1 - t0, t2 - t1]
            scan_one.append(t4 - t3)
            physics.append(t6 - t5)
            slot_t.append((t2 - t0) + (t6 - t5))
            points.append(len(front))
    finally:
        with quiet_stdout():
            world.close()

    result: dict[str, Any] = {
        "preset": s.sim.lidar_preset,
        "rays": lidar_preset.rays,
        "points_p50": int(quantile(points, 0.5) or 0),
        "scan_ms_p50": _p(scan_all, 50),
        "scan_ms_p90": _p(scan_all, 90),
        "scan_ms_p50_1thread": _p(scan_one, 50),
        "physics_ms_per_slot_p50": _p(physics, 50),
        "physics_ms_per_slot_p90": _p(physics, 90),
        "slot_ms_p50": _p(slot_t, 50),
        "slot_ms_p90": _p(slot_t, 90),
        "realtime_factor_p50": round(s.sim.slot_s / (quantile(slot_t, 0.5) or float("nan")), 2),
        "slots": slots,
        "episodes": episodes,
        "seed": seed,
        "lidar_threads": s.sim.lidar_threads,
        "cpu_count": os.cpu_count(),
    }
    if shm:
        result.update(_shm_timing(s, seed, slots))
    result["note"] = (
        "wall-clock timings on this machine, measured while other work may share its CPUs; "
        "slot = physics (24 steps) + two scans; shm = scan from another process through "
        "PyBullet shared memory (rays traced by the world process's server thread)"
    )
    write_json(result, json_path)
    if json_path != "-":
        typer.echo(json.dumps(result, indent=2))


def _shm_timing(s: Any, seed: int, repeats: int) -> dict[str, Any]:
    """Open the world as a shared-memory server and time scans from a second process."""
    from simulator.quiet import quiet_stdout

    key = 20_000 + os.getpid() % 10_000
    with quiet_stdout():
        from simulator.world import WarehouseWorld

        world = WarehouseWorld(s.sim, mode="shared_memory_server", shm_key=key)
    try:
        with quiet_stdout():
            world.reset(seed)
        presets = (
            s.sim.lidar_preset if s.sim.lidar_preset == "light" else f"{s.sim.lidar_preset},light"
        )
        root = Path(__file__).resolve().parents[2]
        proc = subprocess.run(
            [
                sys.executable,
                "-c",
                _SHM_CLIENT,
                str(key),
                s.sim.model_dump_json(),
                presets,
                str(repeats),
            ],
            capture_output=True,
            text=True,
            timeout=600,
            cwd=root,
        )
        if proc.returncode != 0:
            return {"shm_error": proc.stderr.strip()[-500:]}
        timing = json.loads(proc.stdout.strip().splitlines()[-1])
    finally:
        with quiet_stdout():
            world.close()
    own = timing[s.sim.lidar_preset]
    light = timing["light"]
    return {
        "shm_scan_ms_p50": round(own["p50"], 3),
        "shm_scan_ms_p90": round(own["p90"], 3),
        "shm_rays": own["rays"],
        "shm_scan_ms_p50_4096": round(light["p50"], 3),
        "shm_rays_light": light["rays"],
    }
