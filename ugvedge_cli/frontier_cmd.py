"""`ugvedge frontier`: every k strategy on the same seeds, success vs latency.

Two modes: run (the default: episodes into --out-dir, resumable, then the JSON and the PNG) and
render (--from-json: tables from frontier JSONs already written, into README.md and a doc page,
without running anything).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

from ugvedge_cli.common import fail, settings_from, write_json

SPLITS = {"train": "train", "validation": "validation", "val": "validation", "eval": "evaluation"}
SPLITS["evaluation"] = "evaluation"


def _split_list(values: list[str]) -> list[str]:
    """Repeatable options that also take comma-separated lists."""
    return [p.strip() for v in values for p in v.split(",") if p.strip()]


def _episodes_for(values: list[str], strategies: list[str], settings: Any) -> dict[str, int]:
    from training.frontier import make_strategy

    out: dict[str, int] = {}
    for item in _split_list(values):
        name, sep, n = item.rpartition("=")
        if not sep or not name:
            fail(f"--episodes-for needs NAME=N (e.g. drl=200), got {item!r}")
        try:
            count = int(n)
        except ValueError:
            fail(f"--episodes-for {item!r}: N must be an integer")
        if count < 1:
            fail(f"--episodes-for {item!r}: N must be >= 1")
        spec = make_strategy(name, settings).spec
        if spec not in strategies:
            fail(f"--episodes-for {item!r}: {spec} is not among the strategies run")
        out[spec] = count
    return out


def frontier_command(
    ctx: typer.Context,
    strategies: list[str] = typer.Option(
        [],
        "--strategies",
        help="k strategies, comma-separated or repeated (default: fixed:K for K in 1 2 3 4 6 8 "
        "12 16 24 32 64 127, full, random, greedy, drl, budget:MS); 'budget' = every --budget-ms",
    ),
    budget_ms: list[str] = typer.Option(
        ["5,20"], "--budget-ms", help="latency budget(s) in ms of budget:MS (comma-separated)"
    ),
    episodes: int = typer.Option(50, "--episodes", "-n", min=1, help="episodes per strategy"),
    episodes_for: list[str] = typer.Option(
        [], "--episodes-for", help="per-strategy episodes, e.g. drl=200,fixed:6=100 (repeatable)"
    ),
    seeds: str = typer.Option("eval", "--seeds", help="seed split: train, validation or eval"),
    seed_start: int | None = typer.Option(
        None, "--seed-start", help="first seed (default: the split's first); must lie in it"
    ),
    lidar_preset: str | None = typer.Option(None, "--lidar-preset", help="LiDAR preset"),
    workers: int = typer.Option(1, "--workers", min=1, help="worker processes"),
    block: int = typer.Option(
        10, "--block", min=1, help="seeds per block: all strategies finish a block in turn"
    ),
    out_dir: Path | None = typer.Option(
        None,
        "--out-dir",
        help="per-episode JSONL records, one file per strategy (default "
        "runs/frontier/<channel mode>-<preset>)",
    ),
    resume: bool = typer.Option(
        True, "--resume/--no-resume", help="skip (strategy, seed) pairs already in --out-dir"
    ),
    json_path: str | None = typer.Option(
        None, "--json", help="write the frontier JSON here ('-' = stdout)"
    ),
    png: Path | None = typer.Option(
        None, "--png", help="the plot (default <out-dir>/frontier.png)"
    ),
    k_gain_png: Path | None = typer.Option(
        None,
        "--k-gain-png",
        help="plot k sent against the gain seen, per role, for the adaptive strategies",
    ),
    n_boot: int = typer.Option(10_000, "--n-boot", min=100, help="bootstrap resamples"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="progress bar"),
    from_json: list[Path] = typer.Option(
        [],
        "--from-json",
        help="render only: read these frontier JSONs (repeatable) instead of running",
    ),
    readme: Path | None = typer.Option(
        None, "--readme", help="put the table(s) in this README's results block (README.md)"
    ),
    doc: Path | None = typer.Option(
        None, "--doc", help="put table and plot in this page's per-run section (docs/FRONTIER.md)"
    ),
) -> None:
    """Every k strategy on the same seeds: success vs mean max T_up and bits, paired tests."""
    if from_json:
        _render(from_json, readme=readme, doc=doc, png=png)
        return
    from edge_service.strategies import StrategyError
    from training.frontier import (
        FrontierError,
        FrontierPlan,
        canonical_strategies,
        default_strategies,
        plot_frontier,
        plot_k_gain,
        run_frontier,
    )
    from ugv_client.artifacts_loader import ModelArtifactError
    from ugvedge.artifacts import ArtifactError

    s = settings_from(ctx)
    try:
        budgets = [float(x) for x in _split_list(budget_ms)]
    except ValueError:
        fail(f"--budget-ms needs numbers of milliseconds, got {budget_ms!r}")
    try:
        if lidar_preset is not None:
            s.sim.preset(lidar_preset)
            s = s.model_copy(
                update={"sim": s.sim.model_copy(update={"lidar_preset": lidar_preset})}
            )
        names = canonical_strategies(
            _split_list(strategies) or default_strategies(budgets), s, budgets
        )
    except (StrategyError, FrontierError, ValueError) as exc:
        fail(str(exc))
    try:
        counts = {n: episodes for n in names} | _episodes_for(episodes_for, names, s)
    except StrategyError as exc:
        fail(f"--episodes-for: {exc}")
    split = SPLITS.get(seeds)
    if split is None:
        fail(f"--seeds must be one of train, validation, eval; got {seeds!r}")
    seed_range = s.seeds.range(split)  # type: ignore[arg-type]
    start = seed_range[0] if seed_start is None else seed_start
    if start not in seed_range:
        fail(
            f"--seed-start {start} is outside the {split} split [{seed_range[0]}, "
            f"{seed_range[-1] + 1})"
        )
    need = max(counts.values())
    if start + need > seed_range[-1] + 1:
        fail(
            f"{need} episodes from seed {start} run past the {split} split's last seed "
            f"{seed_range[-1]}"
        )
    plan = FrontierPlan(names, list(range(start, start + need)), counts, block)
    out = out_dir or Path("runs/frontier") / f"{s.channel.mode}-{s.sim.lidar_preset}"
    root = ctx.find_root().obj or {}
    meta = {"overrides": root.get("overrides", {}), "strategies_requested": names}
    typer.echo(
        f"frontier: {len(names)} strategies, {len(plan.tasks)} episodes "
        f"(seeds {start}..{start + need - 1}), records in {out}",
        err=True,
    )
    try:
        result = run_frontier(
            s,
            plan,
            out,
            split=split,
            workers=workers,
            resume=resume,
            progress=progress,
            n_boot=n_boot,
            meta=meta,
        )
    except (ArtifactError, ModelArtifactError, FrontierError) as exc:
        fail(str(exc))
    png_path = plot_frontier(result, png or Path(out) / "frontier.png")
    result["settings"]["png"] = str(png_path)
    if k_gain_png is not None:
        drawn = plot_k_gain(result, k_gain_png)
        if drawn is None:
            typer.echo("--k-gain-png: no adaptive strategy's records carry k and gain", err=True)
        else:
            result["settings"]["k_gain_png"] = str(drawn)
    _echo_summary(result)
    kept = str(Path(out) / "frontier.json")  # beside the records it was assembled from
    write_json(result, kept)
    write_json(result, json_path)
    if readme is not None or doc is not None:
        source = json_path if json_path not in (None, "-") else kept
        _publish([(source, result)], readme=readme, doc=doc)


def _echo_summary(result: dict[str, Any]) -> None:
    for r in result["strategies"]:
        typer.echo(
            f"{r['name']:>10}: {r['successes']}/{r['episodes']} ({r['success_rate']:.0%}, "
            f"95% CI {r['ci95'][0]:.0%}-{r['ci95'][1]:.0%}), k {r['mean_k_front']:.1f}/"
            f"{r['mean_k_rear']:.1f}, max T_up {r['mean_max_t_up_ms']:.2f} ms, "
            f"{r['bits_per_slot']:.0f} bits/slot, r3/step {r['r3_per_step']:.4f}",
            err=True,
        )
    p = result["paired"]
    if p.get("drl_vs"):
        typer.echo(
            f"drl vs {p['drl_vs']} ({p['seeds']} paired seeds): McNemar p = {p['p_value']:.4g}, "
            f"r3 bootstrap p = {p['p_value_r3']:.4g}; drl above the fixed-k frontier: "
            f"{result['drl_above_frontier']}",
            err=True,
        )


def _render(paths: list[Path], *, readme: Path | None, doc: Path | None, png: Path | None) -> None:
    from training.frontier import frontier_table, plot_frontier

    loaded = []
    for p in paths:
        try:
            result = json.loads(Path(p).read_text())
        except (OSError, ValueError) as exc:
            fail(f"cannot read frontier JSON {p}: {exc}")
        if not isinstance(result, dict) or "strategies" not in result:
            fail(f"{p} is not a frontier JSON (no 'strategies')")
        loaded.append((str(p), result))
    if png is not None:
        if len(loaded) != 1:
            fail("--png with --from-json needs exactly one JSON")
        loaded[0][1].setdefault("settings", {})["png"] = str(plot_frontier(loaded[0][1], png))
    if readme is None and doc is None:
        for _, result in loaded:
            typer.echo(frontier_table(result))
        return
    _publish(loaded, readme=readme, doc=doc)


def _publish(
    loaded: list[tuple[str, dict[str, Any]]], *, readme: Path | None, doc: Path | None
) -> None:
    import os

    from training.frontier import frontier_table, table_note, update_doc
    from training.plots import update_readme

    if readme is not None:
        text = "".join(table_note(r, src) + frontier_table(r) + "\n" for src, r in loaded)
        update_readme(readme, text.rstrip("\n") + "\n")
        typer.echo(f"{readme}: results table updated from {len(loaded)} frontier JSON(s)")
    if doc is not None:
        for src, r in loaded:
            block = table_note(r, src) + frontier_table(r)
            png = r.get("settings", {}).get("png")
            if png:
                rel = os.path.relpath(png, start=Path(doc).parent)
                block += f"\n![success vs latency]({rel})\n"
            update_doc(doc, r, block)
        typer.echo(f"{doc}: {len(loaded)} frontier section(s) updated")
