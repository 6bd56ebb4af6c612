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
app.add_typer(__import__("ugvedge_cli.train_cmd", fromlist=["app"]).app, name="train")
app.command("world")(__import__("ugvedge_cli.world_cmd", fromlist=["world"]).world)
app.command("proxy")(__import__("ugvedge_cli.proxy_cmd", fromlist=["proxy"]).proxy)
app.command("edge")(__import__("ugvedge_cli.edge_cmd", fromlist=["edge"]).edge)
app.command("eval")(__import__("ugvedge_cli.eval_cmd", fromlist=["eval"]).eval_command)
app.command("render")(__import__("ugvedge_cli.render_cmd", fromlist=["r"]).render_command)
app.command("sweep")(__import__("ugvedge_cli.sweep_cmd", fromlist=["s"]).sweep_command)
app.command("plots")(__import__("ugvedge_cli.sweep_cmd", fromlist=["s"]).plots_command)
app.command("ugv")(__import__("ugvedge_cli.ugv_cmd", fromlist=["ugv"]).ugv)
app.command("up")(__import__("ugvedge_cli.up", fromlist=["up"]).up)
app.command("health")(__import__("ugvedge_cli.health_cmd", fromlist=["h"]).health)
app.command("loadtest")(__import__("ugvedge_cli.loadtest", fromlist=["x"]).loadtest)


if __name__ == "__main__":
    app()
