"""Sessions: Join hands out a token bound to one (pair, role); every frame must carry it.

Tokens are ``secrets.token_urlsafe(24)`` (192 random bits, 32 characters). A new Join for the
same (pair, role) replaces the old token (a restarted UGV rejoins; the stale one stops working).
Each session also keeps the slot-order state of its role: slots strictly increase within an
episode, a repeat of the last slot is a duplicate (dropped and counted, e.g. a resend after a
reconnect), an older slot is out of order (refused), and slot 0 after a later slot opens a new
episode (the world resets the slot clock on reset).
"""

from __future__ import annotations

import re
import secrets
import time
from dataclasses import dataclass, field
from enum import Enum

from ugvedge.frames import SESSION_TOKEN_CHARS

PAIR_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


class SlotOrder(Enum):
    NEXT = "next"  # strictly newer than the last accepted slot
    DUPLICATE = "duplicate"  # same slot as the last accepted one
    OUT_OF_ORDER = "out_of_order"  # older than the last accepted one
    RESTART = "restart"  # slot 0 after a later slot: a new episode


@dataclass
class Session:
    token: str
    pair_id: str
    role: str
    created_at: float = field(default_factory=time.time)
    last_slot: int | None = None

    def classify(self, slot: int) -> SlotOrder:
        """Where ``slot`` stands relative to the last slot accepted on this session."""
        last = self.last_slot
        if last is None or slot > last:
            return SlotOrder.NEXT
        if slot == last:
            return SlotOrder.DUPLICATE
        if slot == 0:
            return SlotOrder.RESTART
        return SlotOrder.OUT_OF_ORDER


class SessionRegistry:
    """Token -> Session, one live session per (pair, role)."""

    def __init__(self) -> None:
        self._by_token: dict[str, Session] = {}
        self._by_key: dict[tuple[str, str], Session] = {}

    def join(self, pair_id: str, role: str) -> Session:
        token = secrets.token_urlsafe(24)
        assert len(token) == SESSION_TOKEN_CHARS
        old = self._by_key.get((pair_id, role))
        if old is not None:
            self._by_token.pop(old.token, None)
        sess = Session(token=token, pair_id=pair_id, role=role)
        self._by_token[token] = sess
        self._by_key[(pair_id, role)] = sess
        return sess

    def lookup(self, token: str) -> Session | None:
        if len(token) != SESSION_TOKEN_CHARS:
            return None
        return self._by_token.get(token)

    def for_pair(self, pair_id: str) -> dict[str, Session]:
        return {role: s for (p, role), s in self._by_key.items() if p == pair_id}

    def __len__(self) -> int:
        return len(self._by_token)


def valid_pair_id(pair_id: str) -> bool:
    """1-64 characters of [A-Za-z0-9._-], not starting with punctuation (safe in URLs/logs)."""
    return bool(PAIR_ID_RE.match(pair_id))
