"""The admin API against its own OpenAPI schema: schemathesis (every phase, every check) on a
live edge, with and without the bearer token, must find nothing; and the strategy pattern the
schema publishes must allow exactly strings the edge's own parser takes.

schemathesis' checks include: every status and body is the one documented, schema-valid requests
are accepted and schema-invalid ones refused, mutations need the token, and resources a PUT
creates are there for the GET that follows (its stateful phase). The seed is fixed, so a run
tests the same cases each time (as the project's other fuzz tests do).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge_service.admin import int_range_pattern, strategy_pattern
from edge_service.strategies import StrategyError, parse_strategy

ADMIN_TOKEN = "test-admin-token-0123456789"  # the edge fixtures' configured token
SCHEMATHESIS = Path(sys.executable).with_name("schemathesis")
SEED = 20_260_418


@pytest.fixture
def busy_edge(start_edge, connect, report_episode):
    """An edge with a pair, a slot and an episode, so reads return bodies to check."""
    edge = start_edge(default_strategy="fixed:6")
    pair = connect(edge, "pair-0")
    pair["front"].send(0), pair["rear"].send(0)
    pair["front"].stream.recv(), pair["rear"].stream.recv()
    report_episode(pair["front"], 1, "success", "success", 1)
    return edge


def _schemathesis(
    edge: Any, tmp_path: Path, label: str, max_examples: int, *options: str, operations: int = 8
) -> dict[str, Any]:
    """Run ``schemathesis run`` on the edge's schema; its JSON report, checked to be a complete
    run of ``operations`` operations with no failure and no error."""
    report = tmp_path / f"schemathesis-{len(list(tmp_path.glob('*.json')))}.json"
    cmd = [
        str(SCHEMATHESIS), "run", f"{edge.admin_url}/openapi.json",
        "--checks", "all", "--phases", "examples,coverage,fuzzing,stateful",
        "--max-examples", str(max_examples), "--seed", str(SEED), "--workers", "1",
        "--generation-database", "none", "--no-color",
        "--report", "json", "--report-json-path", str(report), *options,
    ]  # fmt: skip
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-2000:]
    r = json.loads(report.read_text())
    assert r["complete"] and r["exit_code"] == 0, r
    assert r["failures"] == [] and r["errors"] == [], (r["failures"], r["errors"])
    ops = r["operations"]
    assert ops["tested"] == ops["selected"] == operations and ops["errored"] == 0, ops
    assert ops["total"] == 8, ops
    # the schema has no examples to replay; the generated phases all ran and passed
    assert {k: v["status"] for k, v in r["phases"].items()} == {
        "examples": "skip", "coverage": "success", "fuzzing": "success", "stateful": "success",
    }  # fmt: skip
    cases = r["test_cases"]
    assert cases["with_failures"] == cases["unique_failures"] == cases["errored"] == 0, cases
    print(f"schemathesis ({label}): {cases['generated']} cases, 0 failures, "
          f"{r['running_time']:.1f} s")  # fmt: skip
    return r


@pytest.mark.skipif(not SCHEMATHESIS.exists(), reason="schemathesis (the test extra) missing")
def test_schemathesis_finds_nothing_with_and_without_the_token(busy_edge, tmp_path) -> None:
    auth = f"Authorization: Bearer {ADMIN_TOKEN}"
    with_token = _schemathesis(busy_edge, tmp_path, "token", 10, "--header", auth)
    assert with_token["test_cases"]["generated"] >= 150
    # Without the token: the operations on one pair, the PUT that needs the token and the GET
    # a stateful run follows it with (the other reads need no token and ignore the header, so
    # the run above covers them; its ignored_auth check sends the PUT without credentials too).
    # Every PUT must then be a documented 401.
    without = _schemathesis(
        busy_edge, tmp_path, "no token", 5, "--include-path-regex", "[{]pair_id[}]", operations=2
    )
    assert without["test_cases"]["generated"] >= 30


# -- the strategy pattern against the parser --------------------------------------------------
@pytest.mark.parametrize("lo,hi", [(0, 0), (1, 9), (1, 127), (3, 64), (7, 7), (10, 99), (9, 1000)])
def test_int_range_pattern_matches_exactly_the_range(lo: int, hi: int) -> None:
    rx = re.compile(f"(?:{int_range_pattern(lo, hi)})")
    for n in range(0, hi + 200):
        assert bool(rx.fullmatch(str(n))) == (lo <= n <= hi), (n, rx.pattern)
    assert not rx.fullmatch(f"0{hi}") and not rx.fullmatch(f"+{hi}")  # one spelling per number


@pytest.mark.parametrize("k_min,k_max", [(1, 127), (4, 64)])
def test_every_spec_the_schema_allows_is_taken_and_reported_back_in_it(
    k_min: int, k_max: int
) -> None:
    pattern = strategy_pattern(k_min, k_max)
    rx = re.compile(pattern)

    @settings(max_examples=300, deadline=None, database=None, derandomize=True)
    @given(st.from_regex(pattern, fullmatch=True).filter(lambda s: len(s) <= 32))
    def prop(spec: str) -> None:
        taken = parse_strategy(spec, k_min=k_min, k_max=k_max)  # never StrategyError
        # what GET shows can be PUT back, unless the edge prints it with a 3-digit exponent
        # (e.g. budget:1000e97 -> budget:1e+100), which the pattern leaves out to keep every
        # number it allows finite
        if not re.search(r"e[-+][0-9]{3}", taken.spec):
            assert rx.fullmatch(taken.spec), (spec, taken.spec)

    prop()


@pytest.mark.parametrize(
    "spec",
    ["drl", "full", "fixed:1", "fixed:127", "random", "random:3", "random:-5", "greedy",
     "greedy:-3.5", "greedy:1e+06", "budget:20", "budget:0.5", "budget:1e-05", "budget:5:8",
     "budget:0.5:127"],
)  # fmt: skip
def test_canonical_specs_are_in_the_schema(spec: str) -> None:
    assert re.fullmatch(strategy_pattern(1, 127), spec)
    parse_strategy(spec, k_min=1, k_max=127)


@pytest.mark.parametrize(
    "spec",
    ["", "fixed", "fixed:", "fixed:0", "fixed:128", "fixed:2.5", "random:x", "greedy:nan",
     "greedy:inf", "greedy:1e400", "drl:1", "full:3", "budget", "budget:", "budget:0",
     "budget:0.0", "budget:-1", "budget:0e5", "budget:1e-400", "budget:5:0",
     "budget:5:128", "budget:5:", "budget::8", "bogus"],
)  # fmt: skip
def test_specs_the_parser_refuses_are_outside_the_schema(spec: str) -> None:
    with pytest.raises(StrategyError):
        parse_strategy(spec, k_min=1, k_max=127)
    assert not re.fullmatch(strategy_pattern(1, 127), spec)
