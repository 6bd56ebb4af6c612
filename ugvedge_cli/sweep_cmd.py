"""`ugvedge sweep` (Table I) and `ugvedge plots` (Fig. 4-6, success vs k, README table)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated

import typer

from ugvedge_cli.common import fail, settings_from, write_json


def _weight_pairs(text: str) -> tuple[tuple[float, float], ...]:
    out = []
    for item in (x.strip() for x in text.split(",")):
        try:
            w6, w7 = (float(v) for v in item.split(":"))
        except ValueError:
            fail(f"--weights: {item!r} is not w6:w7 (e.g. 0.8:0.2)")
        if w6 < 0 or w7 < 0:
            fail(f"--weights: {item!r}: weights must be >= 0")
        out.append((w6, w7))
    return tuple(out)


TABLE1_START = "<!-- table1:start -->"
TABLE1_END = "<!-- table1:end -->"


def sweep_command(
    ctx: typer.Context,
    steps: Annotated[
        int | None,
        typer.Option("--steps", min=1, help="pi3 PPO steps per setting (default: phase2.steps)"),
    ] = None,
    episodes: Annotated[
        int, typer.Option("--episodes", "-n", min=1, help="paired evaluation episodes")
    ] = 50,
    preset: Annotated[str | None, typer.Option("--lidar-preset")] = None,
    eval_preset: Annotated[str | None, typer.Option("--eval-lidar-preset")] = None,
    workers: Annotated[int, typer.Option("--workers", min=1, help="evaluation workers")] = 2,
    seed: Annotated[int | None, typer.Option("--seed", help="default: phase2.seed")] = None,
    runs_dir: Annotated[Path, typer.Option("--runs-dir")] = Path("runs/sweep"),
    resume: Annotated[bool, typer.Option("--resume")] = False,
    pi1: Annotated[str | None, typer.Option("--pi1")] = None,
    pi2: Annotated[str | None, typer.Option("--pi2")] = None,
    init_from: Annotated[
        str | None,
        typer.Option("--init-from", help="warm-start every setting from this pi3 zip"),
    ] = None,
    weights: Annotated[
        str | None,
        typer.Option(
            "--weights", help="w6:w7 pairs, comma-separated (default: the paper's six settings)"
        ),
    ] = None,
    json_path: Annotated[str | None, typer.Option("--json")] = None,
    readme: Annotated[
        Path | None,
        typer.Option("--readme", help="also put the table in this page's Table I block"),
    ] = None,
) -> None:
    """Train pi3 for each (w6, w7) of the paper's Table I, evaluate each, write the table.

    Every setting is a phase-2 run with the settings of the main one (settings.phase2, e.g.
    `--set phase2.gamma=0.97`), only w6 and w7 changed."""
    from training.phase2 import Phase2Config
    from training.sweep import (
        WEIGHTS,
        run_sweep,
        table_markdown,
        table_plot,
        trend_markdown,
        trend_vs_w7,
    )
    from ugvedge.artifacts import ArtifactError, ArtifactStore

    s = settings_from(ctx)
    store = ArtifactStore(s.paths.models_dir)
    try:
        p1 = pi1 or str(store.path(s.edge.policy_artifacts["pi1"]))
        p2 = pi2 or str(store.path(s.edge.policy_artifacts["pi2"]))
    except ArtifactError as exc:
        fail(f"the sweep needs pi1/pi2: {exc}")
    over: dict[str, object] = {"pi1_path": p1, "pi2_path": p2, "init_from": init_from or ""}
    if steps is not None:
        over["total_steps"] = steps
    if seed is not None:
        over["seed"] = seed
    if preset is not None:
        over["lidar_preset"] = preset
    base = Phase2Config.from_settings(s.phase2, **over)
    pairs = WEIGHTS if weights is None else _weight_pairs(weights)
    rows = run_sweep(
        s,
        runs_dir,
        base,
        eval_episodes=episodes,
        eval_preset=eval_preset or base.lidar_preset,
        workers=workers,
        resume=resume,
        weights=pairs,
    )
    docs = Path(s.paths.docs_dir)
    docs.mkdir(parents=True, exist_ok=True)
    md = table_markdown(rows)
    start = (
        f"fine-tuned from `{init_from}`"
        if init_from
        else f"trained from scratch (seed {base.seed}, the same start for every setting)"
    )
    note = (
        f"pi3 {start}, {base.total_steps} PPO steps per setting, gamma {base.gamma:g}, GAE "
        f"lambda {base.gae_lambda:g}, channel {s.channel.mode}, LiDAR {base.lidar_preset} "
        f"({s.sim.lidar_backend} rays); each setting's pi3 is its best validation checkpoint, "
        f"evaluated on the first {episodes} evaluation seeds (the same for every setting).\n\n"
    )
    trend = trend_vs_w7(runs_dir, pairs)
    trend_md = trend_markdown(trend)
    body = note + md + ("\n" + trend_md if trend_md else "")
    (docs / "table1.md").write_text("# Table I (weight sweep)\n\n" + body)
    result = {"rows": rows, "trend_vs_w7": trend}
    (docs / "table1.json").write_text(json.dumps(result, indent=2))
    table_plot(rows, docs / "table1.png")
    if readme is not None:
        from training.doc_blocks import put_block

        png = os.path.relpath(docs / "table1.png", readme.resolve().parent)
        put_block(
            readme,
            TABLE1_START,
            TABLE1_END,
            body + f"\n![Table I]({png})\n",
            heading="## Table I (generated by `ugvedge sweep ... --readme`)",
        )
    typer.echo(md + trend_md)
    write_json(result, json_path)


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
