"""The proxy in front of the real edge server (stand-in models): sessions, slots and errors flow
through it; the edge echoes the T_up the proxy stamped; refusals read the same as direct."""

from __future__ import annotations

import asyncio
from typing import Any

import grpc
import numpy as np
import pytest

from ugvedge.channel import ShannonChannel, episode_channel
from ugvedge.config import Settings, load_settings
from ugvedge.frames import StreamBinding, build_uplink_frame, frame_bits, role_to_proto
from ugvedge.v1 import edge_pb2, edge_pb2_grpc
from uplink_proxy.server import start_proxy_server

background = pytest.importorskip("edge_service.background")
loading = pytest.importorskip("edge_service.loading")
stand_in = pytest.importorskip("edge_service.stand_in")

GOAL = (4.0, 0.3, -0.2)
SEED = 200_007  # the layout seed the frames say they belong to


@pytest.fixture(scope="module")
def edge(tmp_path_factory: pytest.TempPathFactory) -> Any:
    d = tmp_path_factory.mktemp("proxy-edge")
    stand_in.build_stand_in_models(d / "models", load_settings(), seed=0, net_arch=[16])
    s = load_settings(
        overrides={
            "paths": {"models_dir": str(d / "models"), "db_path": str(d / "edge.sqlite3")},
            "service": {"edge_port": 0, "admin_port": 0, "host": "127.0.0.1"},
            "edge": {"default_strategy": "fixed:12", "store_flush_s": 0.05},
        }
    )
    codecs, policies = loading.load_models(s)
    e = background.EdgeInThread(s, codecs=codecs, policies=policies).start()
    yield e
    e.stop()


def proxy_settings() -> Settings:
    return load_settings(overrides={"channel": {"seed": 3}})


def _binding(edge: Any, token: str, pair: str, role: str) -> StreamBinding:
    """The binding a UGV opens its Control stream with: its session and the edge's codec."""
    codec = edge.server.service.codecs[role]
    return StreamBinding(token, pair, role, codec.codec_id, codec.version, "float32")


def _frame(role: str, slot: int, k: int):
    z = np.random.default_rng([slot, k]).normal(size=k).astype(np.float32)
    return build_uplink_frame(
        role=role, slot=slot, latent_z=z, dtype="float32",
        goal=GOAL if role == "front" else None, episode_seed=SEED,
    )  # fmt: skip


async def _error(coro: Any) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.aio.AioRpcError) as info:
        await coro
    return info.value.code(), info.value.details()


@pytest.mark.slow
def test_slots_flow_through_the_proxy_and_the_edge_echoes_the_stamp(edge: Any) -> None:
    s = proxy_settings()
    ref = ShannonChannel(episode_channel(s.channel, SEED), "pair-px")

    async def scenario() -> None:
        proxy = await start_proxy_server(
            s, host="127.0.0.1", port=0, upstream_target=edge.grpc_target, serve_metrics=False
        )
        ch = grpc.aio.insecure_channel(f"127.0.0.1:{proxy.port}")
        direct = grpc.aio.insecure_channel(edge.grpc_target)
        try:
            stub = edge_pb2_grpc.EdgeOffloadStub(ch)
            tokens = {}
            for role in ("front", "rear"):
                r = await stub.Join(
                    edge_pb2.JoinRequest(pair_id="pair-px", role=role_to_proto(role))
                )
                tokens[role] = r.session_token
                assert r.initial_k > 0 and r.strategy == "fixed:12"
            calls = {
                role: stub.Control(metadata=_binding(edge, tok, "pair-px", role).metadata())
                for role, tok in tokens.items()
            }
            k = 20
            for slot in range(4):
                sent = {}
                for role, call in calls.items():
                    sent[role] = _frame(role, slot, k)
                    await call.write(sent[role])
                for role, call in calls.items():
                    down = await call.read()
                    bits = frame_bits(sent[role])
                    g = ref.gain_db(role, slot)
                    assert down.slot == slot
                    assert down.t_up_s == pytest.approx(ref.t_up_s(bits, g), rel=1e-12)
                    assert down.next_k == 12
                k = 12

            # An edge refusal of a stream's binding (which the proxy forwards as it got it)
            # reaches the client with the edge's own status and details: an unknown token, and
            # a token whose session is another role's than the stream claims.
            refused = {
                grpc.StatusCode.UNAUTHENTICATED: _binding(edge, "x" * 32, "pair-px", "front"),
                grpc.StatusCode.PERMISSION_DENIED: _binding(
                    edge, tokens["front"], "pair-px", "rear"
                ),
            }
            for code, bad in refused.items():
                via = stub.Control(metadata=bad.metadata())
                got = await _error(via.read())
                raw = edge_pb2_grpc.EdgeOffloadStub(direct).Control(metadata=bad.metadata())
                assert got == await _error(raw.read())
                assert got[0] == code and not got[1].startswith("proxy:")

            report = edge_pb2.EpisodeReport(session_token=tokens["front"], pair_id="pair-px",
                                            seed=200_001, outcome="success", reason="success",
                                            slots=4, sim_time_s=0.4)  # fmt: skip
            ack = await stub.ReportEpisode(report)
            assert ack.episode_id > 0
            wrong = edge_pb2.EpisodeReport(
                session_token="y" * 32, pair_id="pair-px", seed=1, outcome="success", slots=1
            )
            via_err = await _error(stub.ReportEpisode(wrong))
            assert via_err == await _error(
                edge_pb2_grpc.EdgeOffloadStub(direct).ReportEpisode(wrong)
            )
            assert via_err[0] != grpc.StatusCode.OK
            for call in calls.values():
                await call.done_writing()
        finally:
            await ch.close()
            await direct.close()
            await proxy.stop(0)

    asyncio.run(asyncio.wait_for(scenario(), timeout=60))
