"""Every frame check answers with its precise gRPC status, ends only the offending stream, and
leaves the partner's and other pairs' streams working."""

from __future__ import annotations

import grpc
import httpx
import numpy as np
import pytest

from ugvedge.v1 import common_pb2, edge_pb2

SC = grpc.StatusCode


def _bad_token(f, pairs):
    f.session_token = "x" * 32


def _other_pairs_token(f, pairs):
    f.session_token = pairs["other"]["front"].token


def _role_mismatch(f, pairs):
    f.role = common_pb2.ROLE_REAR


def _role_unspecified(f, pairs):
    f.role = common_pb2.ROLE_UNSPECIFIED


def _pair_mismatch(f, pairs):
    f.pair_id = "other"


def _codec_version(f, pairs):
    f.codec_version = "0" * 16


def _codec_id(f, pairs):
    f.codec_id = "prefix"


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


def _dtype_unspecified(f, pairs):
    f.dtype = edge_pb2.DTYPE_UNSPECIFIED


def _float16_length(f, pairs):
    f.dtype = edge_pb2.DTYPE_FLOAT16  # 8 float32 values = 32 bytes; 8 float16 need 16


def _no_goal(f, pairs):
    f.ClearField("goal")


def _nan_goal(f, pairs):
    f.goal.bearing_rad = float("nan")


def _bad_stamp(f, pairs):
    f.channel.t_up_s = -1.0


CASES = [
    ("unknown token", _bad_token, SC.UNAUTHENTICATED, "session token"),
    ("another pair's token", _other_pairs_token, SC.PERMISSION_DENIED, "bound to pair 'other'"),
    ("role mismatch", _role_mismatch, SC.PERMISSION_DENIED, "role front"),
    ("pair mismatch", _pair_mismatch, SC.PERMISSION_DENIED, "claims pair 'other'"),
    ("role unspecified", _role_unspecified, SC.INVALID_ARGUMENT, "ROLE_FRONT or ROLE_REAR"),
    ("codec version", _codec_version, SC.FAILED_PRECONDITION, "holds lsa@"),
    ("codec id", _codec_id, SC.FAILED_PRECONDITION, "uses codec prefix"),
    ("k = 0", _k_zero, SC.INVALID_ARGUMENT, "k must be in 1..127"),
    ("k = 128", _k_too_big, SC.INVALID_ARGUMENT, "k must be in 1..127"),
    ("payload length", _short_payload, SC.INVALID_ARGUMENT, "bytes"),
    ("NaN value", _nan_payload, SC.INVALID_ARGUMENT, "not finite"),
    ("inf value", _inf_payload, SC.INVALID_ARGUMENT, "not finite"),
    ("dtype unspecified", _dtype_unspecified, SC.INVALID_ARGUMENT, "dtype"),
    ("float16 length", _float16_length, SC.INVALID_ARGUMENT, "float16"),
    ("front without goal", _no_goal, SC.INVALID_ARGUMENT, "goal vector"),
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


def test_stream_may_not_switch_session(setup) -> None:
    _edge, pairs = setup
    front = pairs["victim"]["front"]
    rear = pairs["victim"]["rear"]
    front.send(1)
    front.stream.send(rear.frame(1))  # valid frame, but another session's, on this stream
    err = front.stream.expect_error()
    assert err.code() == SC.PERMISSION_DENIED and "open a new stream" in err.details()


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
    old = front.token
    front.join_reply = front.stub.Join(
        edge_pb2.JoinRequest(pair_id="victim", role=common_pb2.ROLE_FRONT)
    )
    f = front.frame(1)
    f.session_token = old
    front.reopen()
    front.stream.send(f)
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
        f = front.frame(1)
        f.session_token, f.pair_id, f.role = token, pair_id, role
        front.reopen()
        front.stream.send(f)
        err = front.stream.expect_error()
        assert err.code() == code, err.details()
