"""`ugvedge channel plot` (g(t) of the three gain modes over one episode) and `ugvedge channel
calibrate` (the rayleigh mode's reference distance); docs/CHANNEL.md."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from ugvedge_cli.common import fail, settings_from, write_json

app = typer.Typer(help="The uplink channel's gain modes: plot and calibrate.", no_args_is_help=True)


@app.command("plot")
def plot(
    ctx: typer.Context,
    out: Annotated[Path, typer.Option("--out", help="PNG path")] = Path("docs/channel_modes.png"),
    seed: Annotated[
        int | None,
        typer.Option("--seed", help="layout seed of the episode (default: first evaluation seed)"),
    ] = None,
) -> None:
    """Draw the front UGV's g(t) over one expert episode in the levels, markov and rayleigh
    modes (same seed; rayleigh on the UGV's real trajectory, with its no-fading part)."""
    if out.suffix.lower() != ".png":
        fail(f"--out must be a .png path, got {str(out)!r}")
    from training.channel_plot import plot_channel_modes

    path = plot_channel_modes(settings_from(ctx), out, seed=seed)
    typer.echo(str(path))


@app.command("calibrate")
def calibrate(
    ctx: typer.Context,
    layouts: Annotated[
        int, typer.Option("--layouts", min=1, help="route sample: first N train + N eval seeds")
    ] = 500,
    spacing_m: Annotated[
        float, typer.Option("--spacing-m", min=0.01, help="route sample: metres between points")
    ] = 0.25,
    rollouts: Annotated[
        int,
        typer.Option(
            "--rollouts", min=0, help="cross-check: N train + N eval expert episodes (~1.5 s each)"
        ),
    ] = 0,
    json_path: Annotated[
        str | None, typer.Option("--json", help="also write the JSON here")
    ] = None,
) -> None:
    """The rayleigh mode's d_ref for a median gain at the middle of the levels, and the gain
    percentiles over the warehouse at the configured d_ref (printed as JSON)."""
    from training.channel_plot import (
        calibrate_rayleigh,
        calibration_seeds,
        expert_gains,
        gain_summary,
    )

    s = settings_from(ctx)
    result = calibrate_rayleigh(s, n_layouts=layouts, spacing_m=spacing_m)
    if rollouts:
        seeds = calibration_seeds(s, rollouts)
        e = expert_gains(s, seeds)
        result["expert_rollouts"] = {
            "episodes": len(seeds),
            "gain": gain_summary(e["gain_db"], s.channel),
            "local_mean": gain_summary(e["local_mean_db"], s.channel),
        }
    typer.echo(json.dumps(result, indent=2))
    write_json(result, json_path)
