"""Optional TLS: the edge's gRPC port with a server certificate that clients verify, and the
admin API over HTTPS; certificates are generated in the test (tests/conftest.py)."""

from __future__ import annotations

import ssl

import grpc
import httpx
import pytest

from ugvedge.config import load_settings
from ugvedge.tls import sync_channel
from ugvedge.v1 import common_pb2, edge_pb2, edge_pb2_grpc


def _join(channel: grpc.Channel) -> edge_pb2.JoinReply:
    stub = edge_pb2_grpc.EdgeOffloadStub(channel)
    return stub.Join(edge_pb2.JoinRequest(pair_id="tls", role=common_pb2.ROLE_FRONT), timeout=10)


@pytest.fixture
def tls_edge(start_edge, make_settings, tls_files):
    s = make_settings(default_strategy="fixed:6", admin_https=True)
    s.service.tls_cert_file, s.service.tls_key_file = tls_files.cert, tls_files.key
    return start_edge(settings=s)


def test_grpc_tls_server_verified_by_clients(tls_edge, tls_files, admin_auth) -> None:
    edge = tls_edge
    trusting = load_settings(overrides={"service": {"tls_ca_file": str(tls_files.ca)}})
    with sync_channel(edge.grpc_target, trusting) as ch:
        reply = _join(ch)
        assert len(reply.session_token) == 32
    # a client that trusts another CA refuses the server (handshake fails: no RPC happens)
    rogue = load_settings(overrides={"service": {"tls_ca_file": str(tls_files.other_ca)}})
    with sync_channel(edge.grpc_target, rogue) as ch, pytest.raises(grpc.RpcError) as ei:
        _join(ch)
    assert ei.value.code() == grpc.StatusCode.UNAVAILABLE
    # plaintext is not served on a TLS port
    with grpc.insecure_channel(edge.grpc_target) as ch, pytest.raises(grpc.RpcError) as ei:
        _join(ch)
    assert ei.value.code() == grpc.StatusCode.UNAVAILABLE
    # the name checked can be overridden (the certificate names localhost and 127.0.0.1)
    named = load_settings(overrides={"service": {"tls_ca_file": str(tls_files.ca),
                                                 "tls_server_name": "localhost"}})  # fmt: skip
    with sync_channel(edge.grpc_target, named) as ch:
        assert _join(ch).codec_id


def test_admin_https(tls_edge, tls_files, admin_auth) -> None:
    ctx = ssl.create_default_context(cafile=str(tls_files.ca))
    url = tls_edge.admin_url
    assert url.startswith("https://")
    assert httpx.get(f"{url}/healthz", verify=ctx).json()["status"] == "ok"
    with pytest.raises(httpx.ConnectError):  # not trusted by the system CAs
        httpx.get(f"{url}/healthz")
    with pytest.raises(httpx.RemoteProtocolError):
        httpx.get(url.replace("https://", "http://") + "/healthz")
    put = f"{url}/v1/pairs/tls/strategy"
    r = httpx.put(put, json={"strategy": "fixed:9"}, verify=ctx)
    assert r.status_code == 401
    r = httpx.put(put, json={"strategy": "fixed:9"}, headers=admin_auth, verify=ctx)
    assert r.status_code == 200 and r.json()["strategy"] == "fixed:9"


def test_tls_settings_validation(tls_files) -> None:
    with pytest.raises(ValueError, match="go together"):
        load_settings(overrides={"service": {"tls_cert_file": str(tls_files.cert)}})
