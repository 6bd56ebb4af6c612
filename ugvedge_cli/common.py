"""Helpers every subcommand shares: effective settings, JSON output, clean CLI errors."""

from __future__ import annotations

import json
import signal
import sys
from pathlib import Path
from typing import Any, NoReturn

import typer

from ugvedge.config import Settings, load_settings


def settings_from(ctx: typer.Context, **overrides: Any) -> Settings:
    """Effective settings of this invocation, with a command's own flags merged on top.

    ``overrides`` is a nested dict fragment (e.g. ``service={"edge_port": 50061}``); ``None``
    values are dropped so that unset flags keep the configured value.
    """
    root = ctx.find_root()
    obj = root.obj or {}
    merged: dict[str, Any] = _clean(dict(obj.get("overrides", {})))
    for section, values in overrides.items():
        if isinstance(values, dict):
            vals = {k: v for k, v in values.items() if v is not None}
            if vals:
                merged.setdefault(section, {}).update(vals)
        elif values is not None:
            merged[section] = values
    try:
        return load_settings(obj.get("config_file"), merged)
    except (ValueError, FileNotFoundError) as exc:
        fail(f"invalid configuration: {exc}")


def _clean(d: dict[str, Any]) -> dict[str, Any]:
    return {k: (_clean(v) if isinstance(v, dict) else v) for k, v in d.items()}


def write_json(result: Any, path: str | None) -> None:
    """Write ``result`` as JSON to ``path`` (``-`` = stdout); do nothing when ``path`` is None."""
    if path is None:
        return
    text = json.dumps(result, indent=2, sort_keys=False, default=_default)
    if path == "-":
        sys.stdout.write(text + "\n")
        sys.stdout.flush()
    else:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text + "\n")


def _default(o: Any) -> Any:
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def fail(message: str, code: int = 2) -> NoReturn:
    """Print a clear error to stderr and exit with ``code``."""
    typer.secho(f"error: {message}", err=True, fg=typer.colors.RED)
    raise typer.Exit(code)


def _sigterm_exit(signum: int, frame: Any) -> None:
    raise SystemExit(128 + signum)


def exit_cleanly_on_sigterm(ctx: typer.Context) -> None:
    """For commands that start processes: SIGTERM raises SystemExit(143) in the main thread
    instead of ending the process at once, so their ``with``/``finally`` blocks stop what they
    started (a ``Launcher``'s servers) and multiprocessing's exit handler ends the daemonic
    workers (load generators); the previous handler is back when the command's context closes."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return
    previous = signal.signal(signal.SIGTERM, _sigterm_exit)
    ctx.call_on_close(lambda: signal.signal(signal.SIGTERM, previous))


def frozen_control_paths(
    settings: Settings, pi1: str | None, pi2: str | None, who: str
) -> tuple[str, str]:
    """The pi1/pi2 zips a pi3 run freezes: the ones given, else the registered ones (a clear
    CLI error naming ``who`` when none is registered)."""
    from ugvedge.artifacts import ArtifactError, ArtifactStore

    store = ArtifactStore(settings.paths.models_dir)
    names = settings.edge.policy_artifacts
    try:
        return pi1 or str(store.path(names["pi1"])), pi2 or str(store.path(names["pi2"]))
    except ArtifactError as exc:
        fail(f"{who} needs pi1/pi2: {exc} (run `ugvedge train phase1` or pass --pi1/--pi2)")
