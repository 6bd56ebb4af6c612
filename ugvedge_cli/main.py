"""Entry point of the `ugvedge` console script: the gRPC runtime settings first (they must be in
the environment before any subcommand's module loads grpc), then the commands."""

# ruff: noqa: E402 - the imports below come after configure_grpc_runtime() on purpose
from __future__ import annotations

from ugvedge.grpc_runtime import configure_grpc_runtime

configure_grpc_runtime()

import logging

import typer

from ugvedge import __version__
from ugvedge.config import parse_assignments
from ugvedge_cli import (
    bench,
    channel_cmd,
    config_cmd,
    edge_cmd,
    eval_cmd,
    frontier_cmd,
    health_cmd,
    loadtest,
    proxy_cmd,
    render_cmd,
    sweep_cmd,
    train_cmd,
    ugv_cmd,
    up,
    world_cmd,
)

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
app.add_typer(channel_cmd.app, name="channel")
app.add_typer(train_cmd.app, name="train")
app.command("world")(world_cmd.world)
app.command("proxy")(proxy_cmd.proxy)
app.command("edge")(edge_cmd.edge)
app.command("eval")(eval_cmd.eval_command)
app.command("frontier")(frontier_cmd.frontier_command)
app.command("render")(render_cmd.render_command)
app.command("sweep")(sweep_cmd.sweep_command)
app.command("plots")(sweep_cmd.plots_command)
app.command("ugv")(ugv_cmd.ugv)
app.command("up")(up.up)
app.command("health")(health_cmd.health)
app.command("loadtest")(loadtest.loadtest)

if __name__ == "__main__":
    app()
