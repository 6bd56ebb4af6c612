"""Command-line flags generated from a settings section, so that a default lives only in the
settings model (ugvedge/config.py): `ugvedge train phase1 | phase2 | phase1-ppo` use it."""

from __future__ import annotations

from typing import Annotated, Any

import typer


def _cli_type(annotation: Any) -> tuple[Any, Any, str]:
    """(click-facing type, parser of the flag's value, help suffix) of a settings field's type.

    Scalars map to themselves; a Literal to a string that the settings model validates; an
    optional X to X (None stays reachable through --set); a tuple to a comma-separated list."""
    import types
    import typing

    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if annotation in (int, float, str, bool):
        return annotation, lambda v: v, ""
    if origin is typing.Literal:
        return str, lambda v: v, f" (one of: {', '.join(map(str, args))})"
    if origin in (typing.Union, types.UnionType) and type(None) in args:
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _cli_type(inner[0])
    if origin is tuple and args:
        elem = args[0]
        return (
            str,
            lambda v: [elem(x.strip()) for x in str(v).split(",") if x.strip()],
            " (comma-separated)",
        )
    raise TypeError(f"no command-line form for a settings field of type {annotation!r}")


def settings_flags(
    section: str,
    model: Any,
    *,
    only: tuple[str, ...] | None = None,
    exclude: tuple[str, ...] = (),
) -> Any:
    """Decorator: one flag per field of the settings section ``model`` (``--field-name``), its
    help and default taken from the field, so a default lives only in ugvedge/config.py. The
    command receives the set flags as ``settings_overrides`` ({section: {field: value}}) for
    ``settings_from``; an unset flag (None) keeps the configured value."""
    import functools
    import inspect

    def deco(fn: Any) -> Any:
        own = list(inspect.signature(fn, eval_str=True).parameters.values())
        generated: list[inspect.Parameter] = []
        parsers: dict[str, Any] = {}
        for name, f in model.model_fields.items():
            if (only is not None and name not in only) or name in exclude:
                continue
            typ, parse, extra = _cli_type(f.annotation)
            default = f.default
            shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
            flag = "--" + name.replace("_", "-")
            if typ is bool:
                flag += "/--no-" + name.replace("_", "-")
            opt = typer.Option(
                flag,
                help=f"{f.description or name}{extra}; setting {section}.{name}, default {shown}",
                show_default=False,
            )
            generated.append(
                inspect.Parameter(
                    name,
                    inspect.Parameter.KEYWORD_ONLY,
                    default=None,
                    annotation=Annotated[typ | None, opt],
                )
            )
            parsers[name] = parse

        @functools.wraps(fn)
        def wrapper(ctx: typer.Context, **kw: Any) -> Any:
            vals = {n: parsers[n](kw[n]) for n in parsers if kw.get(n) is not None}
            for n in parsers:
                kw.pop(n, None)
            return fn(ctx, settings_overrides={section: vals}, **kw)

        rest = [
            p.replace(kind=inspect.Parameter.KEYWORD_ONLY)
            for p in own[1:]
            if p.name != "settings_overrides"
        ]
        params = [own[0], *generated, *rest]
        wrapper.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
        wrapper.__annotations__ = {p.name: p.annotation for p in params}
        del wrapper.__wrapped__  # typer reads __signature__, not fn's own
        return wrapper

    return deco
