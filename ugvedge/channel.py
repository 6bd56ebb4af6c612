"""The uplink model shared by the proxy and the in-process training env (DESIGN.md section 6).

r = B log2(1 + p g / N0) and T_up = bits / r. The channel gain g of one UGV in one slot is a pure
function of (channel seed, pair id, role, slot) — plus the UGV's position in ``rayleigh`` mode — so
any process (the proxy, the training env, a test) computes the same g for the same slot without
sharing state, whatever slots it asked for before.

Gain modes (``channel.mode``; docs/CHANNEL.md has the figures and the calibration):

- ``markov`` (default): the levels ``levels_db`` (sorted) are the states of a finite-state Markov
  channel per UGV. Each slot the state stays with probability p = ``stay_prob``, else moves one
  level up or down with probability (1 - p) / 2 each; at the lowest (highest) level the move that
  would leave the range keeps the state. Every column of that transition matrix sums to 1 (an
  inner state is entered from itself with p and from each neighbour with (1 - p) / 2; an end
  state from itself with p + (1 - p) / 2 and from its one neighbour with (1 - p) / 2), so the
  matrix is doubly stochastic and its stationary law is the uniform one of the paper's levels.
  Mean dwell: 1 / (1 - p) slots on an inner level, 2 / (1 - p) at an end. g(t) thus predicts
  g(t + 1), the slot in which the k that pi3 picks from g(t) is used.
- ``levels``: the paper's literal experiment, g i.i.d. uniform over ``levels_db`` per slot. Kept
  for comparison: under it no k policy can use g.
- ``rayleigh``: gain_dB = -10 alpha log10(d / d_ref) + S(x, y) + F_dB, with d the UGV's distance
  to ``access_point_xy`` (clipped below at ``min_distance_m``), d_ref =
  ``reference_distance_m``, S a zero-mean Gaussian shadowing field in dB with Gudmundson's
  exponential correlation sigma^2 exp(-|dr| / d_c) (``shadowing_sigma_db``,
  ``shadowing_decorrelation_m``) and F_dB = 10 log10 of a unit-mean exponential power (Rayleigh
  amplitude). S is one field per (channel seed, pair), shared by both UGVs and evaluated at each
  UGV's own position: shadowing belongs to the place. F is i.i.d. per (role, slot): at 2.4 GHz
  (lambda = 0.125 m), 0.5 m/s and 0.1 s slots the Jakes amplitude correlation between slots is
  J0(2 pi v tau / lambda) = J0(2.5) = -0.05, i.e. none.

Slots restart at 0 every episode, so one channel seed would give every episode the same gain (and
loss) sequence. Both the proxy and the in-process pair therefore run the channel of
``episode_channel(settings, layout seed)``: the proxy reads the layout seed from the frame
(``UplinkFrame.emulation.episode_seed``), the in-process pair knows it from its reset.

Randomness: Philox counter-based generators keyed by a BLAKE2b hash of those values, read through
``random_raw`` (the raw bit stream of a numpy BitGenerator is guaranteed stable across numpy
versions, unlike ``Generator`` distribution methods) and turned into uniforms in (0, 1) here;
normals come from those uniforms by Box-Muller. Streams: "gain" (levels' draw, rayleigh's fading),
"loss", "markov" (one stream per (seed, pair, role, block of ``MARKOV_BLOCK_SLOTS`` slots)) and
"shadowing" (the field's features, per (seed, pair)).

The Markov path is defined on every integer slot at once by coupling from the past (Propp and
Wilson): the moves D_t in {-1, 0, +1} are fixed functions of (key, t), every state follows
x_{t+1} = clamp(x_t + D_t), and the state at slot t is the one that all starting states reach when
the chain is started far enough before t (started early enough, the top and the bottom start
coalesce; the composition is then constant and does not change if started earlier still). This
makes the chain stationary from slot 0 on — the state at slot 0 is an exact draw from the uniform
law — and lets any slot, even one far beyond an episode (the proxy takes any uint32 slot from a
frame), be computed from a few blocks around it instead of every slot before it.
"""

from __future__ import annotations

import hashlib
import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from ugvedge.config import ROLES, ChannelSettings

_TWO_POW_53 = float(2**53)

MARKOV_BLOCK_SLOTS = 1024
"""Slots per block of Markov moves: one Philox stream and one cached path per block; an episode
(600 slots at most) lies in block 0, so its path costs one block plus the look-back."""

SHADOWING_FEATURES = 256
"""Random Fourier features of the shadowing field: the field at a point is a sum of this many
independent cosines, close enough to Gaussian (excess kurtosis -1.5 / N) that its marginal is the
log-normal shadowing the model names, and cheap (one 256-term sum per gain)."""

_MAX_CACHED_BLOCKS = 16  # Markov paths kept per channel (LRU): an episode uses one per role


@dataclass(frozen=True)
class ChannelSample:
    """What the proxy stamps into a frame: gain, rate, bits on air and the resulting delay."""

    gain_db: float
    rate_bps: float
    bits: int
    t_up_s: float


EPISODE_SEED_STRIDE = 1_000_003  # > every layout seed in use: (channel, layout) seeds never collide


def episode_channel(channel: ChannelSettings, layout_seed: int) -> ChannelSettings:
    """The channel settings of one episode: channel seed = ``channel.seed * 1_000_003 + layout
    seed``, so every episode (layout seed) has its own gain and loss sequence. The one function
    the proxy (per frame's ``episode_seed``) and the in-process pair (per reset) both use."""
    seed = int(layout_seed)
    if seed < 0:
        raise ValueError(f"layout_seed must be >= 0, got {layout_seed}")
    return channel.model_copy(update={"seed": int(channel.seed) * EPISODE_SEED_STRIDE + seed})


def _philox(*key: object) -> np.random.Philox:
    """A Philox bit generator keyed by a BLAKE2b hash of ``key`` (the same in any process)."""
    text = "\x1f".join(str(part) for part in key).encode()
    digest = hashlib.blake2b(text, digest_size=16).digest()
    return np.random.Philox(key=np.frombuffer(digest, dtype="<u8").astype(np.uint64))


def stable_uniform(*key: object) -> float:
    """A uniform draw in the open interval (0, 1), a pure function of ``key`` in any process."""
    raw = int(_philox(*key).random_raw())
    return ((raw >> 11) + 0.5) / _TWO_POW_53


def stable_uniforms(n: int, *key: object) -> np.ndarray:
    """``n`` uniform draws in (0, 1) from the stream of ``key``: the first equals
    ``stable_uniform(*key)``, and a shorter request is a prefix of a longer one."""
    raw = np.asarray(_philox(*key).random_raw(int(n)), dtype=np.uint64)
    return ((raw >> np.uint64(11)).astype(np.float64) + 0.5) / _TWO_POW_53


def db_to_linear(gain_db: float) -> float:
    return 10.0 ** (gain_db / 10.0)


def linear_to_db(gain: float) -> float:
    return 10.0 * math.log10(gain)


class ShannonChannel:
    """The uplink of one UGV pair: per-(role, slot) gain, Shannon rate, T_up and frame loss.

    Derived data — the Markov paths of the blocks asked for and the shadowing field's features —
    is cached on the instance; it is a function of the settings and the pair id, so a cache hit
    and a fresh computation give the same numbers."""

    def __init__(self, settings: ChannelSettings, pair_id: str) -> None:
        if not pair_id:
            raise ValueError("pair_id must be a non-empty string")
        self.settings = settings
        self.pair_id = pair_id
        if settings.mode in ("levels", "markov") and not settings.levels_db:
            raise ValueError(
                f"channel.levels_db must list at least one gain level in {settings.mode} mode"
            )
        self._states_db = np.asarray(sorted(settings.levels_db), dtype=np.float64)
        self._blocks: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self._features: tuple[np.ndarray, np.ndarray, float] | None = None

    # -- gains -------------------------------------------------------------------------------
    def gain_db(
        self, role: str, slot: int, position_xy: tuple[float, float] | None = None
    ) -> float:
        """g(t) of ``role`` in ``slot`` in dB; ``position_xy`` (world metres) is needed in rayleigh
        mode and ignored in the other modes."""
        _check_role(role)
        s = self.settings
        slot = int(slot)
        if s.mode == "markov":
            return float(self._states_db[self._markov_state(role, slot)])
        u = stable_uniform("gain", s.seed, self.pair_id, role, slot)
        if s.mode == "levels":
            levels = s.levels_db
            return float(levels[min(int(u * len(levels)), len(levels) - 1)])
        if position_xy is None:
            raise ValueError("rayleigh channel mode needs the UGV's position_xy to compute d")
        fading = -math.log(u)  # unit-mean exponential power (Rayleigh amplitude), u in (0, 1)
        return self.local_mean_gain_db(position_xy) + linear_to_db(fading)

    def local_mean_gain_db(self, position_xy: tuple[float, float]) -> float:
        """Rayleigh mode without the fading: path loss + shadowing at ``position_xy``, in dB.
        Fading has unit mean power, so this is the mean of g (in linear power) at that place."""
        x, y = float(position_xy[0]), float(position_xy[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"position_xy must be finite, got {position_xy!r}")
        s = self.settings
        d = math.hypot(x - s.access_point_xy[0], y - s.access_point_xy[1])
        return float(self.path_loss_gain_db(d)) + float(self.shadowing_db(np.array([[x, y]]))[0])

    def path_loss_gain_db(self, distance_m: float | np.ndarray) -> float | np.ndarray:
        """-10 alpha log10(max(d, min_distance_m) / reference_distance_m): 0 dB at d_ref."""
        s = self.settings
        d = np.maximum(np.asarray(distance_m, dtype=np.float64), s.min_distance_m)
        out = -10.0 * s.alpha * np.log10(d / s.reference_distance_m)
        return float(out) if out.ndim == 0 else out

    def shadowing_db(self, xy: np.ndarray) -> np.ndarray:
        """The shadowing field S at the points ``xy`` (shape (n, 2), metres), in dB.

        Random Fourier features: S(r) = sigma sqrt(2 / N) sum_i cos(w_i . r + phi_i), phi_i
        uniform on [0, 2 pi), w_i drawn from the spectral density of the covariance
        sigma^2 exp(-|dr| / d_c). In 2-D that density is the bivariate Cauchy law of scale
        1 / d_c (its characteristic function is exp(-|dr| / d_c)), drawn as w = g / (d_c |u|),
        g ~ N(0, I2), u ~ N(0, 1). Then E[S(r) S(r + dr)] = sigma^2 E[cos(w . dr)] =
        sigma^2 exp(-|dr| / d_c) over the field's draws (per (seed, pair))."""
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        w, phase, amp = self._shadowing_features()
        if amp == 0.0:
            return np.zeros(len(pts))
        return amp * np.cos(pts @ w.T + phase).sum(axis=1)

    def _shadowing_features(self) -> tuple[np.ndarray, np.ndarray, float]:
        if self._features is None:
            s = self.settings
            n = SHADOWING_FEATURES
            u = stable_uniforms(5 * n, "shadowing", s.seed, self.pair_id).reshape(5, n)
            r = np.sqrt(-2.0 * np.log(u[0]))
            g = np.stack([r * np.cos(2 * np.pi * u[1]), r * np.sin(2 * np.pi * u[1])], axis=1)
            z = np.sqrt(-2.0 * np.log(u[2])) * np.cos(2 * np.pi * u[3])
            w = g / (s.shadowing_decorrelation_m * np.maximum(np.abs(z), 1e-300))[:, None]
            amp = s.shadowing_sigma_db * math.sqrt(2.0 / n)
            self._features = (w, 2 * np.pi * u[4], amp)
        return self._features

    # -- the Markov chain --------------------------------------------------------------------
    def markov_states(self, role: str, start: int, stop: int) -> np.ndarray:
        """Markov state indices (0 = lowest level) of ``role`` for slots ``start``..``stop - 1``
        (int8); the same numbers ``gain_db`` uses in markov mode, whatever the mode."""
        _check_role(role)
        start, stop = int(start), int(stop)
        if stop < start:
            raise ValueError(f"stop must be >= start, got {start}..{stop}")
        b = MARKOV_BLOCK_SLOTS
        parts = [self._markov_block(role, blk) for blk in range(start // b, -(-stop // b))]
        if not parts:
            return np.zeros(0, dtype=np.int8)
        first = (start // b) * b
        return np.concatenate(parts)[start - first : stop - first]

    def _markov_state(self, role: str, slot: int) -> int:
        blk, i = divmod(slot, MARKOV_BLOCK_SLOTS)
        return int(self._markov_block(role, blk)[i])

    def _markov_block(self, role: str, blk: int) -> np.ndarray:
        """States of block ``blk`` (cached): coupling from the past gives its first state, the
        block's own moves the rest (module docstring)."""
        key = (role, blk)
        path = self._blocks.get(key)
        if path is not None:
            self._blocks.move_to_end(key)
            return path
        top = len(self._states_db) - 1
        # The composition of the blocks blk - m .. blk - 1, as x -> clamp(x + a, lo, hi): lo
        # (hi) is where the bottom (top) start ends; all starts agree once lo == hi.
        a, lo, hi = 0, 0, top
        j = blk
        while lo != hi:
            j -= 1
            a0, lo0, hi0 = _clamp_walk_map(self._markov_moves(role, j), top)
            # block j runs first: clamp(clamp(x + a0, lo0, hi0) + a, lo, hi)
            a, lo, hi = a0 + a, min(max(lo0 + a, lo), hi), min(max(hi0 + a, lo), hi)
        path = _clamp_walk_path(lo, self._markov_moves(role, blk), top)
        self._blocks[key] = path
        if len(self._blocks) > _MAX_CACHED_BLOCKS:
            self._blocks.popitem(last=False)
        return path

    def _markov_moves(self, role: str, blk: int) -> np.ndarray:
        """D_t of the slots of block ``blk``: 0 with probability p, +1 and -1 with (1 - p) / 2."""
        s = self.settings
        u = stable_uniforms(MARKOV_BLOCK_SLOTS, "markov", s.seed, self.pair_id, role, blk)
        p = s.stay_prob
        moves = np.zeros(MARKOV_BLOCK_SLOTS, dtype=np.int8)
        moves[u >= p] = 1
        moves[u >= p + 0.5 * (1.0 - p)] = -1
        return moves

    # -- rate and delay ----------------------------------------------------------------------
    def rate_bps(self, gain_db: float) -> float:
        """Shannon rate B log2(1 + p g / N0) in bit/s."""
        s = self.settings
        snr = s.power_w * db_to_linear(float(gain_db)) / s.noise_w
        return s.bandwidth_hz * math.log2(1.0 + snr)

    def t_up_s(self, bits: int, gain_db: float) -> float:
        """Uplink latency of ``bits`` at ``gain_db``: bits / r (inf if the rate underflows to 0)."""
        if bits < 0:
            raise ValueError(f"bits must be >= 0, got {bits}")
        rate = self.rate_bps(gain_db)
        if rate <= 0.0:
            return math.inf
        return bits / rate

    def sample(
        self, role: str, slot: int, bits: int, position_xy: tuple[float, float] | None = None
    ) -> ChannelSample:
        """Gain, rate and T_up of one frame of ``bits`` bits — what the proxy stamps."""
        g = self.gain_db(role, slot, position_xy)
        rate = self.rate_bps(g)
        return ChannelSample(gain_db=g, rate_bps=rate, bits=int(bits), t_up_s=self.t_up_s(bits, g))

    # -- loss --------------------------------------------------------------------------------
    def lost(self, role: str, slot: int) -> bool:
        """Whether ``role``'s frame of ``slot`` is dropped (probability ``loss_prob``)."""
        _check_role(role)
        p = self.settings.loss_prob
        if p <= 0.0:
            return False
        return stable_uniform("loss", self.settings.seed, self.pair_id, role, int(slot)) < p


def markov_transition_matrix(n_levels: int, stay_prob: float) -> np.ndarray:
    """The markov mode's transition matrix P[i, j] = P(next = j | now = i) (module docstring);
    the sampler draws moves directly, this is its closed form for tests and docs."""
    if n_levels < 1 or not 0.0 <= stay_prob < 1.0:
        raise ValueError(f"need n_levels >= 1 and 0 <= stay_prob < 1, got {n_levels}, {stay_prob}")
    move = 0.5 * (1.0 - stay_prob)
    m = np.zeros((n_levels, n_levels))
    for i in range(n_levels):
        m[i, i] += stay_prob
        m[i, min(i + 1, n_levels - 1)] += move
        m[i, max(i - 1, 0)] += move
    return m


def _clamp_walk_map(moves: np.ndarray, top: int) -> tuple[int, int, int]:
    """The composition of x -> clamp(x + D_t, 0, top) over ``moves``, as (a, lo, hi) with
    map(x) = clamp(x + a, lo, hi): a is the sum of the moves, lo (hi) the end of the walk that
    starts at 0 (top). A composition of clamped shifts is a clamped shift, which keeps this to
    the block's nonzero moves (one in 1 / (1 - p) slots) in a plain loop."""
    a, lo, hi = 0, 0, top
    for d in moves[moves != 0].tolist():
        a += d
        lo = min(max(lo + d, 0), top)
        hi = min(max(hi + d, 0), top)
    return a, lo, hi


def _clamp_walk_path(x0: int, moves: np.ndarray, top: int) -> np.ndarray:
    """States x_0 = ``x0``, x_{t+1} = clamp(x_t + D_t, 0, top) for the slots of ``moves``."""
    at = np.flatnonzero(moves)
    states = [x0]
    x = x0
    for d in moves[at].tolist():
        x = min(max(x + d, 0), top)
        states.append(x)
    # x_t = the state after the moves of slots < t
    n_before = np.searchsorted(at, np.arange(len(moves)), side="left")
    return np.asarray(states, dtype=np.int8)[n_before]


def _check_role(role: str) -> None:
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
