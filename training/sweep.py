"""The paper's Table I: pi3 trained per (w6, w7), each evaluated on evaluation seeds.

Each setting trains its own pi3 (training/phase2.py, resumable, its own run dir) with pi1*, pi2*
frozen, from the same start: the phase-2 settings of the main run (``settings.phase2``: its
steps, seed and hyperparameters) with only w6 and w7 changed. Each then evaluates the best
validation checkpoint through the InProcessPair on the first N evaluation seeds, the same seeds
for every setting (paired), and reports the frontier's figures (``training.frontier.
summarize_strategy``: success with its Wilson interval, slot-weighted k, mean max T_up, r3 per
step with a bootstrap interval) plus bootstrap intervals of the per-episode mean k. A finished
setting (``summary.json`` and ``eval.json`` in its run dir) is never run again, so the sweep
resumes setting by setting.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from training.evaluate import EvalSpec, evaluate
from training.figures import save_figure
from training.phase2 import Phase2Config, train_phase2
from ugvedge.artifacts import sha256_file
from ugvedge.config import Settings
from ugvedge.stats import bootstrap_mean_ci, paired_bootstrap_slope

WEIGHTS = ((0.99, 0.01), (0.9, 0.1), (0.8, 0.2), (0.7, 0.3), (0.6, 0.4), (0.5, 0.5))
# per-episode figures whose trend against w7 the table reports: the paper's claim is that more
# latency weight gives lower k and lower success
TREND_METRICS: tuple[tuple[str, str], ...] = (
    ("success", "success (share of episodes)"),
    ("mean_k_front", "mean k^f"),
    ("mean_k_rear", "mean k^r"),
    ("mean_t_up_ms", "episode mean of max T_up (ms)"),
)  # not r3: its weights are what the settings change, so its levels do not compare


def setting_dir(runs_dir: Path, w6: float, w7: float) -> Path:
    return Path(runs_dir) / f"w6_{w6:g}_w7_{w7:g}"


def setting_row(
    w6: float, w7: float, summary: dict[str, Any], per_episode: list[dict[str, Any]]
) -> dict[str, Any]:
    """One Table I column from a setting's training summary and its evaluation episodes."""
    from training.frontier import summarize_strategy

    recs = [{"strategy": "drl", **e} for e in per_episode]
    row = summarize_strategy("drl", recs, n_boot=10_000, boot_seed=0)
    for role in ("front", "rear"):
        row[f"k_{role}_ci95"] = list(
            bootstrap_mean_ci([float(e[f"mean_k_{role}"]) for e in per_episode], seed=0)
        )
    return {
        "w6": w6,
        "w7": w7,
        **row,
        "train_steps": int(summary["timesteps"]),
        "train_wall_s": round(float(summary["wall_s"]), 1),
        "pi3": str(summary["best"]),
        "pi3_sha256": sha256_file(summary["best"]),
    }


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
        rd = setting_dir(runs_dir, w6, w7)
        cfg = replace(base, w6=w6, w7=w7)
        done = rd / "summary.json"
        if resume and done.exists():
            summary = json.loads(done.read_text())
        else:
            summary = train_phase2(settings, rd, cfg, resume=resume)
        ev_path = rd / "eval.json"
        ev = json.loads(ev_path.read_text()) if resume and ev_path.exists() else None
        if ev is None or len(ev.get("per_episode", [])) != len(seeds):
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
            ev_path.write_text(json.dumps(ev, indent=2))
        rows.append(setting_row(w6, w7, summary, ev["per_episode"]))
    return rows


def trend_vs_w7(
    runs_dir: Path,
    weights: tuple[tuple[float, float], ...] = WEIGHTS,
    *,
    n_boot: int = 10_000,
) -> dict[str, Any]:
    """Slope of each ``TREND_METRICS`` figure against w7 across the finished settings, from
    their eval.json, on the seeds every setting ran (paired bootstrap over seeds,
    ``ugvedge.stats.paired_bootstrap_slope``); {} with fewer than two distinct w7."""
    evals = []
    for w6, w7 in weights:
        ev = json.loads((setting_dir(runs_dir, w6, w7) / "eval.json").read_text())
        evals.append((w7, {int(e["seed"]): e for e in ev["per_episode"]}))
    if len({w7 for w7, _ in evals}) < 2:
        return {}
    seeds = sorted(set.intersection(*(set(by_seed) for _, by_seed in evals)))
    x = [w7 for w7, _ in evals]
    out: dict[str, Any] = {"seeds": len(seeds), "per": "unit of w7", "metrics": {}}
    for key, label in TREND_METRICS:
        if not all(key in by_seed[s] for _, by_seed in evals for s in seeds):
            continue
        y = [[float(by_seed[s][key]) for _, by_seed in evals] for s in seeds]
        out["metrics"][key] = {"label": label, **paired_bootstrap_slope(x, y, n_boot=n_boot)}
    return out


def trend_markdown(trend: dict[str, Any]) -> str:
    """The trend rows under the table: slope per unit w7, its interval and p."""
    if not trend:
        return ""
    lines = [
        f"Trend against w7 (least-squares slope per unit w7 over the settings, 95% paired "
        f"bootstrap CI over the {trend['seeds']} seeds every setting ran):",
        "",
        "| figure | slope | 95% CI | p |",
        "|---|---|---|---|",
    ]
    for m in trend["metrics"].values():
        lo, hi = m["ci95"]
        lines.append(
            f"| {m['label']} | {m['slope']:+.4g} | {lo:+.4g} to {hi:+.4g} | {m['p_value']:.3g} |"
        )
    return "\n".join(lines) + "\n"


def _pct(r: dict[str, Any]) -> str:
    return f"{100 * r['success_rate']:.0f} ({100 * r['ci95'][0]:.0f}-{100 * r['ci95'][1]:.0f})"


def _k(r: dict[str, Any], role: str) -> str:
    lo, hi = r[f"k_{role}_ci95"]
    return f"{r[f'mean_k_{role}']:.1f} ({lo:.1f}-{hi:.1f})"


def table_markdown(rows: list[dict[str, Any]]) -> str:
    """The paper's layout (one column per setting), each figure with its 95% interval."""
    cols = " | ".join(f"{r['w6']:g}" for r in rows)
    lines = [
        f"| w6 | {cols} |",
        "|---|" + "---|" * len(rows),
        "| w7 | " + " | ".join(f"{r['w7']:g}" for r in rows) + " |",
        "| success % (95% CI) | " + " | ".join(_pct(r) for r in rows) + " |",
        "| average k^f (95% CI) | " + " | ".join(_k(r, "front") for r in rows) + " |",
        "| average k^r (95% CI) | " + " | ".join(_k(r, "rear") for r in rows) + " |",
        "| mean max T_up (ms) | " + " | ".join(f"{r['mean_max_t_up_ms']:.2f}" for r in rows) + " |",
        "| r3 per step (95% CI) | "
        + " | ".join(
            f"{r['r3_per_step']:.4f} ({r['r3_ci95'][0]:.4f} to {r['r3_ci95'][1]:.4f})" for r in rows
        )
        + " |",
        "| episodes | " + " | ".join(str(r["episodes"]) for r in rows) + " |",
        "| pi3 train steps | " + " | ".join(str(r["train_steps"]) for r in rows) + " |",
    ]
    return "\n".join(lines) + "\n"


def table_plot(rows: list[dict[str, Any]], path: Path) -> Path:
    """Success (Wilson 95%) and mean k per UGV (bootstrap 95%) against w7, one panel each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.asarray([r["w7"] for r in rows])
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    sr = np.asarray([100 * r["success_rate"] for r in rows])
    ax.errorbar(
        x,
        sr,
        yerr=[sr - [100 * r["ci95"][0] for r in rows], [100 * r["ci95"][1] for r in rows] - sr],
        fmt="o-",
        color="C0",
        capsize=3,
    )
    ax.set_xlabel("w7 (latency weight; w6 = 1 - w7)")
    ax.set_ylabel("success rate (%), Wilson 95% CI")
    ax.grid(alpha=0.3)
    for role, fmt, c in (("front", "s--", "C3"), ("rear", "^--", "C4")):
        y = np.asarray([r[f"mean_k_{role}"] for r in rows])
        lo = np.asarray([r[f"k_{role}_ci95"][0] for r in rows])
        hi = np.asarray([r[f"k_{role}_ci95"][1] for r in rows])
        ax2.errorbar(x, y, yerr=[y - lo, hi - y], fmt=fmt, color=c, capsize=3, label=f"k^{role[0]}")
    ax2.set_xlabel("w7")
    ax2.set_ylabel("mean k per UGV, bootstrap 95% CI")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    n = rows[0]["episodes"] if rows else 0
    fig.suptitle(f"Table I: one pi3 per (w6, w7), {n} paired evaluation episodes each", fontsize=9)
    return save_figure(fig, path, dpi=110)
