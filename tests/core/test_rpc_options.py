"""gRPC options, written once (ugvedge/rpc_options.py) for every server and channel."""

from __future__ import annotations

from ugvedge.config import Settings
from ugvedge.rpc_options import channel_options, message_options, server_options


def test_servers_and_channels_state_limits_and_keepalive_from_the_settings() -> None:
    s = Settings.model_validate(
        {"service": {"max_message_bytes": 1234, "keepalive_time_s": 4, "keepalive_timeout_s": 1}}
    )
    limits = {"grpc.max_send_message_length": 1234, "grpc.max_receive_message_length": 1234}
    assert dict(message_options(1234)) == limits
    server = dict(server_options(s))
    assert server == {
        **limits,
        "grpc.keepalive_time_ms": 4000,
        "grpc.keepalive_timeout_ms": 1000,
        "grpc.keepalive_permit_without_calls": 1,
        "grpc.http2.min_ping_interval_without_data_ms": 2000,
        "grpc.http2.max_pings_without_data": 0,
        "grpc.so_reuseport": 0,  # a taken port fails loudly
    }
    channel = dict(channel_options(s))
    assert channel == {k: v for k, v in server.items() if "ping_interval" not in k
                       and "reuseport" not in k}  # fmt: skip
    fast = dict(channel_options(s, fast_reconnect=True))
    assert fast == {**channel, "grpc.initial_reconnect_backoff_ms": 100,
                    "grpc.max_reconnect_backoff_ms": 1000}  # fmt: skip
    for opts in (server_options(s), channel_options(s, fast_reconnect=True)):
        assert len(opts) == len(dict(opts))  # no option twice
