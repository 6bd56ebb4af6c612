"""TLS end to end: UGV link (ugv_client.link.EdgeLink) -> proxy (TLS server, TLS upstream) ->
edge (TLS server); every client verifies its server against a CA generated in the test, and
the health probes speak TLS too."""

from __future__ import annotations

import asyncio
import socket

import numpy as np
import pytest

from ugvedge.config import load_settings
from uplink_proxy.server import start_proxy_server

background = pytest.importorskip("edge_service.background")
loading = pytest.importorskip("edge_service.loading")
stand_in = pytest.importorskip("edge_service.stand_in")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ugv_link_through_tls_proxy_to_tls_edge(tmp_path, tls_files) -> None:
    from ugv_client.link import EdgeLink
    from ugv_client.onboard import OnboardStack
    from ugvedge_cli.health_cmd import check

    stand_in.build_stand_in_models(tmp_path / "models", load_settings(), seed=0, net_arch=[16])
    s = load_settings(
        overrides={
            "paths": {"models_dir": str(tmp_path / "models"), "db_path": str(tmp_path / "e.db")},
            "service": {
                "host": "127.0.0.1", "edge_port": _free_port(), "admin_port": _free_port(),
                "proxy_port": _free_port(), "tls_cert_file": str(tls_files.cert),
                "tls_key_file": str(tls_files.key), "tls_ca_file": str(tls_files.ca),
            },
            "edge": {"default_strategy": "fixed:5", "admin_https": True,
                     "admin_token": "t" * 32},
        }
    )  # fmt: skip
    codecs, policies = loading.load_models(s)
    edge = background.EdgeInThread(s, codecs=codecs, policies=policies).start()
    try:
        assert check("edge", s, timeout_s=5)[0]
        plain = s.model_copy(deep=True)
        plain.service.tls_ca_file = None
        plain.edge.admin_https = False
        assert not check("edge", plain, timeout_s=2)[0]  # a plaintext probe gets nowhere

        async def scenario() -> tuple[int, bool]:
            proxy = await start_proxy_server(s, serve_metrics=False)
            assert (await asyncio.to_thread(check, "proxy", s, timeout_s=5))[0]
            stack = OnboardStack.from_artifacts(s, "rear", allow_untrained_encoder=True)
            link = EdgeLink(f"127.0.0.1:{proxy.port}", s, role="rear", pair_id="p", stack=stack)
            try:
                reply = await link.connect()
                x = np.zeros(stack.codec.latent_dim, np.float32)
                # a lean frame: the session is bound by link.connect (the stream's metadata)
                frame = stack.frame(x, k=5, slot=0, goal=None, episode_seed=0)
                await link.send(frame)
                dl = await link.answer(0, 10.0)  # deadline path: the front never comes
                return reply.initial_k, dl.slot == 0 and dl.t_up_s > 0
            finally:
                await link.close()
                await proxy.stop(0.2)

        k0, ok = asyncio.run(scenario())
        assert k0 == 5 and ok  # answered through both TLS hops; the proxy's stamp echoed
    finally:
        edge.stop()
