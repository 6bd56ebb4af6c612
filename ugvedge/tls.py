"""Optional TLS for the gRPC links (``service.tls_*``): one place that turns settings into
credentials, so the edge, the proxy (both sides), the UGVs and the health probes agree.

Off by default (plaintext on loopback, as the design's local stack runs). Server side: set
``tls_cert_file`` + ``tls_key_file``; client side: ``tls_ca_file`` (the clients verify the
server's certificate against it; there is no client certificate: UGVs authenticate with their
session token).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import grpc

from ugvedge.config import Settings


def _read(path: Path | None, what: str) -> bytes:
    if path is None:
        raise ValueError(f"{what} is not set")
    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise ValueError(f"cannot read {what} {path}: {exc}") from exc


def server_credentials(settings: Settings) -> grpc.ServerCredentials | None:
    """TLS credentials for a gRPC server, or None for plaintext."""
    s = settings.service
    if s.tls_cert_file is None:
        return None
    key = _read(s.tls_key_file, "service.tls_key_file")
    cert = _read(s.tls_cert_file, "service.tls_cert_file")
    return grpc.ssl_server_credentials([(key, cert)])


def channel_credentials(settings: Settings) -> grpc.ChannelCredentials | None:
    """TLS credentials that verify the server against ``tls_ca_file``, or None (plaintext)."""
    s = settings.service
    if s.tls_ca_file is None:
        return None
    return grpc.ssl_channel_credentials(root_certificates=_read(s.tls_ca_file, "tls_ca_file"))


def client_options(settings: Settings) -> list[tuple[str, Any]]:
    name = settings.service.tls_server_name
    if name and settings.service.tls_ca_file is not None:
        return [("grpc.ssl_target_name_override", name)]
    return []


def aio_channel(
    target: str, settings: Settings, options: list[tuple[str, Any]] | None = None
) -> grpc.aio.Channel:
    """A grpc.aio channel to ``target``: TLS when ``service.tls_ca_file`` is set."""
    opts = [*(options or []), *client_options(settings)]
    creds = channel_credentials(settings)
    if creds is None:
        return grpc.aio.insecure_channel(target, options=opts)
    return grpc.aio.secure_channel(target, creds, options=opts)


def sync_channel(
    target: str, settings: Settings, options: list[tuple[str, Any]] | None = None
) -> grpc.Channel:
    """A blocking channel to ``target``: TLS when ``service.tls_ca_file`` is set."""
    opts = [*(options or []), *client_options(settings)]
    creds = channel_credentials(settings)
    if creds is None:
        return grpc.insecure_channel(target, options=opts)
    return grpc.secure_channel(target, creds, options=opts)


def add_port(server: Any, address: str, settings: Settings) -> int:
    """Bind ``address`` on a grpc(.aio) server, with TLS when the server has a certificate."""
    creds = server_credentials(settings)
    if creds is None:
        return server.add_insecure_port(address)
    return server.add_secure_port(address, creds)
