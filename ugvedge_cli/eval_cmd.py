"""`ugvedge eval`: success rate of a controller over a seed split (JSON with --json)."""

from __future__ import annotations

import time

import typer

from ugvedge_cli.common import fail, settings_from, write_json

SPLITS = {"train": "train", "validation": "validation", "val": "validation", "eval": "evaluation"}
SPLITS["evaluation"] = "evaluation"


def eval_command(
    ctx: typer.Context,
    controller: str = typer.Option("expert", "--controller", help="controller name (expert, ...)"),
    episodes: int = typer.Option(100, "--episodes", "-n", min=1, help="episodes (first N seeds)"),
    seeds: str = typer.Option("eval", "--seeds", help="seed split: train, validation or eval"),
    delay_ms: float = typer.Option(
        0.0, "--delay-ms", min=0.0, help="command latency: apply at scan time + this (sim time)"
    ),
    workers: int = typer.Option(1, "--workers", min=1, help="worker processes"),
    per_episode: bool = typer.Option(
        True, "--per-episode/--no-per-episode", help="include each episode's result in the JSON"
    ),
    json_path: str | None = typer.Option(
        None, "--json", help="write the result here ('-' = stdout)"
    ),
    strategy: str | None = typer.Option(
        None,
        "--strategy",
        help="k strategy drl|full|fixed:K|random|greedy: run the in-process slot pipeline "
        "(scan, encode, LSA, frame, channel, edge inference); --controller policies|expert",
    ),
    lidar_preset: str | None = typer.Option(None, "--lidar-preset", help="LiDAR preset"),
    coherence_slots: int = typer.Option(
        1, "--coherence-slots", min=1, help="pipeline: hold the channel gain N slots"
    ),
    stand_in_encoders: bool = typer.Option(
        False,
        "--stand-in-encoders",
        help="expert + non-drl strategy only: untrained encoders/dev codec (the expert reads no "
        "latent, so its episodes do not depend on them); labelled in the JSON",
    ),
    record: bool = typer.Option(
        False, "--record", help="pipeline: store the figures in the policies' manifest meta"
    ),
) -> None:
    """Run N episodes of a controller: success rate (Wilson 95% CI) and failure reasons."""
    s = settings_from(ctx)
    split = SPLITS.get(seeds)
    if split is None:
        fail(f"--seeds must be one of train, validation, eval; got {seeds!r}")
    seed_range = s.seeds.range(split)  # type: ignore[arg-type]
    if episodes > len(seed_range):
        fail(f"--episodes {episodes} exceeds the {len(seed_range)} seeds of split {split!r}")
    if strategy is not None or controller == "policies":
        from ugvedge_cli.eval_pipeline import eval_pipeline

        eval_pipeline(
            s,
            controller=controller,
            strategy=strategy or "full",
            seeds=list(seed_range[:episodes]),
            split=split,
            lidar_preset=lidar_preset,
            coherence_slots=coherence_slots,
            workers=workers,
            per_episode=per_episode,
            json_path=json_path,
            stand_in_encoders=stand_in_encoders,
            record=record,
        )
        return
    from simulator.episodes import CONTROLLERS, run_episodes, summarize

    if controller not in CONTROLLERS:
        fail(f"unknown --controller {controller!r}; known: {', '.join(sorted(CONTROLLERS))}")
    chosen = list(seed_range[:episodes])
    t0 = time.perf_counter()
    results = run_episodes(
        s.sim, controller, chosen, delay_s=delay_ms / 1000.0, workers=workers, progress=True
    )
    out = {
        "controller": controller,
        "split": split,
        "seeds": [chosen[0], chosen[-1]],
        "delay_ms": delay_ms,
        **summarize(results),
        "wall_s": round(time.perf_counter() - t0, 2),
    }
    if per_episode:
        out["per_episode"] = [r.summary() for r in results]
    typer.echo(
        f"{controller}: {out['successes']}/{out['episodes']} success "
        f"({out['success_rate']:.1%}, 95% CI {out['ci95'][0]:.1%}-{out['ci95'][1]:.1%}), "
        f"reasons {out['reasons']}, mean slots {out['mean_slots']:.1f}",
        err=True,
    )
    write_json(out, json_path)
