"""docker/compose.yaml is a valid compose file and runs exactly the commands `ugvedge up` runs;
its `fleet` profile runs two edge replicas on one PostgreSQL store, one proxy routing pairs over
both, with the same commands."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from ugvedge.config import Settings
from ugvedge_cli.stack import HEALTH_CHECKED, SERVICES, StackOptions, service_commands
from uplink_proxy.router import configured_targets

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker" / "compose.yaml"
DOCKERFILE = ROOT / "docker" / "Dockerfile"


FLEET_URL = "postgresql://ugvedge@postgres:5432/ugvedge"


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def default_services(compose: dict) -> dict:
    """The services `docker compose up` runs without a profile."""
    return {n: s for n, s in compose["services"].items() if "profiles" not in s}


def test_services_run_the_commands_of_ugvedge_up(compose: dict) -> None:
    services = default_services(compose)
    assert set(services) == set(SERVICES)
    expected = service_commands(StackOptions())
    assert set(expected) == set(SERVICES)
    for name, svc in services.items():
        assert svc["entrypoint"] == ["ugvedge"], name
        assert svc["command"] == expected[name], name


def test_healthchecks_and_start_order(compose: dict) -> None:
    services = default_services(compose)
    for name in HEALTH_CHECKED:
        hc = services[name]["healthcheck"]
        assert hc["test"] == ["CMD", "ugvedge", "health", name]
    assert services["proxy"]["depends_on"] == {"edge": {"condition": "service_healthy"}}
    for ugv in ("ugv-front", "ugv-rear"):
        deps = services[ugv]["depends_on"]
        assert deps == {s: {"condition": "service_healthy"} for s in HEALTH_CHECKED}
        assert services[ugv]["ipc"] == "service:world"  # PyBullet shared memory with the world
    assert services["world"]["ipc"] == "shareable"
    assert "8000:8000" in services["edge"]["ports"]


def test_environment_is_valid_ugvedge_configuration(
    compose: dict, monkeypatch: pytest.MonkeyPatch
) -> None:
    for name, svc in compose["services"].items():
        if svc.get("image") != "ugvedge:latest":
            continue  # postgres (fleet profile)
        env = dict(svc.get("environment", {}))
        if svc["command"] == ["edge"] and "UGVEDGE_PATHS__DB_URL" in env:
            assert env.pop("PGPASSWORD")  # libpq's own variable: the store's password
        assert env and all(k.startswith("UGVEDGE_") for k in env), name
        for k in list(os.environ):
            if k.startswith("UGVEDGE_"):
                monkeypatch.delenv(k)
        for k, v in env.items():
            monkeypatch.setenv(k, str(v))
        s = Settings()  # raises on a key the settings model does not have
        if "profiles" in svc:
            continue  # the fleet's own hosts: test_fleet_profile_two_edges_share_postgresql
        if name.startswith("ugv-"):
            assert (s.service.world_host, s.service.proxy_host) == ("world", "proxy")
        if name == "proxy":
            assert s.service.edge_host == "edge"


def test_dockerfile_one_image_cpu_torch_first_non_root() -> None:
    text = DOCKERFILE.read_text()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    torch_at = next(i for i, ln in enumerate(lines) if "torch==2.13.0" in ln)
    pkg_at = next(i for i, ln in enumerate(lines) if ln.startswith("RUN pip install ."))
    assert torch_at < pkg_at and "whl/cpu" in lines[torch_at]
    user = [ln for ln in lines if ln.startswith("USER ")]
    assert user and user[-1] not in ("USER root", "USER 0")
    assert 'ENTRYPOINT ["ugvedge"]' in lines


def test_fleet_profile_two_edges_share_postgresql(
    compose: dict, monkeypatch: pytest.MonkeyPatch
) -> None:
    services = compose["services"]
    fleet = {n: s for n, s in services.items() if s.get("profiles") == ["fleet"]}
    assert set(fleet) == {
        "postgres", "edge-a", "edge-b", "proxy-fleet", "world-a", "world-b",
        "ugv-front-a", "ugv-rear-a", "ugv-front-b", "ugv-rear-b",
    }  # fmt: skip
    assert set(fleet) | set(default_services(compose)) == set(services)
    pg = fleet["postgres"]
    assert pg["image"].startswith("postgres:") and "ports" not in pg  # not published
    assert pg["healthcheck"]["test"][:2] == ["CMD", "pg_isready"]
    published = set()
    for e in ("edge-a", "edge-b"):
        edge = fleet[e]
        assert edge["command"] == ["edge"] and edge["entrypoint"] == ["ugvedge"]
        env = edge["environment"]
        assert env["UGVEDGE_PATHS__DB_URL"] == FLEET_URL
        assert env["PGPASSWORD"] == pg["environment"]["POSTGRES_PASSWORD"]
        assert edge["depends_on"] == {"postgres": {"condition": "service_healthy"}}
        assert edge["healthcheck"]["test"] == ["CMD", "ugvedge", "health", "edge"]
        published |= set(edge["ports"])
    assert published == {"8001:8000", "8002:8000"}
    # one proxy routes both pairs over both edges (their gRPC port inside the network)
    up = service_commands(StackOptions(pairs=2, episodes=10))
    proxy = fleet["proxy-fleet"]
    assert proxy["command"] == up["proxy"]
    healthy = {"condition": "service_healthy"}
    assert proxy["depends_on"] == {"edge-a": healthy, "edge-b": healthy}
    env = proxy["environment"]
    for k in list(os.environ):
        if k.startswith("UGVEDGE_"):
            monkeypatch.delenv(k)
    for k, v in env.items():
        monkeypatch.setenv(k, str(v))
    port = Settings().service.edge_port
    assert configured_targets(Settings()) == [f"edge-a:{port}", f"edge-b:{port}"]
    # both pairs through it, with `ugvedge up --pairs 2`'s commands (seeds split between the
    # pairs), each world in its own container (index 0)
    for x, i in (("a", 0), ("b", 1)):
        assert fleet[f"world-{x}"]["command"] == ["world", "--pair", "0", "--no-shm"]
        for role in ("front", "rear"):
            ugv = fleet[f"ugv-{role}-{x}"]
            cmd = up[f"ugv-{role}" + ("" if i == 0 else f"-{i}")]
            cmd[cmd.index("--pair") + 1] = "0"
            assert ugv["command"] == [*cmd, "--pair-id", f"fleet-{x}"]
            assert ugv["environment"] == {
                "UGVEDGE_SERVICE__WORLD_HOST": f"world-{x}",
                "UGVEDGE_SERVICE__PROXY_HOST": "proxy-fleet",
            }
            assert ugv["ipc"] == f"service:world-{x}"


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose not installed")
@pytest.mark.parametrize("profile", [[], ["--profile", "fleet"]], ids=["default", "fleet"])
def test_docker_compose_config_accepts_the_file(profile: list[str]) -> None:
    r = subprocess.run(
        ["docker-compose", "-f", str(COMPOSE), *profile, "config", "-q"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
