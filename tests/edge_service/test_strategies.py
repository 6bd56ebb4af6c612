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
