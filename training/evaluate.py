"""In-process evaluation of a controller + k strategy through the InProcessPair (eval, sweep).

Workers each build their own pair (encoders, codecs, world) and policies from paths, so nothing
unpicklable crosses a process boundary; results come back in seed order.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from ugvedge.config import Settings
from ugvedge.workers import map_in_workers, worker_state


@dataclass(frozen=True)
class EvalSpec:
    """Everything a worker needs to rebuild the pipeline (picklable)."""

    settings_json: str
    strategy: str
    controller: str  # "policies" or "expert"
    lidar_preset: str | None
    models_dir: str | None
    policy_paths: dict[str, str] | None  # pi1/pi2/pi3 zip paths; None = registered artifacts
    untrained: bool = False
    coherence_slots: int = 1


def init_eval_worker(spec: EvalSpec) -> dict[str, Any]:
    """One worker's pipeline (``ugvedge.workers`` state): pair, strategy, policies."""
    import torch

    torch.set_num_threads(1)
    from edge_service.strategies import strategy_from_settings
    from training.pair_loop import InProcessPair, untrained_pair

    settings = Settings.model_validate_json(spec.settings_json)
    kw = {"lidar_preset": spec.lidar_preset, "coherence_slots": spec.coherence_slots}
    if spec.untrained:
        pair = untrained_pair(settings, **kw)
    else:
        pair = InProcessPair.from_artifacts(settings, models_dir=spec.models_dir, **kw)
    strategy = strategy_from_settings(spec.strategy, settings)
    policies = None
    if spec.controller == "policies" or strategy.needs_pi3:
        policies = load_policy_set(settings, spec.models_dir, spec.policy_paths, strategy.needs_pi3)
    return {"pair": pair, "strategy": strategy, "policies": policies, "controller": spec.controller}


def close_eval_worker(state: dict[str, Any]) -> None:
    state["pair"].close()


def load_policy_set(
    settings: Settings,
    models_dir: str | None,
    paths: dict[str, str] | None,
    need_pi3: bool,
) -> Any:
    """pi1, pi2 (and pi3 when needed) from explicit zip paths, else the registered artifacts."""
    from edge_service.policies import PolicySet, load_ppo
    from ugvedge.artifacts import ArtifactStore

    store = ArtifactStore(models_dir or settings.paths.models_dir)
    names = settings.edge.policy_artifacts
    paths = dict(paths or {})

    def get(pi: str) -> Any:
        return load_ppo(pi, paths[pi] if pi in paths else store.path(names[pi]))

    return PolicySet(get("pi1"), get("pi2"), get("pi3") if need_pi3 else None)


def _run(seed: int) -> Any:
    w = worker_state()
    return w["pair"].run_episode(
        seed, controller=w["controller"], policies=w["policies"], strategy=w["strategy"]
    )


def evaluate(spec: EvalSpec, seeds: list[int], *, workers: int = 1, progress: bool = True) -> dict:
    """Run one episode per seed; the summary dict of ``summarize_episodes`` plus per-episode."""
    from tqdm import tqdm

    from training.pair_loop import summarize_episodes

    t0 = time.perf_counter()
    results = []
    bar = tqdm(total=len(seeds), desc=f"eval {spec.strategy}", unit="ep", disable=not progress)
    try:
        for r in map_in_workers(
            init_eval_worker,
            (spec,),
            _run,
            [int(s) for s in seeds],
            workers=workers,
            close=close_eval_worker,
        ):
            results.append(r)
            bar.update(1)
            bar.set_postfix(success=f"{sum(x.success for x in results)}/{len(results)}")
    finally:
        bar.close()
    out = {
        "strategy": spec.strategy,
        "controller": spec.controller,
        "lidar_preset": spec.lidar_preset,
        **summarize_episodes(results),
        "wall_s": round(time.perf_counter() - t0, 2),
        "per_episode": [r.summary() for r in results],
    }
    return out
