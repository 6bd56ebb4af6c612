"""Run an ``EdgeServer`` on its own event loop in a background thread.

For tests and tools that drive the edge with ordinary blocking clients (real gRPC stubs, httpx)
from the calling thread. The server is exactly the one ``ugvedge edge`` runs.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
from typing import Any

from edge_service.policies import PolicySet
from edge_service.server import EdgeServer
from ugvedge.codec import LsaCodec, PrefixCodec
from ugvedge.config import Settings


class EdgeInThread:
    """``with EdgeInThread(settings, codecs=..., policies=...) as edge: edge.grpc_port ...``"""

    def __init__(
        self,
        settings: Settings,
        *,
        codecs: dict[str, LsaCodec | PrefixCodec],
        policies: PolicySet,
    ) -> None:
        self.settings = settings
        self.server = EdgeServer(settings, codecs=codecs, policies=policies)
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run, name="edge-loop", daemon=True)
        self._started = False

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.loop.run_forever()

    def call(self, coro: Any, timeout: float = 30.0) -> Any:
        """Run a coroutine on the server's loop and wait for its result."""
        fut: concurrent.futures.Future[Any] = asyncio.run_coroutine_threadsafe(coro, self.loop)
        return fut.result(timeout)

    def call_soon(self, fn: Any, *args: Any, timeout: float = 30.0) -> Any:
        """Run a plain function on the server's loop (its state is loop-owned) and return it."""

        async def _wrap() -> Any:
            return fn(*args)

        return self.call(_wrap(), timeout)

    def start(self) -> EdgeInThread:
        self._thread.start()
        try:
            self.call(self.server.start())
        except BaseException:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(5)
            raise
        self._started = True
        return self

    def stop(self, grace_s: float = 0.5) -> None:
        if self._started:
            self.call(self.server.stop(grace_s))
            self._started = False
        if self._thread.is_alive():
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(10)
        if not self.loop.is_running():
            self.loop.close()

    @property
    def grpc_target(self) -> str:
        return f"{self.settings.service.host}:{self.server.grpc_port}"

    @property
    def admin_url(self) -> str:
        scheme = "https" if self.settings.edge.admin_https else "http"
        return f"{scheme}://{self.settings.service.host}:{self.server.admin_port}"

    @property
    def service(self) -> Any:
        return self.server.service

    def __enter__(self) -> EdgeInThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
