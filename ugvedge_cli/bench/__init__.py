"""`ugvedge bench ...`: speed and size benchmarks, each writing JSON (`--json PATH`, `-` =
stdout)."""

from __future__ import annotations

import typer

app = typer.Typer(
    help="Benchmarks (JSON output with --json PATH, '-' = stdout).", no_args_is_help=True
)

# Each benchmark module registers its command on `app` when imported.
from ugvedge_cli.bench import bits, codec, edge, encode, proxy, sim, slot  # noqa: E402,F401
