"""k strategies: how the edge picks (k_front, k_rear) for a pair's next slot.

Spec strings (what the admin API, settings and the CLI accept):

- ``drl``       pi3's deterministic action + 1 (the paper's method);
- ``fixed:K``   K for both UGVs, k_min <= K <= k_max;
- ``random`` / ``random:SEED``  uniform in k_min..k_max per (seed, pair, slot, role), so a rerun
  with the same seed picks the same k whatever the timing;
- ``greedy`` / ``greedy:DB``  a channel-threshold rule per UGV on the gain the proxy stamped on
  this slot's frame: k_max when g >= DB (default settings.edge.greedy_threshold_db), k_min below.
  A good channel makes the full feature cheap, a bad one makes every bit expensive, so it sends
  all or almost nothing. A frame without a stamp (no proxy) counts as a good channel;
- ``full``      k_max (no compression).

Strategies are pure and cheap (the training envs' evaluation imports them too); ``drl`` only
says it needs pi3, the batcher runs pi3 for the pairs that use it.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Protocol


class StrategyError(ValueError):
    """A strategy spec that cannot be parsed or is out of range."""


Gains = tuple[float | None, float | None]  # (front, rear) stamped gain in dB, None = no stamp
Ks = tuple[int, int]


class KStrategy(Protocol):
    @property
    def spec(self) -> str: ...

    @property
    def needs_pi3(self) -> bool: ...

    def choose(self, *, pair_id: str, slot: int, gains_db: Gains, pi3_k: Ks | None) -> Ks: ...


@dataclass(frozen=True)
class DrlStrategy:
    k_min: int
    k_max: int
    spec: str = "drl"
    needs_pi3: bool = True

    def choose(self, *, pair_id: str, slot: int, gains_db: Gains, pi3_k: Ks | None) -> Ks:
        if pi3_k is None:
            raise RuntimeError("drl strategy needs pi3's output")
        lo, hi = self.k_min, self.k_max
        kf, kr = int(pi3_k[0]), int(pi3_k[1])
        return (lo if kf < lo else hi if kf > hi else kf), (
            lo if kr < lo else hi if kr > hi else kr
        )


@dataclass(frozen=True)
class FixedStrategy:
    k: int
    spec: str
    needs_pi3: bool = False

    def choose(self, *, pair_id: str, slot: int, gains_db: Gains, pi3_k: Ks | None) -> Ks:
        return self.k, self.k


@dataclass(frozen=True)
class RandomStrategy:
    seed: int
    k_min: int
    k_max: int
    spec: str
    needs_pi3: bool = False

    def _draw(self, pair_id: str, slot: int, role: str) -> int:
        digest = hashlib.blake2b(
            f"{self.seed}|{pair_id}|{slot}|{role}".encode(), digest_size=8
        ).digest()
        return self.k_min + int.from_bytes(digest, "little") % (self.k_max - self.k_min + 1)

    def choose(self, *, pair_id: str, slot: int, gains_db: Gains, pi3_k: Ks | None) -> Ks:
        return self._draw(pair_id, slot, "front"), self._draw(pair_id, slot, "rear")


@dataclass(frozen=True)
class GreedyStrategy:
    threshold_db: float
    k_min: int
    k_max: int
    spec: str
    needs_pi3: bool = False

    def _pick(self, gain_db: float | None) -> int:
        if gain_db is None or gain_db >= self.threshold_db:
            return self.k_max
        return self.k_min

    def choose(self, *, pair_id: str, slot: int, gains_db: Gains, pi3_k: Ks | None) -> Ks:
        return self._pick(gains_db[0]), self._pick(gains_db[1])


def parse_strategy(
    spec: str,
    *,
    k_min: int,
    k_max: int,
    seed: int = 0,
    greedy_threshold_db: float = 0.0,
) -> KStrategy:
    """Parse a spec string (see the module docstring); StrategyError with a clear message."""
    if not isinstance(spec, str):
        raise StrategyError(f"strategy must be a string, got {type(spec).__name__}")
    s = spec.strip().lower()
    name, _, arg = s.partition(":")
    if name == "drl" and not arg:
        return DrlStrategy(k_min, k_max)
    if name == "full" and not arg:
        return FixedStrategy(k_max, spec="full")
    if name == "fixed":
        k = _int_arg(arg, spec, "fixed:K needs an integer K")
        if not k_min <= k <= k_max:
            raise StrategyError(f"fixed:K needs {k_min} <= K <= {k_max}, got {k}")
        return FixedStrategy(k, spec=f"fixed:{k}")
    if name == "random":
        rseed = _int_arg(arg, spec, "random:SEED needs an integer seed") if arg else seed
        return RandomStrategy(rseed, k_min, k_max, spec=f"random:{rseed}" if arg else "random")
    if name == "greedy":
        thr = _float_arg(arg, spec) if arg else greedy_threshold_db
        return GreedyStrategy(thr, k_min, k_max, spec=f"greedy:{thr:g}" if arg else "greedy")
    raise StrategyError(
        f"unknown strategy {spec!r}; use drl, fixed:K, random[:SEED], greedy[:DB] or full"
    )


def _int_arg(arg: str, spec: str, why: str) -> int:
    try:
        return int(arg)
    except ValueError:
        raise StrategyError(f"{why}, got {spec!r}") from None


def _float_arg(arg: str, spec: str) -> float:
    try:
        value = float(arg)
    except ValueError:
        raise StrategyError(f"greedy:DB needs a number of dB, got {spec!r}") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise StrategyError(f"greedy:DB needs a finite number, got {spec!r}")
    return value


def initial_k(strategy: KStrategy, default_k: int) -> int:
    """The k a UGV uses for its first frame (Join reply): fixed strategies' own k, else the
    configured initial k."""
    if isinstance(strategy, FixedStrategy):
        return strategy.k
    return default_k
