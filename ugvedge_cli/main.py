"""Entry point of the `ugvedge` console script."""

from __future__ import annotations

import logging

import typer

from ugvedge import __version__
from ugvedge.config import parse_assignments
from ugvedge_cli import bench, config_cmd

app = typer.Typer(
    name="ugvedge",
    help="Edge offloading for a pair of cooperating warehouse UGVs.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(__version__)
        raise typer.Exit()


@app.callback()
def main(
    ctx: typer.Context,
    config: str | None = typer.Option(
        None, "--config", "-c", envvar="UGVEDGE_CONFIG", help="TOML or YAML settings file"
    ),
    set_: list[str] = typer.Option(
        [], "--set", help="override a setting, e.g. --set channel.mode=rayleigh (repeatable)"
    ),
    log_level: str = typer.Option("INFO", "--log-level", help="DEBUG, INFO, WARNING, ERROR"),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True),
) -> None:
    """Every default lives in one settings model; see `ugvedge config show`."""
    logging.basicConfig(
        level=getattr(logging, log_level.upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        overrides = parse_assignments(set_)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--set") from exc
    ctx.obj = {"config_file": config, "overrides": overrides}


app.add_typer(config_cmd.app, name="config")
app.add_typer(bench.app, name="bench")


@app.command("up")
def up() -> None:
    """Run the whole local stack (world, edge, proxy, UGV clients). Not built yet."""
    typer.echo(
        "ugvedge up is not built yet: it arrives with the distributed runtime "
        "(world, edge, proxy and UGV client processes). Meanwhile: `ugvedge --help`."
    )
    raise typer.Exit(1)


if __name__ == "__main__":
    app()
