"""gRPC channel and server options, written once for every process (edge, proxy, world, UGV
clients, load generators).

- ``message_options``: the message-size limits (settings.service.max_message_bytes), stated on
  both sides of every channel.
- ``server_options``: the edge's and the proxy's servers: limits, keepalive from
  settings.service, pings without data allowed at half the keepalive interval, and no
  ``SO_REUSEPORT`` so that a port taken by another process fails loudly.
- ``channel_options``: a client of the edge or the proxy: limits and keepalive;
  ``fast_reconnect`` (the UGV's link) retries a lost connection after 0.1-1 s instead of gRPC's
  1-120 s backoff, because the UGV paces its own Join retries.

Core module: no gRPC import (the options are plain tuples).
"""

from __future__ import annotations

from ugvedge.config import Settings

Options = list[tuple[str, int]]


def message_options(max_message_bytes: int) -> Options:
    """Send and receive limits of ``max_message_bytes``."""
    return [
        ("grpc.max_send_message_length", int(max_message_bytes)),
        ("grpc.max_receive_message_length", int(max_message_bytes)),
    ]


def _keepalive(settings: Settings) -> Options:
    s = settings.service
    return [
        ("grpc.keepalive_time_ms", int(s.keepalive_time_s * 1000)),
        ("grpc.keepalive_timeout_ms", int(s.keepalive_timeout_s * 1000)),
        ("grpc.keepalive_permit_without_calls", 1),
    ]


def server_options(settings: Settings) -> Options:
    """Options of the edge's and the proxy's gRPC servers."""
    keepalive_ms = int(settings.service.keepalive_time_s * 1000)
    return [
        *message_options(settings.service.max_message_bytes),
        *_keepalive(settings),
        ("grpc.http2.min_ping_interval_without_data_ms", max(1000, keepalive_ms // 2)),
        ("grpc.http2.max_pings_without_data", 0),
        ("grpc.so_reuseport", 0),
    ]


def channel_options(settings: Settings, *, fast_reconnect: bool = False) -> Options:
    """Options of a channel to the edge or the proxy."""
    opts = [
        *message_options(settings.service.max_message_bytes),
        *_keepalive(settings),
        ("grpc.http2.max_pings_without_data", 0),
    ]
    if fast_reconnect:
        opts += [
            ("grpc.initial_reconnect_backoff_ms", 100),
            ("grpc.max_reconnect_backoff_ms", 1000),
        ]
    return opts
