"""The episode schema, written once: the store's ``EpisodeRecord`` (edge_service/store.py) is the
definition; the admin API's ``Episode`` model is derived from it (the same fields, types and
order), without what only the store keeps (``replica``, the edge replica that stored it), and
with ``id`` first and required (a stored episode always has one)."""

from __future__ import annotations

from dataclasses import fields
from typing import Any, get_type_hints

from pydantic import BaseModel, create_model

from edge_service.store import EpisodeRecord

STORE_ONLY = ("replica",)


def api_model(record: type, name: str, *, store_only: tuple[str, ...] = STORE_ONLY) -> Any:
    """A pydantic model of the dataclass ``record``'s fields, ``id: int`` first, every field
    required, ``store_only`` left out."""
    hints = get_type_hints(record)
    spec: dict[str, Any] = {"id": (int, ...)}
    for f in fields(record):
        if f.name != "id" and f.name not in store_only:
            spec[f.name] = (hints[f.name], ...)
    model: type[BaseModel] = create_model(name, **spec)
    return model


Episode = api_model(EpisodeRecord, "Episode")
