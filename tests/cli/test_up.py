"""`ugvedge up` end to end: real child processes on free ports, one short episode (tiny LiDAR,
stand-in models, labelled as such), REST stats checked, SIGTERM leaves nothing behind."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from ugvedge.config import load_settings
from ugvedge_cli.stack import (
    StackOptions,
    episodes_of_pair,
    missing_artifacts,
    prepare_stand_in_models,
    service_commands,
)

UGVEDGE = str(Path(sys.executable).with_name("ugvedge"))


def _free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def _port_free(port: int) -> bool:
    """Nobody listens there (TIME_WAIT leftovers do not stop a restarted server binding it)."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _globals(tmp_path: Path) -> tuple[list[str], dict[str, int]]:
    edge, proxy, world, admin, metrics = _free_ports(5)
    ports = {"edge": edge, "proxy": proxy, "world": world, "admin": admin, "metrics": metrics}
    sets = {
        "service.edge_port": edge,
        "service.proxy_port": proxy,
        "service.world_port": world,
        "service.admin_port": admin,
        "service.proxy_metrics_port": metrics,
        "sim.max_slots": 40,
        "paths.runs_dir": str(tmp_path / "runs"),
        "paths.models_dir": str(tmp_path / "no-models"),  # no trained artifacts here
    }
    return [a for k, v in sets.items() for a in ("--set", f"{k}={v}")], ports


def test_up_refuses_to_run_without_trained_models(tmp_path: Path) -> None:
    args, _ = _globals(tmp_path)
    r = subprocess.run([UGVEDGE, *args, "up", "--episodes", "1"], capture_output=True, text=True,
                       timeout=120)  # fmt: skip
    assert r.returncode == 2
    assert "trained artifacts missing" in r.stderr
    for name in ("encoder_front", "codec_lsa_rear", "pi1", "pi3"):
        assert name in r.stderr
    assert "--allow-stand-ins" in r.stderr


def test_service_commands_split_episodes_over_pairs() -> None:
    cmds = service_commands(StackOptions(pairs=2, episodes=5, strategy="fixed:20"))
    assert set(cmds) == {"world", "world-1", "edge", "proxy", "ugv-front", "ugv-rear",
                         "ugv-front-1", "ugv-rear-1"}  # fmt: skip
    assert cmds["edge"] == ["edge", "--strategy", "fixed:20"]
    assert cmds["world-1"] == ["world", "--pair", "1", "--no-shm"]
    f1 = cmds["ugv-front-1"]
    assert f1[f1.index("--episodes") + 1] == "2" and f1[f1.index("--seed-offset") + 1] == "1"
    assert sum(episodes_of_pair(StackOptions(pairs=2, episodes=5), i) for i in range(2)) == 5
    with pytest.raises(ValueError):
        service_commands(StackOptions(pairs=3, episodes=2))
    with pytest.raises(ValueError, match="one client at a time"):
        service_commands(StackOptions(scan="shm"))


def test_stand_in_models_are_labelled(tmp_path: Path) -> None:
    s = load_settings(overrides={"paths": {"models_dir": str(tmp_path / "none")}})
    assert set(missing_artifacts(s)) >= {"pi1", "pi2", "pi3", "encoder_front"}
    names = prepare_stand_in_models(s, tmp_path / "stand-in")
    manifest = json.loads((tmp_path / "stand-in" / "manifest.json").read_text())["artifacts"]
    assert {"pi1", "pi2", "pi3", "codec_lsa_front", "codec_lsa_rear"} <= set(manifest)
    assert all(manifest[p]["meta"]["trained"] is False for p in ("pi1", "pi2", "pi3"))
    assert manifest["codec_lsa_front"]["meta"]["synthetic"] is True
    assert "encoder_front" in names and "encoder_front" not in manifest


@pytest.mark.slow
def test_up_runs_an_episode_serves_stats_and_stops_cleanly(tmp_path: Path) -> None:
    args, ports = _globals(tmp_path)
    seed = load_settings().seeds.evaluation[0]
    # the proxy keys its channel by the frames' episode (layout) seed, as the in-process pair
    # does (ugvedge.channel.episode_channel): the default settings on both sides agree
    # lock-step must not depend on how busy this machine is: wall-clock deadlines out of reach
    args += ["--set", "edge.slot_deadline_s=5", "--set", "service.world_slot_deadline_s=10",
             "--set", "service.ugv_downlink_deadline_s=8"]  # fmt: skip
    out = tmp_path / "summary.json"
    proc = subprocess.Popen(
        [UGVEDGE, *args, "up", "--lidar-preset", "tiny", "--episodes", "1", "--allow-stand-ins",
         "--keep-running", "--json", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        while not out.exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no summary in time"
            time.sleep(0.2)
        summary = json.loads(out.read_text())
        # the stack is still up (--keep-running): the REST stats agree with the summary
        url = f"http://127.0.0.1:{ports['admin']}/v1/stats"
        with urllib.request.urlopen(url, timeout=10) as resp:
            stats = json.loads(resp.read())
        with urllib.request.urlopen(f"http://127.0.0.1:{ports['admin']}/v1/episodes") as resp:
            episodes = json.loads(resp.read())["episodes"]
    finally:
        os.kill(proc.pid, signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    assert stats["episodes"] == summary["stats"]["episodes"] == 1
    assert len(episodes) == 1 and episodes[0]["seed"] == load_settings().seeds.evaluation[0]
    assert episodes[0]["outcome"] in ("success", "failure") and episodes[0]["slots"] > 0
    for role in ("front", "rear"):
        assert stats["k"][role]["frames"] == episodes[0]["slots"]
        assert summary["uplink"][role]["bits_per_slot"] > 0
    assert stats["t_up_s"]["frames"] == 2 * episodes[0]["slots"]  # every frame passed the proxy
    assert summary["policies_trained"] is False and "pi1" in summary["stand_ins"]
    assert "STAND-IN RUN" in stderr and "success rate" in stdout
    # no child left behind, no port held
    time.sleep(0.5)
    for name, port in ports.items():
        assert _port_free(port), f"{name} port {port} still held"
    ps = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True).stdout
    assert str(ports["world"]) not in ps and str(ports["edge"]) not in ps

    # the separate processes agree with the in-process pair on the same models and seed
    from edge_service.loading import load_models
    from edge_service.strategies import parse_strategy
    from training.pair_loop import InProcessPair
    from ugv_client.encoder import OnboardEncoder

    s = load_settings(
        overrides={"paths": {"models_dir": str(Path(summary["run_dir"]) / "stand_in_models")}}
    )
    codecs, policies = load_models(s)
    encoders = {r: OnboardEncoder.untrained(s, r) for r in ("front", "rear")}
    with InProcessPair(s, encoders, codecs, lidar_preset="tiny") as pair:
        st = pair.run_episode(
            seed, policies=policies, strategy=parse_strategy("drl", k_min=1, k_max=127)
        )
    ep = episodes[0]
    assert (ep["outcome"] == "success", ep["reason"], ep["slots"]) == (
        st.success,
        st.reason,
        st.slots,
    )
    assert ep["mean_k_front"] == pytest.approx(st.mean_k_front)
    assert ep["mean_k_rear"] == pytest.approx(st.mean_k_rear)
