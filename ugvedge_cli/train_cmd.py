"""`ugvedge train ...`: the training pipeline's commands (encoder pre-training, codec bases;
later phases add phase1, phase2, all)."""

from __future__ import annotations

import logging
import shlex
import sys
from pathlib import Path
from typing import Annotated

import typer

from ugvedge_cli.common import fail, settings_from, write_json

app = typer.Typer(help="Train the encoders, codec bases and policies.", no_args_is_help=True)


def _command_line() -> str:
    """The invocation, for the manifest (``ugvedge train ...``)."""
    return "ugvedge " + " ".join(shlex.quote(a) for a in sys.argv[1:])


@app.command("encoder")
def train_encoder(
    ctx: typer.Context,
    seed: Annotated[int | None, typer.Option("--seed", help="pretrain.seed")] = None,
    episodes: Annotated[
        int | None, typer.Option("--episodes", min=1, help="train rollouts (train seeds)")
    ] = None,
    val_episodes: Annotated[
        int | None,
        typer.Option("--val-episodes", min=1, help="validation rollouts (validation seeds)"),
    ] = None,
    epochs: Annotated[int | None, typer.Option("--epochs", min=1)] = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="continue from the last checkpoint of this run")
    ] = False,
    run_dir: Annotated[
        Path | None, typer.Option("--run-dir", help="data/checkpoints/logs (default runs/encoder)")
    ] = None,
    max_steps: Annotated[
        int | None, typer.Option("--max-steps", min=1, help="cap optimizer steps per role")
    ] = None,
    compile_: Annotated[
        bool | None,
        typer.Option("--compile/--no-compile", help="torch.compile the training step"),
    ] = None,
    record_every: Annotated[
        int | None, typer.Option("--record-every", min=1, help="slots between kept scans")
    ] = None,
    preset: Annotated[
        str | None, typer.Option("--preset", help="LiDAR preset of the dataset (default paper)")
    ] = None,
    json_path: Annotated[
        str | None, typer.Option("--json", help="summary JSON ('-' = stdout)")
    ] = None,
) -> None:
    """Pre-train the front and rear PointNet++ encoders on noisy expert rollouts.

    Writes models/encoder_front.pt and models/encoder_rear.pt and registers them in
    models/manifest.json. A killed run continues with the same flags plus --resume.
    """
    settings = settings_from(
        ctx,
        pretrain={
            "seed": seed,
            "train_episodes": episodes,
            "val_episodes": val_episodes,
            "epochs": epochs,
            "compile": compile_,
            "record_every": record_every,
            "lidar_preset": preset,
        },
    )
    pt = settings.pretrain
    try:
        settings.sim.preset(pt.lidar_preset)
    except ValueError as exc:
        fail(str(exc))
    from training.encoder_pretrain import pretrain_encoders

    rd = run_dir or settings.paths.runs_dir / "encoder"
    logging.getLogger(__name__).info(
        "encoder pre-training: %d train / %d validation episodes, %d epochs, seed %d, run dir %s",
        pt.train_episodes,
        pt.val_episodes,
        pt.epochs,
        pt.seed,
        rd,
    )
    try:
        summary = pretrain_encoders(
            settings,
            run_dir=Path(rd),
            models_dir=Path(settings.paths.models_dir),
            train_episodes=pt.train_episodes,
            val_episodes=pt.val_episodes,
            epochs=pt.epochs,
            seed=pt.seed,
            resume=resume,
            command=_command_line(),
            use_compile=pt.compile,
            max_steps=max_steps,
        )
    except (RuntimeError, ValueError) as exc:
        fail(str(exc))
    for role, r in summary["roles"].items():
        vm = r["val_metrics"]
        typer.echo(
            f"{role}: {r['train_samples']} train / {r['val_samples']} val samples, "
            f"val loss {vm['val_loss']:.4f}, train {r['train_wall_s']:.0f} s -> {r['artifact']}"
        )
    write_json(summary, json_path)


@app.command("codec")
def train_codec(
    ctx: typer.Context,
    episodes: Annotated[
        int | None, typer.Option("--episodes", min=1, help="corpus rollouts (validation seeds)")
    ] = None,
    trace_episodes: Annotated[
        int | None,
        typer.Option("--trace-episodes", min=0, help="clean rollouts in models/latent_traces.npz"),
    ] = None,
    run_dir: Annotated[
        Path | None, typer.Option("--run-dir", help="corpus data (default runs/codec)")
    ] = None,
    json_path: Annotated[
        str | None, typer.Option("--json", help="summary JSON ('-' = stdout)")
    ] = None,
) -> None:
    """Fit the LSA (and prefix) bases per role on latents of held-out rollouts.

    Needs the trained encoders (models/encoder_*.pt). Writes models/codec_{lsa,prefix}_{role}.npz
    and models/latent_traces.npz (registered in the manifest) and the k-curves under docs/.
    """
    settings = settings_from(ctx)
    from training.codec_fit import REPORT_K, fit_codecs
    from ugv_client.artifacts_loader import ModelArtifactError

    try:
        summary = fit_codecs(
            settings,
            run_dir=Path(run_dir or settings.paths.runs_dir / "codec"),
            models_dir=Path(settings.paths.models_dir),
            docs_dir=Path(settings.paths.docs_dir),
            command=_command_line(),
            episodes=episodes,
            trace_episodes=trace_episodes,
        )
    except (ModelArtifactError, RuntimeError, ValueError) as exc:
        fail(str(exc))
    typer.echo(
        f"corpus: {summary['corpus']['samples_per_role']} latents per role from "
        f"{summary['corpus']['episodes']} episodes; traces: {summary['traces']['slots']} slots"
    )
    ks = [str(k) for k in REPORT_K]
    typer.echo(
        "| codec | "
        + " | ".join(f"EV k={k}" for k in ks)
        + " | "
        + " | ".join(f"MSE k={k}" for k in ks)
        + " |"
    )
    typer.echo("|---" * (1 + 2 * len(ks)) + "|")
    for name, c in summary["codecs"].items():
        mse = (
            c["reconstruction_mse_at_k"]["held_out_traces"]
            or c["reconstruction_mse_at_k"]["corpus"]
        )
        typer.echo(
            f"| {name} | "
            + " | ".join(f"{c['explained_variance_at_k'][k]:.3f}" for k in ks)
            + " | "
            + " | ".join(f"{mse[k]:.2e}" for k in ks)
            + " |"
        )
    write_json(summary, json_path)


# phase1 / phase2 / all (the served policies) live in their own module
__import__("ugvedge_cli.train_policy_cmd")
