"""The local stack, written once: its service commands (`ugvedge up` runs them as child
processes and docker/compose.yaml runs the same ones; tests/cli/test_compose.py checks that they
agree) and ``Launcher``, which starts them: `ugvedge up`, `ugvedge loadtest`, `ugvedge bench
edge` and the tests that need real service processes all start and stop them through it.

Also: which shipped artifacts a real run needs, and the explicitly requested, loudly labelled
stand-in models directory for a run without them.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ugvedge.artifacts import (
    ArtifactError,
    ArtifactStore,
    codec_artifact_name,
    encoder_artifact_name,
)
from ugvedge.config import ROLES, Settings
from ugvedge_cli.supervisor import Child, Supervisor

SERVICES = ("world", "edge", "proxy", "ugv-front", "ugv-rear")
HEALTH_CHECKED = ("world", "edge", "proxy")


@dataclass(frozen=True)
class StackOptions:
    """What `ugvedge up` varies; the defaults are what compose.yaml runs."""

    pairs: int = 1
    episodes: int = 5
    seed_start: int | None = None  # None: the first evaluation seed (settings.seeds)
    strategy: str | None = None  # None: the edge's configured default
    scan: str = "grpc"  # grpc: World.Scan (world --no-shm); shm: own rays via shared memory
    allow_untrained_encoder: bool = False
    realtime: bool = False  # worlds pace slots at wall-clock speed instead of lock-step


def episodes_of_pair(opts: StackOptions, pair: int) -> int:
    """Episodes run by ``pair``: ``episodes`` split over the pairs, seeds interleaved."""
    return opts.episodes // opts.pairs + (1 if pair < opts.episodes % opts.pairs else 0)


def service_commands(opts: StackOptions) -> dict[str, list[str]]:
    """Service name -> argv after the ``ugvedge`` program name (and its global options).

    Pair 0's services are named as in compose (world, ugv-front, ugv-rear); further pairs get a
    ``-<i>`` suffix (world-1, ugv-front-1, ...)."""
    if opts.pairs < 1:
        raise ValueError("pairs must be >= 1")
    if opts.episodes < opts.pairs:
        raise ValueError(f"episodes ({opts.episodes}) must be >= pairs ({opts.pairs})")
    if opts.scan == "shm":
        raise ValueError(
            "scan=shm cannot run a pair: PyBullet's shared-memory server serves one client at a "
            "time (measured with pybullet 3.2.7: a second concurrent client breaks both "
            "connections), and a world has two UGVs; use scan=grpc (World.Scan)"
        )
    if opts.scan != "grpc":
        raise ValueError(f"scan must be grpc or shm, got {opts.scan!r}")
    cmds: dict[str, list[str]] = {}
    for i in range(opts.pairs):
        world = ["world", "--pair", str(i)]
        if opts.scan == "grpc":
            world.append("--no-shm")
        if opts.realtime:
            world.append("--realtime")
        cmds[_name("world", i)] = world
    edge = ["edge"]
    if opts.strategy:
        edge += ["--strategy", opts.strategy]
    cmds["edge"] = edge
    cmds["proxy"] = ["proxy"]
    for i in range(opts.pairs):
        ugv = ["ugv", "--pair", str(i), "--scan", opts.scan]
        if opts.allow_untrained_encoder:
            ugv.append("--allow-untrained-encoder")
        cmds[_name("ugv-front", i)] = [
            *ugv[:1],
            "--role",
            "front",
            *ugv[1:],
            "--episodes",
            str(episodes_of_pair(opts, i)),
            *(["--seed-start", str(opts.seed_start)] if opts.seed_start is not None else []),
            "--seed-offset",
            str(i),
            "--seed-step",
            str(opts.pairs),
        ]
        cmds[_name("ugv-rear", i)] = [*ugv[:1], "--role", "rear", *ugv[1:]]
    return cmds


def _name(base: str, pair: int) -> str:
    return base if pair == 0 else f"{base}-{pair}"


def health_command(service: str, pair: int = 0) -> list[str]:
    base = service.rsplit("-", 1)[0] if service.startswith("world-") else service
    cmd = ["health", base]
    if base == "world" and pair:
        cmd += ["--pair", str(pair)]
    return cmd


# -- artifacts ------------------------------------------------------------------------------------
def required_artifacts(settings: Settings) -> dict[str, str]:
    """Artifact name -> what it is, for a real (trained) run."""
    out = {encoder_artifact_name(r): f"on-board PointNet++ encoder ({r})" for r in ROLES}
    for r in ROLES:
        out[codec_artifact_name(settings, r)] = f"{settings.codec.codec} codec basis ({r})"
    for pi, name in settings.edge.policy_artifacts.items():
        out[name] = f"PPO policy {pi}"
    return out


def missing_artifacts(settings: Settings) -> dict[str, str]:
    """Required artifacts that are absent, fail their hash, or are marked untrained/synthetic."""
    store = ArtifactStore(settings.paths.models_dir)
    missing: dict[str, str] = {}
    for name, what in required_artifacts(settings).items():
        try:
            store.path(name)
        except ArtifactError as exc:
            missing[name] = f"{what}: {exc}"
            continue
        meta = store.meta(name)
        if meta.get("trained") is False or meta.get("synthetic"):
            missing[name] = f"{what}: registered but untrained/synthetic"
    return missing


def prepare_stand_in_models(settings: Settings, dest: Path, *, seed: int = 0) -> list[str]:
    """A models dir for an explicitly requested stand-in run: every real artifact of
    ``settings.paths.models_dir`` is copied in; missing codecs become synthetic bases and
    missing policies untrained PPO (both labelled so in the manifest). Encoders are not faked
    here: the UGVs run with --allow-untrained-encoder. Returns the names that are stand-ins."""
    from edge_service.policies import POLICY_KIND, make_untrained_policy
    from edge_service.stand_in import synthetic_corpus
    from ugvedge.codec import fit_codec

    dest.mkdir(parents=True, exist_ok=True)
    src = ArtifactStore(settings.paths.models_dir)
    dst = ArtifactStore(dest)
    missing = missing_artifacts(settings)
    stand_ins: list[str] = []
    for i, (name, _what) in enumerate(required_artifacts(settings).items()):
        if name not in missing:
            path = src.path(name)
            target = dest / path.name
            shutil.copy2(path, target)
            entry = src.entry(name)
            dst.register(name, target, entry.get("kind", "artifact"), entry.get("meta", {}))
            continue
        stand_ins.append(name)
        if name.startswith("encoder_"):
            continue
        if name in settings.edge.policy_artifacts.values():
            pi = next(p for p, n in settings.edge.policy_artifacts.items() if n == name)
            path = make_untrained_policy(pi, dest / f"{name}_untrained.zip", seed=seed + i)
            dst.register(name, path, POLICY_KIND, {"trained": False, "purpose": "stand-in run"})
        else:
            codec = fit_codec(
                settings.codec.codec, synthetic_corpus(512, settings.codec.latent_dim, seed + i)
            )
            path = codec.save(dest / f"{name}_synthetic.npz")
            dst.register(name, path, f"codec_{codec.codec_id}", {"synthetic": True})
    return stand_ins


# -- launching ------------------------------------------------------------------------------------
class StackError(RuntimeError):
    """A service process that exited, or did not get healthy or ready in time."""


def ugvedge_argv() -> list[str]:
    """How to start the `ugvedge` console script of this very environment."""
    exe = Path(sys.executable).with_name("ugvedge")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "ugvedge_cli.main"]


def flatten_settings(d: dict[str, Any], prefix: str = "") -> list[str]:
    """``{"paths": {"db_path": "x"}}`` -> ``["paths.db_path=x"]`` (values for ``--set``)."""
    out: list[str] = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out += flatten_settings(v, key + ".")
        else:
            out.append(f"{key}={v if isinstance(v, str) else json.dumps(v)}")
    return out


def merge_settings(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """``a`` updated by ``b``, nested sections merged."""
    out = dict(a)
    for k, v in b.items():
        out[k] = (
            merge_settings(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
        )
    return out


def global_options(
    overrides: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
    *,
    log_level: str | None = None,
    config_file: str | None = None,
) -> list[str]:
    """The `ugvedge` global options giving a child process this process's settings: the
    ``--config`` file, the ``--set`` overrides, then ``extra`` (what the launching command sets
    for its children: ports, the run's database, a stand-in models directory)."""
    out: list[str] = []
    if log_level:
        out += ["--log-level", log_level]
    if config_file:
        out += ["--config", str(config_file)]
    for item in flatten_settings(merge_settings(dict(overrides or {}), dict(extra or {}))):
        out += ["--set", item]
    return out


def _probe(name: str) -> tuple[str, int]:
    """Service name -> (health_cmd service, pair): ``world-2`` -> ("world", 2)."""
    base, _, idx = name.partition("-")
    return (base, int(idx)) if base == "world" and idx else (base, 0)


class Launcher(Supervisor):
    """`ugvedge` service processes (each in its own process group, logs under ``log_dir``):
    ``start`` one, wait until services are healthy (``wait_healthy``: the probes of `ugvedge
    health`) or an edge has written its ready file (``start_edge``), ``stop``/``kill`` one,
    ``stop_all`` (also on leaving a ``with`` block). Failures raise ``StackError`` with the
    child's last log lines."""

    def __init__(
        self,
        settings: Settings,
        log_dir: Path,
        *,
        globals_: Iterable[str] = (),
        prog: list[str] | None = None,
        env: dict[str, str] | None = None,
    ) -> None:
        super().__init__(log_dir, env=env)
        self.settings = settings
        self.globals = list(globals_)
        self.prog = prog or ugvedge_argv()

    def __enter__(self) -> Launcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()

    def start_service(self, name: str, argv: list[str]) -> Child:
        """``ugvedge <globals> <argv>`` as the child ``name``."""
        return self.start(name, [*self.prog, *self.globals, *argv])

    def check_children(self, allowed_exit: set[str] | None = None) -> None:
        """StackError if a child exited (those in ``allowed_exit`` may exit with 0)."""
        bad = self.failed(allowed_exit=allowed_exit)
        if bad:
            c = bad[0]
            raise StackError(
                f"{c.name} exited with code {c.proc.returncode}; last log lines "
                f"({c.log_path}):\n{c.log_tail()}"
            )

    def wait_healthy(
        self,
        names: Iterable[str],
        *,
        timeout_s: float = 180.0,
        allowed_exit: set[str] | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        """Until every service in ``names`` (world, world-1, edge, proxy) answers as healthy."""
        from ugvedge_cli.health_cmd import check

        pending = {_probe(n) for n in names}
        deadline = time.monotonic() + timeout_s
        while pending:
            self.check_children(allowed_exit)
            pending = {
                p for p in pending if not check(p[0], self.settings, pair=p[1], timeout_s=1.0)[0]
            }
            if not pending:
                return
            if time.monotonic() > deadline:
                names_left = sorted(f"{b}-{i}" if i else b for b, i in pending)
                raise StackError(f"not healthy after {timeout_s:.0f} s: {names_left}")
            sleep(0.3)

    def start_edge(
        self,
        name: str = "edge",
        argv: Iterable[str] = (),
        *,
        free_ports: bool = False,
        timeout_s: float = 120.0,
    ) -> tuple[Child, dict[str, Any]]:
        """Start `ugvedge edge` (``--host 127.0.0.1 --port 0 --admin-port 0`` with
        ``free_ports``) and wait for its ready file; the child and the file's content (pid,
        grpc_port, admin_port)."""
        ports = ["--host", "127.0.0.1", "--port", "0", "--admin-port", "0"] if free_ports else []
        extra = list(argv)
        return self.start_with_ready_file(
            name,
            lambda ready: [
                *self.prog,
                *self.globals,
                "edge",
                *ports,
                *extra,
                "--ready-file",
                str(ready),
            ],
            timeout_s,
            error=StackError,
        )
