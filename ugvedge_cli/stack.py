"""The local stack's service commands, written once: `ugvedge up` runs them as child processes
and docker/compose.yaml runs the same ones (tests/cli/test_compose.py checks that they agree).

Also: which shipped artifacts a real run needs, and the explicitly requested, loudly labelled
stand-in models directory for a run without them.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

from ugvedge.artifacts import ArtifactError, ArtifactStore
from ugvedge.config import ROLES, Settings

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
    out = {f"encoder_{r}": f"on-board PointNet++ encoder ({r})" for r in ROLES}
    for r in ROLES:
        name = settings.edge.codec_artifact.format(codec=settings.codec.codec, role=r)
        out[name] = f"{settings.codec.codec} codec basis ({r})"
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
