"""`ugvedge config show`: print the effective configuration."""

from __future__ import annotations

import json

import typer

from ugvedge_cli.common import settings_from

app = typer.Typer(help="Inspect the effective configuration.", no_args_is_help=True)


@app.command("show")
def show(
    ctx: typer.Context,
    fmt: str = typer.Option("json", "--format", help="json or toml-like flat keys"),
) -> None:
    """Print the effective settings (defaults < file < UGVEDGE_* env < flags)."""
    s = settings_from(ctx)
    data = s.model_dump(mode="json")
    if fmt == "json":
        typer.echo(json.dumps(data, indent=2))
    elif fmt == "flat":
        for key, value in _flatten(data):
            typer.echo(f"{key} = {json.dumps(value)}")
    else:
        raise typer.BadParameter("format must be json or flat", param_hint="--format")


def _flatten(d: dict, prefix: str = "") -> list[tuple[str, object]]:
    out: list[tuple[str, object]] = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        scalars = (int, float, str, bool, list, dict, type(None))
        nested = isinstance(v, dict) and v and all(isinstance(x, scalars) for x in v.values())
        if nested and k != "lidar_presets":
            out.extend(_flatten(v, key + "."))
        else:
            out.append((key, v))
    return out
