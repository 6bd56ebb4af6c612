"""`ugvedge bench ...`: speed and size benchmarks, each writing JSON (`--json PATH`, `-` = stdout)."""

from __future__ import annotations

import typer

app = typer.Typer(help="Benchmarks (JSON output with --json PATH, '-' = stdout).", no_args_is_help=True)

# Each benchmark module registers its command on `app` when imported.
from ugvedge_cli.bench import codec  # noqa: E402,F401  (registers `bench codec`)
from ugvedge_cli.bench import encode  # noqa: E402,F401  (registers `bench encode`)
from ugvedge_cli.bench import sim  # noqa: E402,F401  (registers `bench sim`)
from ugvedge_cli.bench import edge  # noqa: E402,F401  (registers `bench edge`)
from ugvedge_cli.bench import proxy  # noqa: E402,F401  (registers `bench proxy`)
from ugvedge_cli.bench import bits  # noqa: E402,F401  (registers `bench bits`)
