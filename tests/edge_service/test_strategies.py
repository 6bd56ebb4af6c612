"""k strategies: spec parsing, ranges, determinism and the greedy rule."""

from __future__ import annotations

import pytest

from edge_service.strategies import StrategyError, initial_k, parse_strategy


def parse(spec: str, **kw):
    return parse_strategy(spec, k_min=1, k_max=127, **kw)


def choose(s, slot=0, gains=(None, None), pi3=None, pair="p"):
    return s.choose(pair_id=pair, slot=slot, gains_db=gains, pi3_k=pi3)


def test_specs_and_their_choices() -> None:
    assert choose(parse("full")) == (127, 127)
    assert choose(parse("fixed:20")) == (20, 20) and parse(" FIXED:20 ").spec == "fixed:20"
    drl = parse("drl")
    assert drl.needs_pi3 and choose(drl, pi3=(3, 200)) == (3, 127)
    with pytest.raises(RuntimeError):
        choose(drl)
    assert initial_k(parse("fixed:9"), 127) == 9 and initial_k(drl, 127) == 127


@pytest.mark.parametrize(
    "spec",
    [
        "",
        "fixed",
        "fixed:",
        "fixed:0",
        "fixed:128",
        "fixed:2.5",
        "random:x",
        "greedy:nan",
        "greedy:inf",
        "drl:1",
        "full:3",
        "pi3",
    ],
)
def test_bad_specs_refused(spec: str) -> None:
    with pytest.raises(StrategyError):
        parse(spec)


def test_random_is_seeded_per_pair_and_slot() -> None:
    a, b = parse("random", seed=7), parse("random", seed=7)
    draws = [choose(a, slot=s) for s in range(200)]
    assert draws == [choose(b, slot=s) for s in range(200)]  # same seed, same picks
    assert draws != [choose(parse("random", seed=8), slot=s) for s in range(200)]
    assert draws != [choose(a, slot=s, pair="q") for s in range(200)]
    ks = [k for d in draws for k in d]
    assert min(ks) >= 1 and max(ks) <= 127 and len(set(ks)) > 80  # spread over the range
    assert parse("random:5").spec == "random:5"


def test_greedy_channel_threshold_rule() -> None:
    g = parse("greedy", greedy_threshold_db=0.0)
    assert choose(g, gains=(10.0, -10.0)) == (127, 1)
    assert choose(g, gains=(0.0, -0.1)) == (127, 1)  # at the threshold counts as good
    assert choose(g, gains=(None, -30.0)) == (127, 1)  # no stamp: treated as a good channel
    g20 = parse("greedy:20")
    assert g20.spec == "greedy:20" and choose(g20, gains=(10.0, 30.0)) == (1, 127)


# -- budget:MS --------------------------------------------------------------------------------
LEVELS = (-30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0)


def fake_bits(role: str, k: int) -> int:
    """A frame of k float32 values plus a role-dependent header (the front carries its goal)."""
    return (120 if role == "front" else 40) + 32 * k


def budget(ms: float, **kw):
    return parse(f"budget:{ms}", bits_for_k=fake_bits, **kw)


def test_budget_picks_the_largest_k_that_fits() -> None:
    from ugvedge.channel import ShannonChannel
    from ugvedge.config import ChannelSettings

    link = ShannonChannel(ChannelSettings(), "x")
    for ms in (0.5, 2.0, 7.5, 20.0, 150.0):
        s = budget(ms)
        for g in LEVELS:
            kf, kr = choose(s, gains=(g, g))
            for role, k in (("front", kf), ("rear", kr)):
                fits = link.t_up_s(fake_bits(role, k), g) <= ms / 1000.0
                if k > 1:
                    assert fits  # what it picked fits the budget...
                if k < 127:  # ...and one more component would not
                    assert link.t_up_s(fake_bits(role, k + 1), g) > ms / 1000.0
    # -30 dB: r = 200 kHz log2(1.1) = 27.50 kbit/s; 20 ms holds 550 bits: rear 40 + 32 * 15
    assert choose(budget(20), gains=(-30.0, -30.0)) == (13, 15)


def test_budget_is_monotone_in_budget_and_in_gain() -> None:
    budgets = (0.1, 1.0, 3.0, 5.0, 10.0, 20.0, 50.0, 200.0)
    for g in LEVELS:
        ks = [choose(budget(ms), gains=(g, g)) for ms in budgets]
        assert ks == sorted(ks)  # more time, never fewer components
    for ms in budgets:
        ks = [choose(budget(ms), gains=(g, g)) for g in LEVELS]
        assert ks == sorted(ks)  # better channel, never fewer components
    # in between the levels too (rayleigh gains are continuous)
    s = budget(5.0)
    fine = [choose(s, gains=(g / 4, g / 4))[0] for g in range(-160, 161)]
    assert fine == sorted(fine) and fine[0] == 1 and fine[-1] == 127


def test_budget_k_min_floor_and_unstamped_gain() -> None:
    tiny = budget(0.01)
    assert choose(tiny, gains=(30.0, -30.0)) == (1, 1)  # nothing fits: k_min
    floor4 = parse_strategy("budget:0.01", k_min=4, k_max=127, bits_for_k=fake_bits)
    assert choose(floor4, gains=(30.0, 30.0)) == (4, 4)
    s = budget(3.0)
    assert choose(s, gains=(None, None)) == choose(s, gains=(30.0, 30.0))  # best level
    capped = parse_strategy("budget:1000", k_min=1, k_max=40, bits_for_k=fake_bits)
    assert capped.choose(pair_id="p", slot=0, gains_db=(0.0, 0.0), pi3_k=None) == (40, 40)
    assert not s.needs_pi3 and initial_k(s, 20) == 20


def test_budget_with_a_floor_is_the_budget_rule_clipped_at_kmin() -> None:
    plain, floored = budget(5.0), parse("budget:5:8", bits_for_k=fake_bits)
    assert floored.spec == "budget:5:8" and parse(" Budget:5.0:8 ").spec == "budget:5:8"
    for gf in LEVELS:
        for gr in LEVELS:
            kf, kr = choose(plain, gains=(gf, gr))
            assert choose(floored, gains=(gf, gr)) == (max(kf, 8), max(kr, 8))
    assert choose(floored, gains=(-30.0, -30.0)) == (8, 8)  # nothing fits 5 ms at -30 dB
    assert choose(floored, gains=(30.0, 30.0)) == choose(plain, gains=(30.0, 30.0))
    for spec, words in (
        ("budget:5:0", "1 <= KMIN <= 127"),
        ("budget:5:128", "1 <= KMIN <= 127"),
        ("budget:5:eight", "integer KMIN"),
        ("budget:5:", "integer KMIN"),
        ("budget::8", "needs a latency budget"),
    ):
        with pytest.raises(StrategyError, match=words):
            parse(spec)


def test_budget_spec_and_parse_errors() -> None:
    assert budget(20).spec == "budget:20" and parse(" BUDGET:2.50 ").spec == "budget:2.5"
    for spec, words in (
        ("budget", "needs a latency budget in milliseconds"),
        ("budget:", "needs a latency budget in milliseconds"),
        ("budget:0", "MS > 0"),
        ("budget:-5", "MS > 0"),
        ("budget:nan", "MS > 0"),
        ("budget:inf", "MS > 0"),
        ("budget:fast", "needs a number of milliseconds"),
    ):
        with pytest.raises(StrategyError, match=words):
            parse(spec)
    with pytest.raises(StrategyError, match="dtype"):
        parse("budget:20", dtype="int8")
    with pytest.raises(StrategyError, match="budget:MS"):
        parse("budgets:20")  # the unknown-strategy message lists it


def test_budget_uses_the_channel_settings_it_is_given() -> None:
    from ugvedge.config import ChannelSettings

    wide = ChannelSettings(bandwidth_hz=800e3)  # 4x the rate: 4x the bits in the same time
    a = choose(budget(5.0), gains=(-20.0, -20.0))
    b = choose(budget(5.0, channel=wide), gains=(-20.0, -20.0))
    assert b[0] > a[0] and b[1] > a[1]
    no_stamp = parse("budget:5", bits_for_k=fake_bits, channel=ChannelSettings(levels_db=(-10.0,)))
    assert choose(no_stamp, gains=(None, None)) == choose(no_stamp, gains=(-10.0, -10.0))


def test_budget_real_frame_size() -> None:
    """Without an injected function the budget sizes the real uplink frame; the formula in the
    core and a built-and-serialized frame agree."""
    from edge_service import strategies as st
    from ugvedge import frames

    s = parse("budget:20")
    bits = s._bits  # the table it bisects
    assert len(bits["front"]) == 127 and bits["front"][0] > bits["rear"][0]  # the goal vector
    for role in ("front", "rear"):
        for k in (1, 2, 64, 127):
            built = st._bits_from_built_frame(role, k, dtype="float32")
            assert bits[role][k - 1] == built
            if hasattr(frames, "frame_bits_for_k"):
                assert st._bits_from_formula(role, k, dtype="float32") == built
    half = parse("budget:20", dtype="float16")._bits
    grown = half["rear"][99] - half["rear"][0]  # 99 more float16 values (+ a longer varint)
    assert 99 * 16 <= grown <= 99 * 16 + 16
