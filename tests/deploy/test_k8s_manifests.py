"""deploy/k8s: the base and both overlays render to objects that validate against the Kubernetes
API schemas (the `kubernetes-validate` package's, strict: no unknown fields; no cluster), and
say what the code expects: the settings' ports, probes on the gRPC health service, the commands
of docker/compose.yaml, a store URL that points at the PostgreSQL the overlay runs.

Overlays are rendered by ``render`` below, a small kustomize subset (resources, patches by
kind and name with strategic-merge semantics for named lists, replicas) that refuses any other
kustomization field; where a kustomize is installed (`kubectl kustomize`) the test also checks
that it renders the same objects."""

from __future__ import annotations

import copy
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest
import yaml

from ugvedge.config import Settings

ROOT = Path(__file__).resolve().parents[2]
K8S = ROOT / "deploy" / "k8s"
COMPOSE = ROOT / "docker" / "compose.yaml"
TARGETS = {
    "base": K8S / "base",
    "dev": K8S / "overlays" / "dev",
    "fleet": K8S / "overlays" / "fleet",
}
# the oldest release with everything used (native sidecars: 1.29 beta, on by default), and the
# newest whose schemas the package ships
K8S_VERSIONS = ("1.29.0", "1.37.0")
SUPPORTED = {"apiVersion", "kind", "resources", "patches", "replicas"}

Obj = dict[str, Any]


# -- a kustomize subset ----------------------------------------------------------------------------
def _merge(dst: Any, patch: Any) -> Any:
    """Strategic merge as kustomize does it for what these overlays patch: maps merge, lists
    of named maps (containers, env, volumes) merge by name (the patch's items first, in its
    order, then the others), anything else is replaced."""
    if isinstance(dst, dict) and isinstance(patch, dict):
        for k, v in patch.items():
            dst[k] = _merge(dst[k], v) if k in dst else copy.deepcopy(v)
        return dst
    if (
        isinstance(dst, list)
        and isinstance(patch, list)
        and all(isinstance(x, dict) and "name" in x for x in dst + patch)
    ):
        by_name = {x["name"]: x for x in dst}
        patched = [
            _merge(by_name[item["name"]], item) if item["name"] in by_name else copy.deepcopy(item)
            for item in patch
        ]
        names = {item["name"] for item in patch}
        return patched + [x for x in dst if x["name"] not in names]
    return copy.deepcopy(patch)


WORKLOADS = ("Deployment", "StatefulSet")


def _find(objs: list[Obj], name: str, kinds: str | tuple[str, ...] = WORKLOADS) -> Obj:
    """The one object of ``name`` and one of ``kinds`` (default: the workload of that name,
    as kustomize's ``replicas`` picks it)."""
    kinds = (kinds,) if isinstance(kinds, str) else kinds
    hits = [o for o in objs if o["metadata"]["name"] == name and o["kind"] in kinds]
    assert len(hits) == 1, (kinds, name, len(hits))
    return hits[0]


def render(directory: Path) -> list[Obj]:
    k = yaml.safe_load((directory / "kustomization.yaml").read_text())
    assert set(k) <= SUPPORTED, (
        f"{directory}: unsupported kustomization fields {set(k) - SUPPORTED}"
    )
    objs: list[Obj] = []
    for res in k.get("resources", []):
        path = (directory / res).resolve()
        if path.is_dir():
            objs += render(path)
        else:
            objs += [d for d in yaml.safe_load_all(path.read_text()) if d]
    for patch in k.get("patches", []):
        assert set(patch) == {"path"}, patch
        for doc in yaml.safe_load_all((directory / patch["path"]).read_text()):
            _merge(_find(objs, doc["metadata"]["name"], doc["kind"]), doc)
    for rep in k.get("replicas", []):
        _find(objs, rep["name"])["spec"]["replicas"] = rep["count"]
    return objs


def _key(o: Obj) -> tuple[str, str]:
    return (o["kind"], o["metadata"]["name"])


@pytest.fixture(scope="module", params=sorted(TARGETS))
def target(request: pytest.FixtureRequest) -> tuple[str, list[Obj]]:
    return request.param, render(TARGETS[request.param])


# -- schema validation -------------------------------------------------------------------------
@pytest.mark.parametrize("version", K8S_VERSIONS)
def test_every_object_validates_against_the_kubernetes_schema(
    target: tuple[str, list[Obj]], version: str
) -> None:
    import kubernetes_validate

    _, objs = target
    assert objs
    for o in objs:
        try:
            kubernetes_validate.validate(o, version, strict=True)
        except kubernetes_validate.ValidationError as exc:
            pytest.fail(f"{_key(o)} against {version}: {exc.message} at {list(exc.path)}")


def test_the_renderer_agrees_with_kustomize(target: tuple[str, list[Obj]]) -> None:
    kubectl = shutil.which("kubectl")
    if kubectl is None:
        pytest.skip("no kubectl (kustomize): only the renderer above renders the overlays")
    name, objs = target
    r = subprocess.run(
        [kubectl, "kustomize", str(TARGETS[name])], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    theirs = [d for d in yaml.safe_load_all(r.stdout) if d]
    assert sorted(theirs, key=_key) == sorted(objs, key=_key)


# -- what the manifests must say -----------------------------------------------------------------
def _pod(objs: list[Obj], workload: str) -> Obj:
    return _find(objs, workload)["spec"]["template"]


def _container(pod: Obj, name: str) -> Obj:
    spec = pod["spec"]
    return next(c for c in spec.get("initContainers", []) + spec["containers"] if c["name"] == name)


def _settings_from_env(objs: list[Obj], container: Obj, monkeypatch: pytest.MonkeyPatch) -> Any:
    """The container's ugvedge settings, its env resolved as the kubelet would (ConfigMaps from
    the rendered objects, an optional one that is absent left out, Secrets as placeholders)."""
    for k in list(os.environ):
        if k.startswith("UGVEDGE_"):
            monkeypatch.delenv(k)
    configmaps = {o["metadata"]["name"]: o["data"] for o in objs if o["kind"] == "ConfigMap"}
    for e in container.get("env", []):
        if not e["name"].startswith("UGVEDGE_"):
            continue
        if "value" in e:
            monkeypatch.setenv(e["name"], e["value"])
            continue
        ref = e["valueFrom"]
        if "configMapKeyRef" in ref:
            cm = ref["configMapKeyRef"]
            if cm["name"] in configmaps:
                monkeypatch.setenv(e["name"], configmaps[cm["name"]][cm["key"]])
            else:
                assert cm.get("optional") is True, e
        else:
            monkeypatch.setenv(e["name"], "a-secret-value-from-the-cluster")
    return Settings()  # raises on a key the settings model does not have


def test_edge_probes_ports_and_prometheus(
    target: tuple[str, list[Obj]], monkeypatch: pytest.MonkeyPatch
) -> None:
    _, objs = target
    pod = _pod(objs, "edge")
    edge = _container(pod, "edge")
    s = _settings_from_env(objs, edge, monkeypatch)
    ports = {p["name"]: p["containerPort"] for p in edge["ports"]}
    assert ports == {"grpc": s.service.edge_port, "admin": s.service.admin_port}
    assert s.service.host == "0.0.0.0"  # reachable from the kubelet's probes and the Service
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert edge[probe]["grpc"]["port"] == s.service.edge_port, probe
    assert edge["readinessProbe"]["grpc"]["service"] == "ugvedge.v1.EdgeOffload"
    ann = pod["metadata"]["annotations"]
    assert ann["prometheus.io/scrape"] == "true" and ann["prometheus.io/path"] == "/metrics"
    assert int(ann["prometheus.io/port"]) == s.service.admin_port
    assert edge["resources"]["requests"] and edge["resources"]["limits"]["memory"]
    assert edge["args"] == ["edge"]


def test_services_select_their_pods_and_name_real_ports(target: tuple[str, list[Obj]]) -> None:
    _, objs = target
    pods = [o["spec"]["template"] for o in objs if o["kind"] in WORKLOADS]
    for svc in (o for o in objs if o["kind"] == "Service"):
        sel = svc["spec"]["selector"]
        matched = [p for p in pods if sel.items() <= p["metadata"]["labels"].items()]
        assert matched, svc["metadata"]["name"]
        names = {
            port["name"]
            for p in matched
            for c in p["spec"].get("initContainers", []) + p["spec"]["containers"]
            for port in c.get("ports", [])
        }
        for port in svc["spec"]["ports"]:
            assert port["targetPort"] in names, (svc["metadata"]["name"], port)
    for o in objs:
        if o["kind"] == "StatefulSet":
            assert _find(objs, o["spec"]["serviceName"], "Service")


def test_sim_pair_runs_the_compose_commands(target: tuple[str, list[Obj]]) -> None:
    _, objs = target
    compose = yaml.safe_load(COMPOSE.read_text())["services"]
    pod = _pod(objs, "sim-pair")
    world = _container(pod, "world")
    assert world["restartPolicy"] == "Always" and world["startupProbe"]["grpc"]["port"] == 50053
    assert world["args"] == compose["world"]["command"]
    for role in ("front", "rear"):
        ugv = _container(pod, f"ugv-{role}")
        # one pair per pod: the pod's name is its pair id
        assert ugv["args"] == [*compose[f"ugv-{role}"]["command"], "--pair-id", "$(POD_NAME)"]
        env = {e["name"]: e for e in ugv["env"]}
        assert env["POD_NAME"]["valueFrom"]["fieldRef"]["fieldPath"] == "metadata.name"
        assert list(env).index("POD_NAME") == 0  # $(VAR) expands only earlier variables
        assert env["UGVEDGE_SERVICE__PROXY_HOST"]["value"] == "proxy"
        assert env["UGVEDGE_SERVICE__WORLD_HOST"]["value"] == "127.0.0.1"  # the pod's world
    proxy = _container(_pod(objs, "proxy"), "proxy")
    penv = {e["name"]: e.get("value") for e in proxy["env"]}
    assert penv["UGVEDGE_SERVICE__EDGE_HOST"] == "edge" and _find(objs, "edge", "Service")
    # one proxy: pair placements are kept per proxy (docs/SCALING.md)
    assert _find(objs, "proxy")["spec"]["replicas"] == 1


def test_the_fleet_proxy_routes_over_every_edge_replica(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """overlays/fleet: the proxy reads its replica list from the ConfigMap edge-replicas,
    mounted where its settings say, and the list is exactly the StatefulSet's stable names
    (edge-N.<serviceName>:<edge port>, one per replica) in the order the proxy hashes over."""
    from uplink_proxy.router import configured_targets, parse_targets

    objs = render(TARGETS["fleet"])
    pod = _pod(objs, "proxy")
    proxy = _container(pod, "proxy")
    s = _settings_from_env(objs, proxy, monkeypatch)
    assert s.service.edge_targets_file is not None
    path = Path(s.service.edge_targets_file)
    (mount,) = [m for m in proxy["volumeMounts"] if path.parent == Path(m["mountPath"])]
    assert mount.get("readOnly") is True
    (volume,) = [v for v in pod["spec"]["volumes"] if v["name"] == mount["name"]]
    cm = _find(objs, volume["configMap"]["name"], "ConfigMap")
    listed = parse_targets(cm["data"][path.name], "edge-replicas")
    edge = _find(objs, "edge", "StatefulSet")
    edge_settings = _settings_from_env(objs, _container(_pod(objs, "edge"), "edge"), monkeypatch)
    port = edge_settings.service.edge_port
    service = edge["spec"]["serviceName"]
    names = [f"edge-{i}.{service}:{port}" for i in range(edge["spec"]["replicas"])]
    assert listed == names
    headless = _find(objs, service, "Service")["spec"]
    assert headless["clusterIP"] == "None" and port in {p["port"] for p in headless["ports"]}
    listing = tmp_path / path.name  # the mounted file, as the proxy reads it at start
    listing.write_text(cm["data"][path.name])
    s.service.edge_targets_file = listing
    assert configured_targets(s) == names
    # the dev overlay keeps the one edge behind the Service: no list, nothing probed
    dev_objs = render(TARGETS["dev"])
    dev = _settings_from_env(dev_objs, _container(_pod(dev_objs, "proxy"), "proxy"), monkeypatch)
    assert dev.service.edge_targets_file is None and not dev.service.edge_targets
    assert configured_targets(dev) == ["edge:50051"]


def test_fleet_edges_share_the_in_cluster_postgresql(monkeypatch: pytest.MonkeyPatch) -> None:
    objs = render(TARGETS["fleet"])
    assert _find(objs, "edge", "StatefulSet")["spec"]["replicas"] == 2
    assert _find(objs, "sim-pair", "Deployment")["spec"]["replicas"] == 4
    edge = _container(_pod(objs, "edge"), "edge")
    s = _settings_from_env(objs, edge, monkeypatch)
    env = {e["name"]: e for e in edge["env"]}
    for name in ("UGVEDGE_PATHS__DB_URL", "PGPASSWORD", "UGVEDGE_EDGE__ADMIN_TOKEN"):
        ref = next(iter(env[name]["valueFrom"].values()))
        assert ref["optional"] is False, name  # no silent fallback to a per-pod SQLite file
    pg = _container(_pod(objs, "postgres"), "postgres")
    pg_env = {e["name"]: e for e in pg["env"]}
    secret = env["PGPASSWORD"]["valueFrom"]["secretKeyRef"]
    pg_secret = pg_env["POSTGRES_PASSWORD"]["valueFrom"]["secretKeyRef"]
    assert (pg_secret["name"], pg_secret["key"]) == (secret["name"], secret["key"])
    pg_svc = _find(objs, "postgres", "Service")["spec"]["ports"][0]["port"]
    user, db = pg_env["POSTGRES_USER"]["value"], pg_env["POSTGRES_DB"]["value"]
    assert s.paths.db_url == f"postgresql://{user}@postgres:{pg_svc}/{db}"
    from edge_service.store_backends import PostgresBackend, backend_for

    assert isinstance(backend_for(s.paths.db_path, s.paths.db_url), PostgresBackend)


def test_dev_overlay_patches_only_the_edge_resources() -> None:
    base, dev = render(TARGETS["base"]), render(TARGETS["dev"])
    edge = _container(_pod(dev, "edge"), "edge")
    assert edge["resources"]["requests"]["cpu"] == "250m"
    assert edge["env"] == _container(_pod(base, "edge"), "edge")["env"]  # merged, not replaced
    assert sorted(map(_key, base)) == sorted(map(_key, dev))
