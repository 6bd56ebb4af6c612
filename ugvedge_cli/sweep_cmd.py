"""`ugvedge sweep` (Table I) and `ugvedge plots` (Fig. 4-6, success vs k, README table)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from ugvedge_cli.common import fail, settings_from, write_json


def sweep_command(
    ctx: typer.Context,
    steps: Annotated[int, typer.Option("--steps", min=1, help="pi3 PPO steps per setting")] = 8192,
    episodes: Annotated[int, typer.Option("--episodes", "-n", min=1, help="eval episodes")] = 30,
    preset: Annotated[str, typer.Option("--lidar-preset")] = "light",
    eval_preset: Annotated[str | None, typer.Option("--eval-lidar-preset")] = None,
    workers: Annotated[int, typer.Option("--workers", min=1)] = 2,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    runs_dir: Annotated[Path, typer.Option("--runs-dir")] = Path("runs/sweep"),
    resume: Annotated[bool, typer.Option("--resume")] = False,
    pi1: Annotated[str | None, typer.Option("--pi1")] = None,
    pi2: Annotated[str | None, typer.Option("--pi2")] = None,
    init_from: Annotated[
        str | None,
        typer.Option("--init-from", help="warm-start every setting from this pi3 zip"),
    ] = None,
    json_path: Annotated[str | None, typer.Option("--json")] = None,
) -> None:
    """Train pi3 for each (w6, w7) of the paper's Table I, evaluate each, write the table."""
    from training.phase2 import Phase2Config
    from training.sweep import run_sweep, table_markdown, table_plot
    from ugvedge.artifacts import ArtifactError, ArtifactStore

    s = settings_from(ctx)
    store = ArtifactStore(s.paths.models_dir)
    try:
        p1 = pi1 or str(store.path(s.edge.policy_artifacts["pi1"]))
        p2 = pi2 or str(store.path(s.edge.policy_artifacts["pi2"]))
    except ArtifactError as exc:
        fail(f"the sweep needs pi1/pi2: {exc}")
    base = Phase2Config(
        seed=seed,
        total_steps=steps,
        n_envs=workers,
        n_steps=256,
        batch_size=256,
        checkpoint_every=512,
        eval_every=0,
        lidar_preset=preset,
        pi1_path=p1,
        pi2_path=p2,
        init_from=init_from or "",
    )
    rows = run_sweep(
        s,
        runs_dir,
        base,
        eval_episodes=episodes,
        eval_preset=eval_preset or preset,
        workers=workers,
        resume=resume,
    )
    docs = Path(s.paths.docs_dir)
    docs.mkdir(parents=True, exist_ok=True)
    md = table_markdown(rows)
    start = (
        f"fine-tuned from `{init_from}` (the main w6 = 0.8, w7 = 0.2 run)"
        if init_from
        else "trained from scratch"
    )
    note = (
        f"pi3 {start}, {steps} PPO steps per setting (shorter than the main run), LiDAR "
        f"{preset}; evaluated on the first {episodes} evaluation seeds.\n\n"
    )
    (docs / "table1.md").write_text("# Table I (weight sweep)\n\n" + note + md)
    (docs / "table1.json").write_text(json.dumps(rows, indent=2))
    table_plot(rows, docs / "table1.png")
    typer.echo(md)
    write_json(rows, json_path)


def plots_command(
    ctx: typer.Context,
    phase1: Annotated[list[Path], typer.Option("--phase1", help="phase-1 run dirs")] = [  # noqa: B006
        Path("runs/phase1")
    ],
    phase2: Annotated[list[Path], typer.Option("--phase2", help="phase-2 run dirs")] = [  # noqa: B006
        Path("runs/phase2")
    ],
    evals: Annotated[Path, typer.Option("--evals", help="folder of eval JSONs")] = Path(
        "runs/eval"
    ),
    window: Annotated[int, typer.Option("--window", min=1)] = 5,
) -> None:
    """The paper's Fig. 4a-c, 5, 6 and success-vs-k as PNGs under docs/. The README's results
    table comes from the frontier JSONs (`ugvedge frontier --from-json ... --readme README.md`)."""
    from training.plots import make_figures

    s = settings_from(ctx)
    jsons = sorted(evals.glob("*.json")) if evals.is_dir() else []
    written = make_figures(phase1, phase2, jsons, Path(s.paths.docs_dir), window=window)
    for name, path in written.items():
        typer.echo(f"{name}: {path}")
