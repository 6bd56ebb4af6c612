"""The paper's Table I: pi3 trained per (w6, w7), each evaluated on evaluation seeds.

Each setting trains its own pi3 (training/phase2.py, resumable, its own run dir) with pi1*, pi2*
frozen, then evaluates the best validation checkpoint through the InProcessPair.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

from training.evaluate import EvalSpec, evaluate
from training.phase2 import Phase2Config, train_phase2
from ugvedge.config import Settings

WEIGHTS = ((0.99, 0.01), (0.9, 0.1), (0.8, 0.2), (0.7, 0.3), (0.6, 0.4), (0.5, 0.5))


def run_sweep(
    settings: Settings,
    runs_dir: Path,
    base: Phase2Config,
    *,
    eval_episodes: int,
    eval_preset: str | None,
    workers: int,
    resume: bool,
    weights: tuple[tuple[float, float], ...] = WEIGHTS,
) -> list[dict[str, Any]]:
    rows = []
    seeds = list(settings.seeds.range("evaluation"))[:eval_episodes]
    for w6, w7 in weights:
        rd = Path(runs_dir) / f"w6_{w6:g}_w7_{w7:g}"
        cfg = replace(base, w6=w6, w7=w7)
        done = rd / "summary.json"
        if resume and done.exists():
            summary = json.loads(done.read_text())
        else:
            summary = train_phase2(settings, rd, cfg, resume=resume)
        ev_path = rd / "eval.json"
        if resume and ev_path.exists():
            ev = json.loads(ev_path.read_text())
        else:
            spec = EvalSpec(
                settings_json=settings.model_dump_json(),
                strategy="drl",
                controller="policies",
                lidar_preset=eval_preset,
                models_dir=str(settings.paths.models_dir),
                policy_paths={"pi1": cfg.pi1_path, "pi2": cfg.pi2_path, "pi3": summary["best"]},
                untrained=cfg.untrained,
            )
            ev = evaluate(spec, seeds, workers=workers)
            ev.update(
                w6=w6,
                w7=w7,
                train_steps=summary["timesteps"],
                train_wall_s=round(float(summary["wall_s"]), 1),
            )
            ev_path.write_text(json.dumps(ev, indent=2))
        rows.append({k: v for k, v in ev.items() if k != "per_episode"})
    return rows


def table_markdown(rows: list[dict[str, Any]]) -> str:
    cols = " | ".join(f"{r['w6']:g}" for r in rows)
    lines = [
        f"| w6 | {cols} |",
        "|---|" + "---|" * len(rows),
        "| w7 | " + " | ".join(f"{r['w7']:g}" for r in rows) + " |",
        "| success rate (%) | " + " | ".join(f"{100 * r['success_rate']:.0f}" for r in rows) + " |",
        "| 95% CI (%) | "
        + " | ".join(f"{100 * r['ci95'][0]:.0f}-{100 * r['ci95'][1]:.0f}" for r in rows)
        + " |",
        "| average k^f | " + " | ".join(f"{r['mean_k_front']:.1f}" for r in rows) + " |",
        "| average k^r | " + " | ".join(f"{r['mean_k_rear']:.1f}" for r in rows) + " |",
        "| mean T_up (ms) | " + " | ".join(f"{r['mean_t_up_ms']:.1f}" for r in rows) + " |",
        "| pi3 train steps | " + " | ".join(str(r["train_steps"]) for r in rows) + " |",
    ]
    return "\n".join(lines) + "\n"


def table_plot(rows: list[dict[str, Any]], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [r["w6"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.plot(x, [100 * r["success_rate"] for r in rows], "o-", color="C0", label="success %")
    ax.set_xlabel("w6 (w7 = 1 - w6)")
    ax.set_ylabel("success rate (%)", color="C0")
    ax2 = ax.twinx()
    ax2.plot(x, [r["mean_k_front"] for r in rows], "s--", color="C3", label="k^f")
    ax2.plot(x, [r["mean_k_rear"] for r in rows], "^--", color="C4", label="k^r")
    ax2.set_ylabel("mean k")
    ax2.legend(fontsize=8, loc="center left")
    ax.set_title("Table I: weight sweep (evaluation seeds)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
