"""`ugvedge train phase1 | phase2 | all`: the served policies (registered on the train sub-app).

phase1: DAgger from the privileged expert into SB3 PPO pi1/pi2 (training/phase1.py);
phase2: PPO pi3 on KSelect-v0 with pi1*, pi2* frozen (training/phase2.py). Each writes its run
under runs/ (checkpoints, episodes.csv, TensorBoard) and, unless --no-register, copies the
chosen policies to models/pi{1,2,3}.zip and registers them in models/manifest.json with the
command, seed, steps, wall time and validation figures.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from ugvedge_cli.common import fail, settings_from, write_json
from ugvedge_cli.train_cmd import _command_line, app


def _register(settings: Any, pi: str, src: Path, meta: dict[str, Any]) -> str:
    from edge_service.policies import POLICY_KIND, load_ppo
    from ugvedge.artifacts import ArtifactStore

    load_ppo(pi, src)  # refuse to register a model of the wrong spaces
    models = Path(settings.paths.models_dir)
    models.mkdir(parents=True, exist_ok=True)
    name = settings.edge.policy_artifacts[pi]
    dst = models / f"{name}.zip"
    shutil.copy2(src, dst)
    ArtifactStore(models).register(name, dst, POLICY_KIND, {"trained": True, **meta})
    return str(dst)


def run_phase1(
    ctx: typer.Context,
    *,
    seed: int,
    rounds: int,
    episodes: int,
    episodes_round0: int,
    epochs: int,
    val_episodes: int,
    preset: str,
    workers: int,
    run_dir: Path,
    resume: bool,
    register: bool,
    collect_scans: bool,
    untrained: bool,
) -> dict[str, Any]:
    from training.phase1 import Phase1Config, collect_expert_scans, train_phase1

    settings = settings_from(ctx)
    try:
        settings.sim.preset(preset)
    except ValueError as exc:
        fail(str(exc))
    cfg = Phase1Config(
        seed=seed,
        rounds=rounds,
        episodes_per_round=episodes,
        episodes_round0=episodes_round0,
        epochs=epochs,
        val_episodes=val_episodes,
        lidar_preset=preset,
        workers=workers,
        untrained=untrained,
    )
    t0 = time.perf_counter()
    try:
        if collect_scans:
            return collect_expert_scans(settings, run_dir, cfg)
        summary = train_phase1(settings, run_dir, cfg, resume=resume)
    except (RuntimeError, ValueError) as exc:
        fail(str(exc))
    summary["cli_wall_s"] = round(time.perf_counter() - t0, 1)
    best = next(v for v in summary["val"] if v["round"] == summary["best_round"])
    if register:
        if untrained:
            fail("--untrained runs are for tests; they are never registered")
        meta = {
            "command": _command_line(),
            "seed": seed,
            "method": "DAgger from the privileged expert into the PPO policy mean (phase 1)",
            "lidar_preset": preset,
            "rounds": summary["rounds_done"],
            "best_round": summary["best_round"],
            "steps": int(best["samples"]),
            "wall_s": round(float(summary["wall_s"]), 1),
            "validation": best,
        }
        summary["registered"] = {
            pi: _register(settings, pi, Path(summary["best_dir"]) / f"{pi}.zip", meta)
            for pi in ("pi1", "pi2")
        }
    return summary


@app.command("phase1")
def train_phase1_cmd(
    ctx: typer.Context,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    rounds: Annotated[int, typer.Option("--rounds", min=1, help="DAgger rounds")] = 4,
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="episodes per round")] = 16,
    episodes_round0: Annotated[
        int, typer.Option("--episodes-round0", min=1, help="expert-only round 0 episodes")
    ] = 48,
    epochs: Annotated[int, typer.Option("--epochs", min=1, help="BC epochs per round")] = 30,
    val_episodes: Annotated[int, typer.Option("--val-episodes", min=1)] = 12,
    preset: Annotated[str, typer.Option("--lidar-preset", help="LiDAR preset")] = "light",
    workers: Annotated[int, typer.Option("--workers", min=1)] = 2,
    run_dir: Annotated[Path, typer.Option("--run-dir")] = Path("runs/phase1"),
    resume: Annotated[bool, typer.Option("--resume", help="continue a killed run")] = False,
    register: Annotated[
        bool, typer.Option("--register/--no-register", help="copy + register in models/")
    ] = True,
    collect_scans: Annotated[
        bool,
        typer.Option("--collect-scans", help="only record round 0's expert scans (no encoder)"),
    ] = False,
    untrained: Annotated[
        bool, typer.Option("--untrained", help="tests: untrained encoders, dev codec")
    ] = False,
    json_path: Annotated[str | None, typer.Option("--json")] = None,
) -> None:
    """Phase 1: pi1 and pi2 (SB3 PPO) by DAgger from the privileged expert, k varied, latency
    active. A killed run continues with the same flags plus --resume."""
    out = run_phase1(
        ctx,
        seed=seed,
        rounds=rounds,
        episodes=episodes,
        episodes_round0=episodes_round0,
        epochs=epochs,
        val_episodes=val_episodes,
        preset=preset,
        workers=workers,
        run_dir=run_dir,
        resume=resume,
        register=register and not collect_scans,
        collect_scans=collect_scans,
        untrained=untrained,
    )
    typer.echo(
        f"phase1: {out.get('rounds_done', 0)} rounds, best {out.get('best_round')}", err=True
    )
    write_json(out, json_path)


def run_phase2(
    ctx: typer.Context,
    *,
    seed: int,
    steps: int,
    w6: float,
    w7: float,
    preset: str,
    n_envs: int,
    run_dir: Path,
    resume: bool,
    register: bool,
    pi1: str | None,
    pi2: str | None,
    eval_every: int,
    eval_episodes: int,
    n_steps: int,
    coherence: int,
    untrained: bool,
    ppo: dict[str, Any] | None = None,
) -> dict[str, Any]:
    from training.phase2 import Phase2Config, train_phase2
    from ugvedge.artifacts import ArtifactError, ArtifactStore

    settings = settings_from(ctx)
    store = ArtifactStore(settings.paths.models_dir)
    names = settings.edge.policy_artifacts
    try:
        p1 = pi1 or str(store.path(names["pi1"]))
        p2 = pi2 or str(store.path(names["pi2"]))
    except ArtifactError as exc:
        fail(f"phase 2 needs pi1/pi2: {exc} (run `ugvedge train phase1` or pass --pi1/--pi2)")
    cfg = Phase2Config(
        seed=seed,
        total_steps=steps,
        n_envs=n_envs,
        n_steps=n_steps,
        batch_size=min(256, n_steps * n_envs),
        checkpoint_every=max(n_steps * n_envs, 64),
        eval_every=eval_every,
        eval_episodes=eval_episodes,
        lidar_preset=preset,
        pi1_path=p1,
        pi2_path=p2,
        w6=w6,
        w7=w7,
        coherence_slots=coherence,
        untrained=untrained,
        **(ppo or {}),
    )
    try:
        summary = train_phase2(settings, run_dir, cfg, resume=resume)
    except (RuntimeError, ValueError) as exc:
        fail(str(exc))
    if register:
        if untrained:
            fail("--untrained runs are for tests; they are never registered")
        best_val = max(
            summary["val"], key=lambda v: (v["success_rate"], v["reward_per_step"]), default=None
        )
        meta = {
            "command": _command_line(),
            "seed": seed,
            "method": "PPO on KSelect-v0 with pi1*, pi2* frozen (phase 2)",
            "lidar_preset": preset,
            "steps": int(summary["timesteps"]),
            "wall_s": round(float(summary["wall_s"]), 1),
            "w6": w6,
            "w7": w7,
            "coherence_slots": coherence,
            "ppo": {
                k: getattr(cfg, k)
                for k in ("head", "gamma", "gae_lambda", "ent_coef", "n_epochs", "n_steps")
                + ("lr", "shaping")
            },
            "validation": best_val,
        }
        summary["registered"] = {"pi3": _register(settings, "pi3", Path(summary["best"]), meta)}
    return summary


@app.command("phase2")
def train_phase2_cmd(
    ctx: typer.Context,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    steps: Annotated[int, typer.Option("--steps", min=1, help="PPO timesteps (slots)")] = 40_000,
    w6: Annotated[float, typer.Option("--w6", min=0.0)] = 0.8,
    w7: Annotated[float, typer.Option("--w7", min=0.0)] = 0.2,
    preset: Annotated[str, typer.Option("--lidar-preset")] = "light",
    n_envs: Annotated[int, typer.Option("--envs", min=1, help="SubprocVecEnv workers")] = 2,
    n_steps: Annotated[int, typer.Option("--n-steps", min=8, help="PPO rollout per env")] = 512,
    eval_every: Annotated[int, typer.Option("--eval-every", min=0)] = 8192,
    eval_episodes: Annotated[int, typer.Option("--eval-episodes", min=1)] = 6,
    coherence: Annotated[
        int, typer.Option("--coherence-slots", min=1, help="hold g for N slots (1 = DESIGN.md)")
    ] = 1,
    pi1: Annotated[str | None, typer.Option("--pi1", help="pi1 zip (default: registered)")] = None,
    pi2: Annotated[str | None, typer.Option("--pi2", help="pi2 zip (default: registered)")] = None,
    run_dir: Annotated[Path, typer.Option("--run-dir")] = Path("runs/phase2"),
    resume: Annotated[bool, typer.Option("--resume")] = False,
    register: Annotated[bool, typer.Option("--register/--no-register")] = True,
    untrained: Annotated[bool, typer.Option("--untrained", help="tests only")] = False,
    gamma: Annotated[float, typer.Option("--gamma", min=0.0, max=1.0)] = 0.9,
    gae_lambda: Annotated[float, typer.Option("--gae-lambda", min=0.0, max=1.0)] = 0.9,
    ent_coef: Annotated[float, typer.Option("--ent-coef", min=0.0)] = 0.001,
    n_epochs: Annotated[int, typer.Option("--n-epochs", min=1)] = 10,
    head: Annotated[
        str, typer.Option("--head", help="smooth (ugvedge.k_policy) or mlp (SB3's MlpPolicy)")
    ] = "smooth",
    shaping: Annotated[
        bool,
        typer.Option("--shaping/--no-shaping", help="potential-based shaping of r3's w6 term"),
    ] = True,
    json_path: Annotated[str | None, typer.Option("--json")] = None,
) -> None:
    """Phase 2: pi3 (SB3 PPO, MultiDiscrete [127, 127]) with pi1*, pi2* frozen; r3 with w6, w7.
    A killed run continues with the same flags plus --resume."""
    out = run_phase2(
        ctx,
        seed=seed,
        steps=steps,
        w6=w6,
        w7=w7,
        preset=preset,
        n_envs=n_envs,
        run_dir=run_dir,
        resume=resume,
        register=register,
        pi1=pi1,
        pi2=pi2,
        eval_every=eval_every,
        eval_episodes=eval_episodes,
        n_steps=n_steps,
        coherence=coherence,
        untrained=untrained,
        ppo={
            "gamma": gamma,
            "gae_lambda": gae_lambda,
            "ent_coef": ent_coef,
            "n_epochs": n_epochs,
            "head": head,
            "shaping": shaping,
        },
    )
    typer.echo(f"phase2: {out['timesteps']} steps, {out['episodes']} episodes", err=True)
    write_json(out, json_path)


@app.command("all")
def train_all_cmd(
    ctx: typer.Context,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    steps: Annotated[int, typer.Option("--steps", min=1, help="phase 2 PPO timesteps")] = 40_000,
    w6: Annotated[float, typer.Option("--w6")] = 0.8,
    w7: Annotated[float, typer.Option("--w7")] = 0.2,
    preset: Annotated[str, typer.Option("--lidar-preset")] = "light",
    workers: Annotated[int, typer.Option("--workers", min=1)] = 2,
    runs: Annotated[Path, typer.Option("--runs-dir")] = Path("runs"),
    resume: Annotated[bool, typer.Option("--resume")] = False,
    json_path: Annotated[str | None, typer.Option("--json")] = None,
) -> None:
    """Phase 1 then phase 2 with one seed; both registered in models/."""
    p1 = run_phase1(
        ctx,
        seed=seed,
        rounds=4,
        episodes=16,
        episodes_round0=48,
        epochs=30,
        val_episodes=12,
        preset=preset,
        workers=workers,
        run_dir=runs / "phase1",
        resume=resume,
        register=True,
        collect_scans=False,
        untrained=False,
    )
    p2 = run_phase2(
        ctx,
        seed=seed,
        steps=steps,
        w6=w6,
        w7=w7,
        preset=preset,
        n_envs=workers,
        run_dir=runs / "phase2",
        resume=resume,
        register=True,
        pi1=None,
        pi2=None,
        eval_every=8192,
        eval_episodes=6,
        n_steps=512,
        coherence=1,
        untrained=False,
    )
    write_json({"phase1": p1, "phase2": p2}, json_path)
