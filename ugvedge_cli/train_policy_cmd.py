"""`ugvedge train phase1 | phase1-ppo | phase1-ppo-validate | phase2 | all`: the served policies
(registered on the train sub-app).

phase1: DAgger from the privileged expert into SB3 PPO pi1/pi2 (training/phase1.py);
phase1-ppo: pi1 and pi2 by PPO in the same episodes, warm-started from the DAgger students or
from scratch (training/phase1_ppo.py; its flags are the fields of settings.phase1_ppo and it
never writes models/); phase1-ppo-validate: the registered pi1/pi2 against runs' PPO pi1/pi2 on
paired validation seeds, and with --promote the one explicit step that ships a run;
phase2: PPO pi3 on KSelect-v0 with pi1*, pi2* frozen (training/phase2.py). Each writes its run
under runs/ (checkpoints, episodes.csv, TensorBoard) and, unless --no-register, copies the
chosen policies to models/pi{1,2,3}.zip and registers them in models/manifest.json with the
command, seed, steps, wall time and validation figures.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from ugvedge.config import Phase1Settings, Phase2Settings, Pi3CloneSettings
from ugvedge_cli.common import fail, frozen_control_paths, settings_from, write_json
from ugvedge_cli.settings_flags import settings_flags
from ugvedge_cli.train_cmd import _command_line, app


def _sha256(path: str | Path) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _register(settings: Any, pi: str, src: Path, meta: dict[str, Any]) -> str:
    from edge_service.policies import POLICY_KIND, load_ppo
    from ugvedge.artifacts import ArtifactStore

    load_ppo(pi, src)  # refuse to register a model of the wrong spaces
    models = Path(settings.paths.models_dir)
    models.mkdir(parents=True, exist_ok=True)
    name = settings.edge.policy_artifacts[pi]
    dst = models / f"{name}.zip"
    shutil.copy2(src, dst)
    ArtifactStore(models).register(name, dst, POLICY_KIND, {"trained": True, **meta})
    return str(dst)


# a developer switch for the tests (untrained encoders + dev codec, never registered): hidden
Untrained = Annotated[
    bool, typer.Option("--untrained", hidden=True, help="developer: untrained encoders, dev codec")
]
_NEVER_REGISTERED = "--untrained runs are for tests; they are never registered"


def run_phase1(
    ctx: typer.Context,
    settings: Any,
    *,
    run_dir: Path,
    resume: bool,
    register: bool,
    collect_scans: bool,
    untrained: bool,
) -> dict[str, Any]:
    from training.phase1 import Phase1Config, collect_expert_scans, train_phase1

    p = settings.phase1
    try:
        settings.sim.preset(p.lidar_preset)
    except ValueError as exc:
        fail(str(exc))
    cfg = Phase1Config.from_settings(p, untrained=untrained)
    t0 = time.perf_counter()
    try:
        if collect_scans:
            return collect_expert_scans(settings, run_dir, cfg)
        summary = train_phase1(settings, run_dir, cfg, resume=resume)
    except (RuntimeError, ValueError) as exc:
        fail(str(exc))
    summary["cli_wall_s"] = round(time.perf_counter() - t0, 1)
    best = next(v for v in summary["val"] if v["round"] == summary["best_round"])
    if register:
        if untrained:
            fail(_NEVER_REGISTERED)
        meta = {
            "command": _command_line(),
            "seed": p.seed,
            "method": "DAgger from the privileged expert into the PPO policy mean (phase 1)",
            "lidar_preset": p.lidar_preset,
            "rounds": summary["rounds_done"],
            "best_round": summary["best_round"],
            "steps": int(best["samples"]),
            "wall_s": round(float(summary["wall_s"]), 1),
            "validation": best,
        }
        summary["registered"] = {
            pi: _register(settings, pi, Path(summary["best_dir"]) / f"{pi}.zip", meta)
            for pi in ("pi1", "pi2")
        }
    return summary


@app.command("phase1")
@settings_flags("phase1", Phase1Settings)
def train_phase1_cmd(
    ctx: typer.Context,
    settings_overrides: dict[str, Any],
    run_dir: Annotated[Path, typer.Option("--run-dir")] = Path("runs/phase1"),
    resume: Annotated[bool, typer.Option("--resume", help="continue a killed run")] = False,
    register: Annotated[
        bool, typer.Option("--register/--no-register", help="copy + register in models/")
    ] = True,
    collect_scans: Annotated[
        bool,
        typer.Option("--collect-scans", help="only record round 0's expert scans (no encoder)"),
    ] = False,
    untrained: Untrained = False,
    json_path: Annotated[str | None, typer.Option("--json")] = None,
) -> None:
    """Phase 1: pi1 and pi2 (SB3 PPO) by DAgger from the privileged expert, k varied, latency
    active. A killed run continues with the same flags plus --resume."""
    out = run_phase1(
        ctx,
        settings_from(ctx, **settings_overrides),
        run_dir=run_dir,
        resume=resume,
        register=register and not collect_scans,
        collect_scans=collect_scans,
        untrained=untrained,
    )
    typer.echo(
        f"phase1: {out.get('rounds_done', 0)} rounds, best {out.get('best_round')}", err=True
    )
    write_json(out, json_path)


def run_phase2(
    ctx: typer.Context,
    settings: Any,
    *,
    run_dir: Path,
    resume: bool,
    register: bool,
    pi1: str | None,
    pi2: str | None,
    untrained: bool,
    init_from: str | None = None,
) -> dict[str, Any]:
    from training.phase2 import Phase2Config, train_phase2

    p1, p2 = frozen_control_paths(settings, pi1, pi2, "phase 2")
    p = settings.phase2
    cfg = Phase2Config.from_settings(
        p, pi1_path=p1, pi2_path=p2, untrained=untrained, init_from=init_from or ""
    )
    try:
        summary = train_phase2(settings, run_dir, cfg, resume=resume)
    except (RuntimeError, ValueError) as exc:
        fail(str(exc))
    if register:
        if untrained:
            fail(_NEVER_REGISTERED)
        best_val = max(
            summary["val"], key=lambda v: (v["success_rate"], v["reward_per_step"]), default=None
        )
        meta = {
            "command": _command_line(),
            "seed": p.seed,
            "method": "PPO on KSelect-v0 with pi1*, pi2* frozen (phase 2)",
            "lidar_preset": p.lidar_preset,
            "steps": int(summary["timesteps"]),
            # the shipped weights: the validation checkpoint chosen (best.zip), not the last
            "checkpoint_timestep": best_val["timestep"] if best_val else int(summary["timesteps"]),
            "wall_s": round(float(summary["wall_s"]), 1),
            "w6": p.w6,
            "w7": p.w7,
            "coherence_slots": p.coherence_slots,
            "init_from": _init_from_meta(init_from) if init_from else "scratch",
            "channel_mode": settings.channel.mode,
            "ray_caster": settings.sim.lidar_backend,
            # the frozen pi1/pi2 of its episodes: a pi3 answers for the controllers it saw
            "frozen_sha256": {"pi1": _sha256(p1), "pi2": _sha256(p2)},
            "ppo": {
                k: getattr(cfg, k)
                for k in ("head", "gamma", "gae_lambda", "ent_coef", "n_epochs", "n_steps")
                + ("lr", "shaping")
            },
            "validation": best_val,
        }
        summary["registered"] = {"pi3": _register(settings, "pi3", Path(summary["best"]), meta)}
    return summary


def _init_from_meta(init_from: str) -> dict[str, Any]:
    """Path and sha256 of a warm start; for a behaviour-cloned one (``train pi3-clone``'s
    clone.zip beside its summary.json) also how it was made: rule, episodes, fit figures."""
    from training.pi3_clone import METHOD

    meta: dict[str, Any] = {"path": init_from, "sha256": _sha256(init_from)}
    summary = Path(init_from).with_name("summary.json")
    if Path(init_from).name == "clone.zip" and summary.is_file():
        s = json.loads(summary.read_text())
        if s.get("method") == METHOD:
            meta["warm_start"] = {
                k: s.get(k)
                for k in ("method", "plan", "settings", "episodes", "holdout_episodes")
                + ("rule_success_rate", "holdout", "command")
            }
    return meta


@app.command("pi3-clone")
@settings_flags("pi3_clone", Pi3CloneSettings)
def train_pi3_clone_cmd(
    ctx: typer.Context,
    settings_overrides: dict[str, Any],
    pi1: Annotated[str | None, typer.Option("--pi1", help="pi1 zip (default: registered)")] = None,
    pi2: Annotated[str | None, typer.Option("--pi2", help="pi2 zip (default: registered)")] = None,
    run_dir: Annotated[Path, typer.Option("--run-dir")] = Path("runs/pi3_clone"),
    untrained: Untrained = False,
    json_path: Annotated[str | None, typer.Option("--json")] = None,
) -> None:
    """pi3's warm start: a rule-based k strategy (--rule, e.g. budget:1:8) drives KSelect-v0
    episodes; pi3's actor learns its k, its critic the returns (phase 2's gamma, w6, w7,
    head). Writes <run-dir>/clone.zip, for `train phase2 --init-from`; never registers.
    Rerunning the same command resumes the episode collection."""
    from edge_service.strategies import StrategyError
    from training.phase2 import Phase2Config
    from training.pi3_clone import clone_pi3

    settings = settings_from(ctx, **settings_overrides)
    p1, p2 = frozen_control_paths(settings, pi1, pi2, "pi3-clone")
    phase2 = Phase2Config.from_settings(
        settings.phase2, pi1_path=p1, pi2_path=p2, untrained=untrained
    )
    try:
        out = clone_pi3(settings, run_dir, settings.pi3_clone, phase2, command=_command_line())
    except (StrategyError, RuntimeError, ValueError) as exc:
        fail(str(exc))
    h = out["holdout"] or out["fit"]
    typer.echo(
        f"pi3 clone of {out['plan']['rule']}: {out['episodes']} episodes "
        f"(rule success {out['rule_success_rate']:.0%}); served k within 2 of the rule's: "
        f"front {h['front']['within_2']:.0%}, rear {h['rear']['within_2']:.0%}",
        err=True,
    )
    write_json(out, json_path)


@app.command("phase2")
@settings_flags("phase2", Phase2Settings)
def train_phase2_cmd(
    ctx: typer.Context,
    settings_overrides: dict[str, Any],
    pi1: Annotated[str | None, typer.Option("--pi1", help="pi1 zip (default: registered)")] = None,
    pi2: Annotated[str | None, typer.Option("--pi2", help="pi2 zip (default: registered)")] = None,
    run_dir: Annotated[Path, typer.Option("--run-dir")] = Path("runs/phase2"),
    resume: Annotated[bool, typer.Option("--resume")] = False,
    register: Annotated[bool, typer.Option("--register/--no-register")] = True,
    init_from: Annotated[
        str | None,
        typer.Option("--init-from", help="start from this pi3 zip's weights (a fine-tune)"),
    ] = None,
    untrained: Untrained = False,
    json_path: Annotated[str | None, typer.Option("--json")] = None,
) -> None:
    """Phase 2: pi3 (SB3 PPO, MultiDiscrete [127, 127]) with pi1*, pi2* frozen; r3 with w6, w7.
    A killed run continues with the same flags plus --resume."""
    if init_from is not None and not Path(init_from).is_file():
        fail(f"--init-from {init_from}: no such file")
    out = run_phase2(
        ctx,
        settings_from(ctx, **settings_overrides),
        run_dir=run_dir,
        resume=resume,
        register=register,
        pi1=pi1,
        pi2=pi2,
        untrained=untrained,
        init_from=init_from,
    )
    typer.echo(f"phase2: {out['timesteps']} steps, {out['episodes']} episodes", err=True)
    write_json(out, json_path)


@app.command("all")
def train_all_cmd(
    ctx: typer.Context,
    seed: Annotated[int | None, typer.Option("--seed", help="phase1.seed and phase2.seed")] = None,
    steps: Annotated[
        int | None, typer.Option("--steps", min=1, help="phase 2 PPO timesteps (phase2.steps)")
    ] = None,
    w6: Annotated[float | None, typer.Option("--w6", help="phase2.w6")] = None,
    w7: Annotated[float | None, typer.Option("--w7", help="phase2.w7")] = None,
    preset: Annotated[
        str | None, typer.Option("--lidar-preset", help="phase1/phase2.lidar_preset")
    ] = None,
    workers: Annotated[
        int | None, typer.Option("--workers", min=1, help="phase1.workers and phase2.envs")
    ] = None,
    runs: Annotated[Path, typer.Option("--runs-dir")] = Path("runs"),
    resume: Annotated[bool, typer.Option("--resume")] = False,
    json_path: Annotated[str | None, typer.Option("--json")] = None,
) -> None:
    """Phase 1 then phase 2 with one seed (settings.phase1, settings.phase2); both registered
    in models/."""
    settings = settings_from(
        ctx,
        phase1={"seed": seed, "lidar_preset": preset, "workers": workers},
        phase2={"seed": seed, "steps": steps, "w6": w6, "w7": w7, "lidar_preset": preset,
                "envs": workers},
    )  # fmt: skip
    p1 = run_phase1(
        ctx,
        settings,
        run_dir=runs / "phase1",
        resume=resume,
        register=True,
        collect_scans=False,
        untrained=False,
    )
    p2 = run_phase2(
        ctx,
        settings,
        run_dir=runs / "phase2",
        resume=resume,
        register=True,
        pi1=None,
        pi2=None,
        untrained=False,
    )
    write_json({"phase1": p1, "phase2": p2}, json_path)


# --------------------------------------------------------------------------- phase 1 by PPO
_VAL_FIELDS = ("val_episodes", "val_strategies", "val_workers")


def _validation_settings(settings: Any) -> dict[str, Any]:
    """What a phase-1 validation's outcomes depend on (not its worker count)."""
    p = settings.phase1_ppo
    return {
        "episodes_per_strategy": p.val_episodes,
        "strategies": list(p.val_strategies),
        "lidar_preset": p.lidar_preset,
    }


def _same_validation(
    old: dict[str, Any],
    saved: Path,
    candidates: dict[str, dict[str, str]],
    hashes: dict[str, dict[str, str]],
    settings: Any,
) -> bool:
    """Whether a saved validation holds these candidates under these settings: the same files
    (by sha256 where it recorded them, else by path and not modified since it was written)."""
    if {k: old.get(k) for k in _validation_settings(settings)} != _validation_settings(settings):
        return False
    got = {n: c.get("paths") for n, c in old.get("candidates", {}).items()}
    if got != candidates:
        return False
    if "sha256" in old:
        return bool(old["sha256"] == hashes)
    written = saved.stat().st_mtime
    return all(Path(p).stat().st_mtime < written for c in candidates.values() for p in c.values())


def _registered_pair_paths(settings: Any) -> dict[str, str]:
    from ugvedge.artifacts import ArtifactError, ArtifactStore

    store = ArtifactStore(settings.paths.models_dir)
    names = settings.edge.policy_artifacts
    try:
        return {pi: str(store.path(names[pi])) for pi in ("pi1", "pi2")}
    except ArtifactError as exc:
        fail(f"the registered pi1/pi2 are needed: {exc} (or pass --pi1/--pi2)")


def _default_run_dir(settings: Any) -> Path:
    c = settings.phase1_ppo
    return Path(settings.paths.runs_dir) / f"phase1_ppo_{c.init}_s{c.seed}"


def _phase1_ppo_settings() -> Any:
    from ugvedge.config import Phase1PpoSettings

    return Phase1PpoSettings


@app.command("phase1-ppo")
@settings_flags("phase1_ppo", _phase1_ppo_settings(), exclude=_VAL_FIELDS)
def train_phase1_ppo_cmd(
    ctx: typer.Context,
    settings_overrides: dict[str, Any],
    pi1: Annotated[
        Path | None, typer.Option("--pi1", help="warm start pi1 zip (default: registered)")
    ] = None,
    pi2: Annotated[
        Path | None, typer.Option("--pi2", help="warm start pi2 zip (default: registered)")
    ] = None,
    run_dir: Annotated[
        Path | None,
        typer.Option("--run-dir", help="default: <runs_dir>/phase1_ppo_<init>_s<seed>"),
    ] = None,
    untrained: Untrained = False,
    json_path: Annotated[str | None, typer.Option("--json", help="summary JSON")] = None,
) -> None:
    """Phase 1 by PPO: pi1 and pi2 learn in the same episodes (Algorithm 1), warm-started from
    the registered DAgger students (--init dagger: critics fitted first, BC term annealed) or
    from scratch. Rerunning the same command resumes from the last checkpoint; writes nothing
    to models/ (ship with `ugvedge train phase1-ppo-validate --promote`)."""
    from training.phase1_ppo import train_phase1_ppo
    from ugv_client.artifacts_loader import ModelArtifactError
    from ugvedge.artifacts import ArtifactError

    settings = settings_from(ctx, **settings_overrides)
    cfg = settings.phase1_ppo
    try:
        settings.sim.preset(cfg.lidar_preset)
    except ValueError as exc:
        fail(str(exc))
    init_paths = None
    if cfg.init == "dagger":
        if (pi1 is None) != (pi2 is None):
            fail("--pi1 and --pi2 go together")
        init_paths = (
            {"pi1": str(pi1), "pi2": str(pi2)} if pi1 and pi2 else _registered_pair_paths(settings)
        )
    rd = run_dir or _default_run_dir(settings)
    typer.echo(
        f"phase1-ppo: {cfg.init}, seed {cfg.seed}, {cfg.episodes} episodes -> {rd}", err=True
    )
    try:
        out = train_phase1_ppo(
            settings, rd, init_paths=init_paths, untrained=untrained, command=_command_line()
        )
    except (RuntimeError, ValueError, ArtifactError, ModelArtifactError) as exc:
        fail(str(exc))
    typer.echo(
        f"phase1-ppo: {out['episodes_done']} episodes, {out['updates']} updates, "
        f"{out['wall_s_per_episode']:.2f} s per episode, training success "
        f"{out['training_success_rate']:.0%} -> {out['final_dir']}",
        err=True,
    )
    write_json(out, json_path)


def _method(state: dict[str, Any]) -> str:
    c = state["config"]
    if c["init"] == "scratch":
        return "PPO from scratch, pi1 and pi2 in the same episodes (Algorithm 1, phase 1)"
    return (
        "PPO, pi1 and pi2 in the same episodes (Algorithm 1, phase 1), warm-started from the "
        f"DAgger students: critics fitted {c['critic_warmup_rollouts']} rollouts with the actors "
        f"frozen, BC toward the expert's labels annealed from {c['bc_coef']} to 0 over "
        f"{c['bc_anneal_updates']} actor updates"
    )


@app.command("phase1-ppo-validate")
@settings_flags("phase1_ppo", _phase1_ppo_settings(), only=(*_VAL_FIELDS, "lidar_preset"))
def validate_phase1_ppo_cmd(
    ctx: typer.Context,
    settings_overrides: dict[str, Any],
    run_dirs: Annotated[
        list[Path], typer.Option("--run-dir", help="phase1-ppo run dir(s); repeatable")
    ],
    baseline_pi1: Annotated[
        Path | None, typer.Option("--baseline-pi1", help="baseline pi1 (default: registered)")
    ] = None,
    baseline_pi2: Annotated[
        Path | None, typer.Option("--baseline-pi2", help="baseline pi2 (default: registered)")
    ] = None,
    promote: Annotated[
        bool,
        typer.Option(
            "--promote",
            help="copy the (single) run's final pi1/pi2 to models/ and register them, if they "
            "validate at least as well as the baseline (pooled successes)",
        ),
    ] = False,
    force: Annotated[
        bool, typer.Option("--force", help="--promote even if the baseline validates better")
    ] = False,
    reuse_validation: Annotated[
        bool,
        typer.Option(
            "--reuse-validation",
            help="take <run-dir>/validation.json instead of validating again, if it holds the "
            "same baseline and candidate files (sha256) under the same validation settings",
        ),
    ] = False,
    untrained: Untrained = False,
    json_path: Annotated[str | None, typer.Option("--json", help="validation JSON")] = None,
) -> None:
    """Validate the registered pi1/pi2 (the DAgger students) and each run's final PPO pi1/pi2
    on the same validation seeds under each validation k strategy (paired, Wilson CIs, McNemar
    against the baseline); writes <run-dir>/validation.json. --promote ships one run."""
    import json

    from training.phase1_ppo import validate_phase1

    settings = settings_from(ctx, **settings_overrides)
    if (baseline_pi1 is None) != (baseline_pi2 is None):
        fail("--baseline-pi1 and --baseline-pi2 go together")
    if promote and len(run_dirs) != 1:
        fail("--promote takes exactly one --run-dir")
    if promote and untrained:
        fail(_NEVER_REGISTERED)
    base = (
        {"pi1": str(baseline_pi1), "pi2": str(baseline_pi2)}
        if baseline_pi1 and baseline_pi2
        else _registered_pair_paths(settings)
    )
    candidates: dict[str, dict[str, str]] = {"baseline": base}
    states: dict[str, dict[str, Any]] = {}
    for rd in run_dirs:
        final = rd / "final"
        if not all((final / f"{pi}.zip").exists() for pi in ("pi1", "pi2")):
            fail(f"{rd}: no final/pi1.zip, pi2.zip (has the run finished?)")
        name = rd.name if rd.name not in candidates else str(rd)
        candidates[name] = {pi: str(final / f"{pi}.zip") for pi in ("pi1", "pi2")}
        states[name] = json.loads((rd / "summary.json").read_text())
    hashes = {n: {pi: _sha256(p) for pi, p in c.items()} for n, c in candidates.items()}
    result = None
    if reuse_validation:
        saved = run_dirs[0] / "validation.json"
        if len(run_dirs) != 1 or not saved.exists():
            fail("--reuse-validation needs one --run-dir with a validation.json")
        old = json.loads(saved.read_text())
        if not _same_validation(old, saved, candidates, hashes, settings):
            fail(
                f"{saved} was made with other files or validation settings: validate again "
                "(without --reuse-validation)"
            )
        result = old
    if result is None:
        try:
            result = validate_phase1(settings, candidates, untrained=untrained)
        except (RuntimeError, ValueError) as exc:
            fail(str(exc))
        result["sha256"] = hashes
    for rd in run_dirs:
        (rd / "validation.json").write_text(json.dumps(result, indent=2))
    for name, c in result["candidates"].items():
        p = c["pooled"]
        vs = c.get("vs_baseline", {}).get("pooled")
        typer.echo(
            f"{name}: {p['successes']}/{p['episodes']} ({p['success_rate']:.0%}, 95% CI "
            f"{p['ci95'][0]:.0%}-{p['ci95'][1]:.0%})"
            + (f", McNemar p vs baseline {vs['mcnemar_p']:.3g}" if vs else ""),
            err=True,
        )
    if promote:
        name = list(candidates)[1]
        c = result["candidates"][name]
        if not c["at_least_as_good"] and not force:
            fail(
                f"{name} validates worse than the baseline ({c['pooled']['successes']} vs "
                f"{result['candidates']['baseline']['pooled']['successes']} successes): not "
                "promoted (--force to ship it anyway)"
            )
        st = states[name]
        if st.get("untrained"):
            fail(f"{name} was trained with --untrained; it is never registered")
        from training.phase1_ppo import _read_rows

        rows = _read_rows(Path(st["episodes_csv"]))
        meta = {
            "command": st.get("command", ""),
            "promote_command": _command_line(),
            "seed": st["config"]["seed"],
            "method": _method(st),
            "init": st["config"]["init"],
            "lidar_preset": st["config"]["lidar_preset"],
            "episodes": int(st["episodes_done"]),
            "steps": sum(int(r["steps"]) for r in rows),
            "updates": int(st["updates"]),
            "wall_s": round(float(st["wall_s"]), 1),
            "warm_start_sha256": st.get("init_sha256", {}),
            "ppo": {
                k: st["config"][k] for k in ("learning_rate", "gamma", "gae_lambda", "n_epochs")
            }
            | {k: st["config"][k] for k in ("batch_size", "clip_range", "target_kl")},
            "validation": {
                "pooled": c["pooled"],
                "per_strategy": {
                    s: {k: r[k] for k in ("episodes", "successes", "success_rate", "ci95")}
                    for s, r in c["strategies"].items()
                },
                "baseline_pooled": result["candidates"]["baseline"]["pooled"],
                "vs_baseline": c["vs_baseline"],
                "seeds": result["seeds"],
            },
        }
        result["registered"] = {
            pi: _register(settings, pi, Path(candidates[name][pi]), meta) for pi in ("pi1", "pi2")
        }
        typer.echo(f"promoted {name}: {result['registered']}", err=True)
    write_json(result, json_path)
