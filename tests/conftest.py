"""Fixtures every test folder may use."""

from __future__ import annotations

import asyncio
import datetime as dt
import ipaddress
import selectors
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from ugvedge.grpc_runtime import configure_grpc_runtime

configure_grpc_runtime()  # the test session is a process entry point: before grpc loads


@dataclass(frozen=True)
class TlsFiles:
    """A throwaway PKI: a CA, a server certificate it signed for 127.0.0.1/localhost, and an
    unrelated CA (a client trusting only that one must refuse the server)."""

    ca: Path
    cert: Path
    key: Path
    other_ca: Path


def _key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _name(cn: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _ca(cn: str):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    key = _key()
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(_name(cn))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )  # fmt: skip
        .sign(key, hashes.SHA256())
    )
    return key, cert


def make_tls_files(directory: Path) -> TlsFiles:
    """Generate the PKI of ``TlsFiles`` into ``directory`` (PEM files)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.x509.oid import ExtendedKeyUsageOID

    directory.mkdir(parents=True, exist_ok=True)
    ca_key, ca_cert = _ca("ugvedge test CA")
    _, other = _ca("some other CA")
    key = _key()
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name("ugvedge edge"))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName(
                [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
            ),
            critical=False,
        )
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    pem = serialization.Encoding.PEM
    files = TlsFiles(
        ca=directory / "ca.pem",
        cert=directory / "server.pem",
        key=directory / "server.key",
        other_ca=directory / "other-ca.pem",
    )
    files.ca.write_bytes(ca_cert.public_bytes(pem))
    files.other_ca.write_bytes(other.public_bytes(pem))
    files.cert.write_bytes(cert.public_bytes(pem))
    files.key.write_bytes(
        key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    files.key.chmod(0o600)
    return files


@pytest.fixture(scope="session")
def tls_files(tmp_path_factory: pytest.TempPathFactory) -> TlsFiles:
    pytest.importorskip("cryptography")
    return make_tls_files(tmp_path_factory.mktemp("tls"))


# -- a real PostgreSQL server for the shared-store tests -------------------------------------------
@dataclass(frozen=True)
class PostgresServer:
    """A throwaway PostgreSQL cluster on 127.0.0.1 (trust auth for the ``ugvedge`` role)."""

    host: str
    port: int
    user: str

    def url(self, database: str = "postgres") -> str:
        return f"postgresql://{self.user}@{self.host}:{self.port}/{database}"


def _postgres_bindir() -> Path | None:
    """The newest Debian-packaged server (/usr/lib/postgresql/<major>/bin), else one on PATH."""
    import shutil

    found = sorted(
        Path("/usr/lib/postgresql").glob("*/bin/postgres"),
        key=lambda p: int(p.parent.parent.name) if p.parent.parent.name.isdigit() else 0,
    )
    if found:
        return found[-1].parent
    on_path = shutil.which("postgres")
    return Path(on_path).parent if on_path else None


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[PostgresServer]:
    """initdb into a temporary folder and run ``postgres`` on a free loopback port for the
    session. The server refuses to run as root, so under root it runs as the ``postgres`` OS
    user Debian's package creates. Skips only where no server binaries are installed
    (.ci/run installs Debian's ``postgresql``, so CI runs these tests)."""
    import os
    import pwd
    import shutil
    import signal
    import subprocess
    import tempfile
    import time

    bindir = _postgres_bindir()
    if bindir is None:
        pytest.skip(
            "PostgreSQL server binaries not found (no /usr/lib/postgresql/*/bin/postgres and "
            "no postgres on PATH): apt-get install postgresql, as .ci/run does"
        )
    run_as: dict[str, Any] = {}
    owner: pwd.struct_passwd | None = None
    if os.geteuid() == 0:
        try:
            owner = pwd.getpwnam("postgres")
        except KeyError:
            pytest.skip("running as root and there is no 'postgres' OS user to run the server")
        run_as = {"user": owner.pw_uid, "group": owner.pw_gid, "extra_groups": []}
    base = Path(tempfile.mkdtemp(prefix="ugvedge-pg-"))  # under /tmp: reachable by that user
    data, sock = base / "data", base / "sock"
    sock.mkdir()
    if owner is not None:
        for p in (base, sock):
            os.chown(p, owner.pw_uid, owner.pw_gid)
    user = "ugvedge"
    subprocess.run(
        [
            str(bindir / "initdb"),
            "-D",
            str(data),
            "-U",
            user,
            "--auth=trust",
            "-E",
            "UTF8",
            "--no-sync",
        ],  # fmt: skip
        check=True,
        capture_output=True,
        cwd=base,
        **run_as,
    )
    port = _free_port()
    log = (base / "server.log").open("wb")
    proc = subprocess.Popen(
        [str(bindir / "postgres"), "-D", str(data), "-p", str(port), "-k", str(sock),
         "-c", "listen_addresses=127.0.0.1", "-c", "fsync=off", "-c", "synchronous_commit=off",
         "-c", "full_page_writes=off", "-c", "shared_buffers=16MB", "-c", "max_connections=60"],
        stdout=log,
        stderr=subprocess.STDOUT,
        cwd=base,
        **run_as,
    )  # fmt: skip
    server = PostgresServer("127.0.0.1", port, user)
    try:
        import psycopg

        deadline = time.monotonic() + 60.0
        while True:
            try:
                psycopg.connect(server.url(), connect_timeout=2).close()
                break
            except psycopg.OperationalError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(
                        "PostgreSQL did not start: " + (base / "server.log").read_text()[-2000:]
                    ) from None
                time.sleep(0.1)
        yield server
    finally:
        proc.send_signal(signal.SIGINT)  # "fast" shutdown: disconnect clients, stop
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        log.close()
        shutil.rmtree(base, ignore_errors=True)


_pg_databases = iter(range(1, 1_000_000))


@pytest.fixture
def pg_url(postgres_server: PostgresServer) -> str:
    """A new, empty database on the session's PostgreSQL server; its URL."""
    import psycopg

    name = f"t{next(_pg_databases)}"
    with psycopg.connect(postgres_server.url(), autocommit=True) as conn:
        conn.execute(f"CREATE DATABASE {name}")
    return postgres_server.url(name)


# -- an injectable clock for asyncio timers ------------------------------------------------------
class _VirtualTimeSelector(selectors.DefaultSelector):
    """A selector whose waits take no wall time: ready I/O is returned at once, and a wait for
    ``timeout`` seconds with nothing ready advances the virtual clock by ``timeout`` instead."""

    def __init__(self) -> None:
        super().__init__()
        self.now = 0.0

    def select(self, timeout: float | None = None):  # type: ignore[override]
        events = super().select(0)
        if events:
            return events
        if timeout is None:  # nothing scheduled: real I/O (a thread's call_soon_threadsafe)
            return super().select(0.01)
        self.now += timeout
        return []


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    """An event loop on a virtual clock: ``loop.time()``, ``call_later``/``call_at`` and
    ``asyncio.sleep`` run on it, so code timed by its loop (deadline queues, abort timers) is
    tested at exact instants, without sleeping and without a machine's load moving them."""

    def __init__(self) -> None:
        self._virtual = _VirtualTimeSelector()
        super().__init__(self._virtual)

    def time(self) -> float:
        return self._virtual.now


def run_virtual(coro: Any) -> Any:
    """``asyncio.run`` on a ``VirtualTimeLoop``."""
    with asyncio.Runner(loop_factory=VirtualTimeLoop) as runner:
        return runner.run(coro)


@pytest.fixture
def virtual_time() -> Any:
    """``virtual_time(coro)`` runs ``coro`` on an event loop with a virtual clock."""
    return run_virtual
