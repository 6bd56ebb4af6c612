"""`ugvedge eval --strategy ...`: episodes through training.pair_loop.InProcessPair."""

from __future__ import annotations

from typing import Any

import typer

from ugvedge_cli.common import fail, write_json


def eval_pipeline(
    settings: Any,
    *,
    controller: str,
    strategy: str,
    seeds: list[int],
    split: str,
    lidar_preset: str | None,
    coherence_slots: int,
    workers: int,
    per_episode: bool,
    json_path: str | None,
    stand_in_encoders: bool = False,
    record: bool = False,
) -> dict[str, Any]:
    """Evaluate ``controller`` (policies|expert) with k ``strategy``; print and write the JSON."""
    from edge_service.strategies import StrategyError, strategy_from_settings
    from training.evaluate import EvalSpec, evaluate
    from ugv_client.artifacts_loader import ModelArtifactError
    from ugvedge.artifacts import ArtifactError

    if controller not in ("policies", "expert"):
        fail(f"--controller must be policies or expert with --strategy, got {controller!r}")
    try:
        strategy_from_settings(strategy, settings)
        settings.sim.preset(lidar_preset)
    except (StrategyError, ValueError) as exc:
        fail(str(exc))
    if stand_in_encoders and (controller != "expert" or strategy.strip().lower() == "drl"):
        fail("--stand-in-encoders is only for --controller expert with a non-drl strategy")
    spec = EvalSpec(
        settings_json=settings.model_dump_json(),
        strategy=strategy,
        controller=controller,
        lidar_preset=lidar_preset or settings.sim.lidar_preset,
        models_dir=str(settings.paths.models_dir),
        policy_paths=None,
        coherence_slots=coherence_slots,
        untrained=stand_in_encoders,
    )
    try:
        out = evaluate(spec, seeds, workers=workers)
    except (ArtifactError, ModelArtifactError) as exc:
        fail(str(exc))
    except RuntimeError as exc:
        fail(str(exc))
    out = {"split": split, "seeds": [seeds[0], seeds[-1]], **out}
    out["k_initial"] = settings.codec.k_initial  # first frames' k for drl/random/greedy
    if stand_in_encoders:
        out["encoders"] = "stand-in (untrained; the expert reads no latent)"
    if coherence_slots != 1:
        out["coherence_slots"] = coherence_slots
    if not per_episode:
        out.pop("per_episode", None)
    typer.echo(
        f"{controller}/{strategy}: {out['successes']}/{out['episodes']} success "
        f"({out['success_rate']:.1%}, 95% CI {out['ci95'][0]:.1%}-{out['ci95'][1]:.1%}), "
        f"k {out['mean_k_front']:.1f}/{out['mean_k_rear']:.1f}, T_up {out['mean_t_up_ms']:.1f} ms, "
        f"reasons {out['reasons']}",
        err=True,
    )
    write_json(out, json_path)
    if record:
        record_in_manifest(settings, out)
    return out


def record_in_manifest(settings: Any, out: dict[str, Any]) -> list[str]:
    """Store this evaluation's figures in the evaluated policies' manifest meta under
    ``eval["<controller>/<strategy>/<preset>/<split>"]`` (same files, same hashes)."""
    from ugvedge.artifacts import ArtifactStore

    if out["controller"] != "policies":
        return []
    store = ArtifactStore(settings.paths.models_dir)
    names = settings.edge.policy_artifacts
    pis = ["pi1", "pi2"] + (["pi3"] if out["strategy"].startswith("drl") else [])
    key = f"{out['controller']}/{out['strategy']}/{out['lidar_preset']}/{out['split']}"
    figures = {k: v for k, v in out.items() if k != "per_episode"}
    done = []
    for pi in pis:
        entry = store.entry(names[pi])
        meta = dict(entry.get("meta", {}))
        meta.setdefault("eval", {})[key] = figures
        store.register(names[pi], store.path(names[pi]), entry["kind"], meta)
        done.append(names[pi])
    return done
