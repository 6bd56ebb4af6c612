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
- ``full``      k_max (no compression);
- ``budget:MS`` a latency-budget rule per UGV (a rule-based adaptive baseline for pi3): the
  largest k in k_min..k_max whose T_up = N_b(k) / r(g), r = B log2(1 + p g / N0), at the gain
  stamped on this slot's frame fits MS milliseconds; k_min if none fits. N_b(k) is the real
  serialized size of that role's frame with k values (``ugvedge.frames.frame_bits_for_k``) at
  a slot number of the longest varint an episode of up to 16383 slots uses, so the budget holds
  in every slot. The k is used in the next slot, so the rule bets that the gain stays where it
  was (it can under a channel with memory, not under ``levels``). A frame without a stamp (no
  proxy) counts as the best level of ``channel.levels_db``;
- ``budget:MS:KMIN`` the same rule with a floor: never below KMIN (k_min <= KMIN <= k_max), so
  a bad channel costs latency instead of leaving pi1/pi2 a feature too short to hold the box.

Strategies are pure and cheap (the training envs' evaluation imports them too); ``drl`` only
says it needs pi3, the batcher runs pi3 for the pairs that use it.
"""

from __future__ import annotations

import bisect
import functools
import hashlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from ugvedge.channel import ShannonChannel
from ugvedge.config import ROLES, ChannelSettings, Settings


class StrategyError(ValueError):
    """A strategy spec that cannot be parsed or is out of range."""


Gains = tuple[float | None, float | None]  # (front, rear) stamped gain in dB, None = no stamp
Ks = tuple[int, int]
BitsForK = Callable[[str, int], int]  # (role, k) -> N_b of that role's frame with k values
# slot number at which budget:MS sizes frames: the largest with a 2-byte varint, so N_b is the
# most any slot of an episode up to 16383 slots (default limit: 600) spends on its slot field
BUDGET_SIZING_SLOT = 16383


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


@dataclass(frozen=True)
class BudgetStrategy:
    """``budget:MS``: per UGV the largest k whose T_up at the stamped gain fits ``budget_ms``.

    ``bits_for_k`` is injected (the real frame size in ``parse_strategy``, a fake one in tests);
    its N_b per k is tabulated once per role, so ``choose`` is a bisection per UGV."""

    budget_ms: float
    k_min: int
    k_max: int
    channel: ChannelSettings
    bits_for_k: BitsForK = field(repr=False, compare=False)
    spec: str = ""
    needs_pi3: bool = False
    _bits: dict[str, tuple[int, ...]] = field(init=False, repr=False, compare=False)
    _link: ShannonChannel = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.budget_ms) and self.budget_ms > 0):
            raise StrategyError(f"budget:MS needs a finite MS > 0 ms, got {self.budget_ms}")
        if not 1 <= self.k_min <= self.k_max:
            raise StrategyError(f"need 1 <= k_min <= k_max, got {self.k_min}..{self.k_max}")
        tables: dict[str, tuple[int, ...]] = {}
        for role in ROLES:
            bits = tuple(int(self.bits_for_k(role, k)) for k in range(self.k_min, self.k_max + 1))
            if any(b1 < b0 for b0, b1 in zip(bits, bits[1:], strict=False)):
                # bisection needs N_b non-decreasing in k, which a frame of k values always is
                raise ValueError(f"bits_for_k must not decrease with k ({role}: {bits[:8]}...)")
            tables[role] = bits
        object.__setattr__(self, "_bits", tables)
        # the rate needs B, p and N0 only; the pair id keys gains, which this never draws
        object.__setattr__(self, "_link", ShannonChannel(self.channel, "budget"))
        if not self.spec:
            object.__setattr__(self, "spec", f"budget:{self.budget_ms:g}")

    @property
    def best_gain_db(self) -> float | None:
        """The gain an unstamped frame is taken to have: the best of ``channel.levels_db``."""
        levels = self.channel.levels_db
        return max(levels) if levels else None

    def k_for(self, role: str, gain_db: float | None) -> int:
        """The largest k of ``role`` whose T_up at ``gain_db`` is <= the budget (else k_min)."""
        if gain_db is None:
            gain_db = self.best_gain_db
            if gain_db is None:  # no levels to read a best one from: an unknown, good channel
                return self.k_max
        rate = self._link.rate_bps(gain_db)
        if not math.isfinite(rate) or rate <= 0.0:
            return self.k_max if rate == math.inf else self.k_min
        budget_s = self.budget_ms / 1000.0
        bits = self._bits[role]
        i = bisect.bisect_right(bits, budget_s * rate) - 1  # last k with N_b <= budget * r
        # settle rounding at the edge on the channel's own T_up, the figure the budget is for
        while i >= 0 and self._link.t_up_s(bits[i], gain_db) > budget_s:
            i -= 1
        while i + 1 < len(bits) and self._link.t_up_s(bits[i + 1], gain_db) <= budget_s:
            i += 1
        return self.k_min + i if i >= 0 else self.k_min

    def choose(self, *, pair_id: str, slot: int, gains_db: Gains, pi3_k: Ks | None) -> Ks:
        return self.k_for("front", gains_db[0]), self.k_for("rear", gains_db[1])


def frame_bits_function(dtype: str) -> BitsForK:
    """(role, k) -> N_b of the real uplink frame at ``BUDGET_SIZING_SLOT``.

    ``ugvedge.frames.frame_bits_for_k`` when the core has it; otherwise N_b is measured on a
    frame built by ``build_uplink_frame`` and sized by ``frame_bits`` (same figure, slower)."""
    from ugvedge import frames

    sized = getattr(frames, "frame_bits_for_k", None)
    if sized is not None:
        return functools.partial(_bits_from_formula, dtype=dtype)
    return functools.partial(_bits_from_built_frame, dtype=dtype)


def _bits_from_formula(role: str, k: int, *, dtype: str) -> int:
    from ugvedge.frames import frame_bits_for_k

    return int(frame_bits_for_k(role, k, dtype, slot=BUDGET_SIZING_SLOT))


def _bits_from_built_frame(role: str, k: int, *, dtype: str) -> int:
    import numpy as np

    from ugvedge.frames import build_uplink_frame, frame_bits

    frame = build_uplink_frame(
        role=role,
        slot=BUDGET_SIZING_SLOT,
        latent_z=np.zeros(int(k), dtype=np.float32),  # a frame's size depends on k, not values
        dtype=dtype,
        goal=(1.0, 1.0, 1.0) if role == "front" else None,
    )
    return int(frame_bits(frame))


def parse_strategy(
    spec: str,
    *,
    k_min: int,
    k_max: int,
    seed: int = 0,
    greedy_threshold_db: float = 0.0,
    channel: ChannelSettings | None = None,
    dtype: str = "float32",
    bits_for_k: BitsForK | None = None,
) -> KStrategy:
    """Parse a spec string (see the module docstring); StrategyError with a clear message.

    ``channel`` (B, p, N0, levels) and ``dtype`` only matter for ``budget:MS``; a caller whose
    settings may differ from the defaults passes its own (``ChannelSettings()`` otherwise).
    ``bits_for_k`` replaces the real frame size (tests)."""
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
    if name == "budget":
        ms_arg, has_floor, floor_arg = arg.partition(":")
        ms = _budget_arg(ms_arg, spec)
        floor = k_min
        if has_floor:
            floor = _int_arg(floor_arg, spec, "budget:MS:KMIN needs an integer KMIN")
            if not k_min <= floor <= k_max:
                raise StrategyError(f"budget:MS:KMIN needs {k_min} <= KMIN <= {k_max}, got {floor}")
        if dtype not in ("float32", "float16"):
            raise StrategyError(f"budget:MS needs dtype float32 or float16, got {dtype!r}")
        bits = bits_for_k if bits_for_k is not None else frame_bits_function(dtype)
        return BudgetStrategy(
            ms,
            floor,
            k_max,
            channel if channel is not None else ChannelSettings(),
            bits,
            spec=f"budget:{ms:g}:{floor}" if has_floor else "",
        )
    raise StrategyError(
        f"unknown strategy {spec!r}; use drl, fixed:K, random[:SEED], greedy[:DB], "
        "budget:MS[:KMIN] or full"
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


def _budget_arg(arg: str, spec: str) -> float:
    if not arg:
        raise StrategyError(
            f"budget:MS needs a latency budget in milliseconds, e.g. budget:20, got {spec!r}"
        )
    try:
        value = float(arg)
    except ValueError:
        raise StrategyError(f"budget:MS needs a number of milliseconds, got {spec!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise StrategyError(f"budget:MS needs a finite MS > 0 milliseconds, got {spec!r}")
    return value


def initial_k(strategy: KStrategy, default_k: int) -> int:
    """The k a UGV uses for its first frame (Join reply): fixed strategies' own k, else the
    configured initial k."""
    if isinstance(strategy, FixedStrategy):
        return strategy.k
    return default_k


def strategy_from_settings(spec: str, settings: Settings) -> KStrategy:
    """``parse_strategy`` with everything a strategy reads taken from ``settings`` (k range,
    the random strategy's seed, greedy's threshold, and budget's channel and dtype): the one
    way the edge, evaluation and the command line build a strategy."""
    c = settings.codec
    return parse_strategy(
        spec,
        k_min=c.k_min,
        k_max=c.k_max,
        seed=settings.edge.strategy_seed,
        greedy_threshold_db=settings.edge.greedy_threshold_db,
        channel=settings.channel,
        dtype=c.dtype,
    )
