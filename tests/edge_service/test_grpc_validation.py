"""Every stream-binding and frame check answers with its precise gRPC status, ends only the
offending stream, and leaves the partner's and other pairs' streams working."""

from __future__ import annotations

import grpc
import httpx
import numpy as np
import pytest

from ugvedge.v1 import common_pb2, edge_pb2

SC = grpc.StatusCode


def _binding(**replace: object):
    """A stream binding of the victim's front with fields replaced (None: left out)."""

    def make(ugv, pairs) -> list[tuple[str, str]]:
        md = dict(ugv.binding.metadata())
        for key, value in replace.items():
            name = f"ugvedge-{key.replace('_', '-')}"
            value = value(pairs) if callable(value) else value
            if value is None:
                md.pop(name, None)
            else:
                md[name] = value
        return list(md.items())

    return make


BINDING_CASES = [
    ("no token", _binding(session=None), SC.UNAUTHENTICATED, "ugvedge-session"),
    ("unknown token", _binding(session="x" * 32), SC.UNAUTHENTICATED, "session token"),
    (
        "another pair's token",
        _binding(session=lambda pairs: pairs["other"]["front"].token),
        SC.PERMISSION_DENIED,
        "bound to pair 'other'",
    ),
    ("role mismatch", _binding(role="rear"), SC.PERMISSION_DENIED, "role front"),
    ("pair mismatch", _binding(pair="other"), SC.PERMISSION_DENIED, "claims pair 'other'"),
    ("no pair", _binding(pair=None), SC.INVALID_ARGUMENT, "ugvedge-pair"),
    ("unknown role", _binding(role="side"), SC.INVALID_ARGUMENT, "ugvedge-role"),
    ("codec version", _binding(codec_version="0" * 16), SC.FAILED_PRECONDITION, "holds lsa@"),
    ("codec id", _binding(codec="prefix"), SC.FAILED_PRECONDITION, "uses codec prefix"),
    ("unknown dtype", _binding(dtype="int8"), SC.INVALID_ARGUMENT, "dtype"),
    ("no dtype", _binding(dtype=None), SC.INVALID_ARGUMENT, "dtype"),
]


def _k_zero(f, pairs):
    f.k, f.payload = 0, b""


def _k_too_big(f, pairs):
    f.k, f.payload = 128, np.zeros(128, "<f4").tobytes()


def _short_payload(f, pairs):
    f.payload = f.payload[:-4]


def _nan_payload(f, pairs):
    z = np.frombuffer(f.payload, "<f4").copy()
    z[3] = np.nan
    f.payload = z.tobytes()


def _inf_payload(f, pairs):
    z = np.frombuffer(f.payload, "<f4").copy()
    z[0] = np.inf
    f.payload = z.tobytes()


def _no_goal(f, pairs):
    del f.goal[:]


def _two_goal_values(f, pairs):
    del f.goal[2]


def _nan_goal(f, pairs):
    f.goal[1] = float("nan")


def _bad_stamp(f, pairs):
    f.channel.t_up_s = -1.0


CASES = [
    ("k = 0", _k_zero, SC.INVALID_ARGUMENT, "k must be in 1..127"),
    ("k = 128", _k_too_big, SC.INVALID_ARGUMENT, "k must be in 1..127"),
    ("payload length", _short_payload, SC.INVALID_ARGUMENT, "bytes"),
    ("NaN value", _nan_payload, SC.INVALID_ARGUMENT, "not finite"),
    ("inf value", _inf_payload, SC.INVALID_ARGUMENT, "not finite"),
    ("front without goal", _no_goal, SC.INVALID_ARGUMENT, "goal vector"),
    ("goal of two values", _two_goal_values, SC.INVALID_ARGUMENT, "goal vector"),
    ("NaN goal", _nan_goal, SC.INVALID_ARGUMENT, "goal vector"),
    ("bad channel stamp", _bad_stamp, SC.INVALID_ARGUMENT, "channel stamp"),
]


@pytest.fixture
def setup(start_edge, connect):
    edge = start_edge(default_strategy="fixed:6", slot_deadline_s=0.3)
    pairs = {"victim": connect(edge, "victim"), "other": connect(edge, "other")}
    for slot in (0,):  # both pairs mid-episode before the bad frame
        for pair in pairs.values():
            pair["front"].send(slot), pair["rear"].send(slot)
        for pair in pairs.values():
            assert pair["front"].stream.recv().slot == pair["rear"].stream.recv().slot == slot
    return edge, pairs


@pytest.mark.parametrize(("name", "mutate", "code", "needle"), CASES, ids=[c[0] for c in CASES])
def test_bad_frame_gets_its_status_and_harms_no_one_else(setup, name, mutate, code, needle):
    edge, pairs = setup
    victim = pairs["victim"]["front"]
    f = victim.frame(1)
    f.channel.gain_db, f.channel.rate_bps, f.channel.t_up_s = 0.0, 1e5, 0.01
    mutate(f, pairs)
    victim.stream.send(f)
    err = victim.stream.expect_error()
    assert err.code() == code, (name, err.code(), err.details())
    assert needle in err.details(), err.details()
    # other pairs are unharmed: a full slot goes through
    other = pairs["other"]
    other["front"].send(1), other["rear"].send(1)
    assert other["front"].stream.recv().slot == 1 and other["rear"].stream.recv().slot == 1
    # the victim's partner still gets answered (deadline, victim's last latent reused)
    pairs["victim"]["rear"].send(1)
    assert pairs["victim"]["rear"].stream.recv().slot == 1
    # the victim's session survives: a new stream carries on with the next slot
    victim.reopen()
    victim.send(2), pairs["victim"]["rear"].send(2)
    assert victim.stream.recv().slot == 2
    stats = httpx.get(f"{edge.admin_url}/v1/stats").json()
    assert stats["frames"]["invalid"] == 1
    metrics = httpx.get(f"{edge.admin_url}/metrics").text
    assert f'ugvedge_edge_frames_rejected_total{{code="{code.name}"}} 1.0' in metrics


@pytest.mark.parametrize(
    ("name", "metadata", "code", "needle"), BINDING_CASES, ids=[c[0] for c in BINDING_CASES]
)
def test_bad_binding_gets_its_status_and_harms_no_one_else(setup, name, metadata, code, needle):
    """The stream is refused when it opens, before any frame; the UGV's own stream, its
    partner and other pairs go on."""
    edge, pairs = setup
    victim = pairs["victim"]["front"]
    bad = type(victim.stream)(victim.stub, metadata(victim, pairs))  # conftest's UgvStream
    err = bad.expect_error()
    assert err.code() == code, (name, err.code(), err.details())
    assert needle in err.details(), err.details()
    other = pairs["other"]
    other["front"].send(1), other["rear"].send(1)
    assert other["front"].stream.recv().slot == 1 and other["rear"].stream.recv().slot == 1
    victim.send(1), pairs["victim"]["rear"].send(1)
    assert victim.stream.recv().slot == 1 and pairs["victim"]["rear"].stream.recv().slot == 1
    stats = httpx.get(f"{edge.admin_url}/v1/stats").json()
    assert stats["frames"]["invalid"] == 1
    metrics = httpx.get(f"{edge.admin_url}/metrics").text
    assert f'ugvedge_edge_frames_rejected_total{{code="{code.name}"}} 1.0' in metrics


def test_out_of_order_slot_refused(setup) -> None:
    edge, pairs = setup
    front = pairs["victim"]["front"]
    front.send(5)
    front.send(3)
    err = front.stream.expect_error()
    assert err.code() == SC.FAILED_PRECONDITION and "older than the last accepted slot 5" in (
        err.details()
    )
    stats = httpx.get(f"{edge.admin_url}/v1/stats").json()
    assert stats["frames"]["out_of_order"] == 1


def test_a_stream_is_its_bindings(setup) -> None:
    """A frame's role is its stream's: a rear-shaped frame (no goal) on the front's stream is a
    front frame without its goal vector; a goal on the rear's stream is refused; a float32
    payload on a stream bound to float16 has the wrong length."""
    _edge, pairs = setup
    front, rear = pairs["victim"]["front"], pairs["victim"]["rear"]
    front.send(1)
    front.stream.send(rear.frame(2))
    err = front.stream.expect_error()
    assert err.code() == SC.INVALID_ARGUMENT and "goal vector" in err.details()
    rear.send(1)
    rear.stream.send(front.frame(2))
    err = rear.stream.expect_error()
    assert err.code() == SC.INVALID_ARGUMENT and "only the front" in err.details()
    half = dict(front.binding.metadata())
    half["ugvedge-dtype"] = "float16"
    front.reopen(list(half.items()))
    front.stream.send(front.frame(3, k=8))  # 32 bytes; 8 float16 values need 16
    err = front.stream.expect_error()
    assert err.code() == SC.INVALID_ARGUMENT and "float16" in err.details()


def test_join_and_report_checks(setup) -> None:
    edge, pairs = setup
    stub = pairs["victim"]["front"].stub
    for req, code in [
        (edge_pb2.JoinRequest(pair_id="", role=common_pb2.ROLE_FRONT), SC.INVALID_ARGUMENT),
        (edge_pb2.JoinRequest(pair_id="a/b", role=common_pb2.ROLE_FRONT), SC.INVALID_ARGUMENT),
        (edge_pb2.JoinRequest(pair_id="ok", role=common_pb2.ROLE_UNSPECIFIED), SC.INVALID_ARGUMENT),
    ]:
        with pytest.raises(grpc.RpcError) as ei:
            stub.Join(req)
        assert ei.value.code() == code
    token = pairs["victim"]["front"].token
    for req, code in [
        (
            edge_pb2.EpisodeReport(session_token="y" * 32, pair_id="victim", outcome="success"),
            SC.UNAUTHENTICATED,
        ),
        (
            edge_pb2.EpisodeReport(session_token=token, pair_id="other", outcome="success"),
            SC.PERMISSION_DENIED,
        ),
        (
            edge_pb2.EpisodeReport(session_token=token, pair_id="victim", outcome="maybe"),
            SC.INVALID_ARGUMENT,
        ),
        (
            edge_pb2.EpisodeReport(
                session_token=token, pair_id="victim", outcome="failure", reason="success"
            ),
            SC.INVALID_ARGUMENT,
        ),
        (
            edge_pb2.EpisodeReport(
                session_token=token, pair_id="victim", outcome="failure", reason="bad reason!"
            ),
            SC.INVALID_ARGUMENT,
        ),
    ]:
        with pytest.raises(grpc.RpcError) as ei:
            stub.ReportEpisode(req)
        assert ei.value.code() == code, (req, ei.value.details())


def test_rejoin_invalidates_old_token(setup) -> None:
    _edge, pairs = setup
    front = pairs["victim"]["front"]
    old_stream, old_md = front.stream, front.binding.metadata()
    front.join_reply = front.stub.Join(
        edge_pb2.JoinRequest(pair_id="victim", role=common_pb2.ROLE_FRONT)
    )
    old_stream.send(front.frame(1))  # a stream bound to the replaced session
    err = old_stream.expect_error()
    assert err.code() == SC.UNAUTHENTICATED and "replaced" in err.details()
    front.reopen(old_md)  # and no new stream opens with the old token
    assert front.stream.expect_error().code() == SC.UNAUTHENTICATED


def test_oversized_message_refused(start_edge, connect, tmp_path, models_dir) -> None:
    edge = start_edge(default_strategy="fixed:6")
    edge2_settings = edge.settings.model_copy(deep=True)
    edge2_settings.service.max_message_bytes = 4096
    edge2_settings.paths.db_path = tmp_path / "small.sqlite3"
    small = start_edge(settings=edge2_settings)
    pair = connect(small, "big")
    f = pair["front"].frame(0)
    f.payload = b"\0" * 10_000
    pair["front"].stream.send(f)
    assert pair["front"].stream.expect_error().code() == SC.RESOURCE_EXHAUSTED
    pair["rear"].send(0)  # the partner is still served
    assert pair["rear"].stream.recv().slot == 0


def test_session_tokens_unguessable_and_bound(setup) -> None:
    """Tokens are 32 url-safe characters from the OS CSPRNG (192 bits): no two alike, no
    structure shared between them; each opens only its own (pair, role)."""
    import re
    import string

    edge, pairs = setup
    stub = pairs["victim"]["front"].stub
    tokens = [
        stub.Join(edge_pb2.JoinRequest(pair_id=f"t{i % 50}", role=1 + i % 2)).session_token
        for i in range(400)
    ]
    assert len(set(tokens)) == len(tokens)
    assert all(re.fullmatch(r"[A-Za-z0-9_-]{32}", t) for t in tokens)
    # every position takes many values across tokens (no fixed prefix, counter or timestamp)
    for pos in range(32):
        assert len({t[pos] for t in tokens}) > 30
    assert set("".join(tokens)) <= set(string.ascii_letters + string.digits + "-_")
    # the newest token of (t0, front) (Join i = 350) opens (t0, front) only; one character
    # changed, it is unknown
    current = tokens[350]
    near = ("A" if current[0] != "A" else "B") + current[1:]
    front = pairs["victim"]["front"]
    for token, pair_id, role, code in [
        (current, "t1", common_pb2.ROLE_FRONT, SC.PERMISSION_DENIED),
        (current, "t0", common_pb2.ROLE_REAR, SC.PERMISSION_DENIED),
        (near, "t0", common_pb2.ROLE_FRONT, SC.UNAUTHENTICATED),
        (tokens[300], "t0", common_pb2.ROLE_FRONT, SC.UNAUTHENTICATED),  # replaced by a rejoin
    ]:
        md = dict(front.binding.metadata())
        md.update({"ugvedge-session": token, "ugvedge-pair": pair_id})
        md["ugvedge-role"] = "front" if role == common_pb2.ROLE_FRONT else "rear"
        front.reopen(list(md.items()))
        front.stream.send(front.frame(1))
        err = front.stream.expect_error()
        assert err.code() == code, err.details()
