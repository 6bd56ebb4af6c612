"""docker/compose.yaml is a valid compose file and runs exactly the commands `ugvedge up` runs."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from ugvedge.config import Settings
from ugvedge_cli.stack import HEALTH_CHECKED, SERVICES, StackOptions, service_commands

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker" / "compose.yaml"
DOCKERFILE = ROOT / "docker" / "Dockerfile"


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def test_services_run_the_commands_of_ugvedge_up(compose: dict) -> None:
    services = compose["services"]
    assert set(services) == set(SERVICES)
    expected = service_commands(StackOptions())
    assert set(expected) == set(SERVICES)
    for name, svc in services.items():
        assert svc["entrypoint"] == ["ugvedge"], name
        assert svc["command"] == expected[name], name


def test_healthchecks_and_start_order(compose: dict) -> None:
    services = compose["services"]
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
        env = svc.get("environment", {})
        assert env and all(k.startswith("UGVEDGE_") for k in env), name
        for k in list(os.environ):
            if k.startswith("UGVEDGE_"):
                monkeypatch.delenv(k)
        for k, v in env.items():
            monkeypatch.setenv(k, str(v))
        s = Settings()  # raises on a key the settings model does not have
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


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose not installed")
def test_docker_compose_config_accepts_the_file() -> None:
    r = subprocess.run(
        ["docker-compose", "-f", str(COMPOSE), "config", "-q"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
