"""The paper's figures from the training CSVs and eval JSONs (``ugvedge plots``), and the README
results table.

Fig. 4a-c: average reward per step of each training episode (pi1: r1, pi2: r2, pi3: r3), mean
over runs with a +-1 std band; with a single run the band is the rolling std over ``window``
episodes (said in the axis title). Phase-1 runs of ``training.phase1_ppo`` (their CSV has a
``stage`` column) are PPO learning curves, one curve per initialisation (``init``: the DAgger
warm start, from scratch), with the end of the critic warm-up and of the BC term marked; a
DAgger run's CSV (training/phase1.py) is still plotted as its episodes. Fig. 5: task success per
training episode (rolling mean).
Fig. 6: mean k^f, k^r per training episode of phase 2. Success vs mean k: every eval JSON given,
success rate with its Wilson 95% interval against the mean k per UGV.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from training.figures import save_figure

README_START = "<!-- results:start -->"
README_END = "<!-- results:end -->"


def read_csv(path: Path) -> list[dict[str, str]]:
    with Path(path).open() as f:
        return list(csv.DictReader(f))


def _series(runs: list[list[dict]], key: str) -> list[np.ndarray]:
    return [np.asarray([float(r[key]) for r in rows], dtype=np.float64) for rows in runs if rows]


def _band(series: list[np.ndarray], window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    if len(series) > 1:
        n = min(len(s) for s in series)
        m = np.stack([s[:n] for s in series])
        return np.arange(n), m.mean(0), m.std(0), f"mean +- std over {len(series)} runs"
    s = series[0]
    mean = np.asarray([s[max(0, i - window + 1) : i + 1].mean() for i in range(len(s))])
    std = np.asarray([s[max(0, i - window + 1) : i + 1].std() for i in range(len(s))])
    return np.arange(len(s)), mean, std, f"1 run: rolling mean +- std over {window} episodes"


def _plot_band(ax: Any, series: list[np.ndarray], window: int, label: str, color: str) -> str:
    x, mean, std, how = _band(series, window)
    ax.plot(x, mean, color=color, label=label)
    ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.25)
    return how


GROUP_KEY = "_group"  # set on a phase-1 PPO run's first row by ``make_figures``


def phase1_ppo_config(run_dir: Path) -> dict[str, Any]:
    """The training config of a phase-1 PPO run: its summary.json, else (a run still going) its
    latest checkpoint's state; {} when neither is there."""
    run_dir = Path(run_dir)
    summary = run_dir / "summary.json"
    if summary.exists():
        return dict(json.loads(summary.read_text()).get("config", {}))
    latest = run_dir / "checkpoints" / "latest.json"
    if latest.exists():
        state = run_dir / "checkpoints" / json.loads(latest.read_text())["dir"] / "state.json"
        if state.exists():
            return dict(json.loads(state.read_text()).get("config", {}))
    return {}


def phase1_ppo_group(init: str, config: dict[str, Any]) -> str:
    """A curve's name: runs with the same initialisation and learning hyperparameters share one
    (and one band); runs of other learning rates or rollout lengths get their own."""
    if not config:
        return init
    return (
        f"{init}, lr {float(config.get('learning_rate', 0)):g}, "
        f"{int(config.get('episodes_per_update', 1))} ep/update"
    )


def _by_init(runs: list[list[dict]]) -> dict[str, list[list[dict]]]:
    """Phase-1 PPO runs grouped by their initialisation and hyperparameters (the group name
    ``make_figures`` sets, else the CSV's ``init`` column)."""
    out: dict[str, list[list[dict]]] = {}
    for rows in runs:
        out.setdefault(rows[0].get(GROUP_KEY) or rows[0].get("init", "?"), []).append(rows)
    return out


def _plot_ppo_curves(ax: Any, runs: list[list[dict]], key: str, window: int) -> list[str]:
    """One band per initialisation (over its runs, or rolling for one run); dotted lines where
    the critic warm-up ends and where the BC weight reaches 0 (first run of each group)."""
    hows = []
    for i, (init, rs) in enumerate(sorted(_by_init(runs).items())):
        color = ("C0", "C3", "C2", "C4")[i % 4]
        seeds = ",".join(sorted({r[0]["seed"] for r in rs}, key=int))
        how = _plot_band(ax, _series(rs, key), window, f"{init} (seeds {seeds})", color)
        hows.append(f"{init}: {how}")
        first = rs[0]
        ppo = [int(r["episode"]) for r in first if r["stage"] == "ppo"]
        if ppo and ppo[0] > 0:
            ax.axvline(ppo[0], color=color, ls=":", lw=1, label=f"{init}: critic warm-up ends")
        bc = [int(r["episode"]) for r in first if r["stage"] == "ppo" and float(r["bc_weight"]) > 0]
        if bc:
            ax.axvline(bc[-1] + 1, color=color, ls="--", lw=1, label=f"{init}: BC weight reaches 0")
    return hows


def make_figures(
    phase1_runs: list[Path],
    phase2_runs: list[Path],
    eval_jsons: list[Path],
    out_dir: Path,
    *,
    window: int = 5,
) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: dict[str, str] = {}
    p1 = []
    for d in phase1_runs:
        if not (Path(d) / "episodes.csv").exists():
            continue
        rows = read_csv(Path(d) / "episodes.csv")
        if rows and "stage" in rows[0]:
            rows[0][GROUP_KEY] = phase1_ppo_group(rows[0]["init"], phase1_ppo_config(Path(d)))
        p1.append(rows)
    p2 = [
        read_csv(Path(d) / "episodes.csv")
        for d in phase2_runs
        if (Path(d) / "episodes.csv").exists()
    ]

    def save(fig: Any, name: str) -> None:
        written[name] = str(save_figure(fig, out_dir / name, dpi=110))

    ppo1 = [rows for rows in p1 if rows and "stage" in rows[0]]
    if ppo1:
        for name, key, title in (
            ("fig4a_reward_pi1.png", "reward1_per_step", "Fig. 4a: pi1 (front), r1 per step"),
            ("fig4b_reward_pi2.png", "reward2_per_step", "Fig. 4b: pi2 (rear), r2 per step"),
        ):
            fig, ax = plt.subplots(figsize=(6, 3.6))
            hows = _plot_ppo_curves(ax, ppo1, key, window)
            ax.set_xlabel("training episode")
            ax.set_ylabel("average reward per step")
            ax.legend(fontsize=7)
            ax.set_title(f"{title}, PPO learning curves\n" + "\n".join(hows), fontsize=8)
            save(fig, name)
    dagger1 = [rows for rows in p1 if rows and "stage" not in rows[0]]
    old1 = [] if ppo1 else dagger1  # DAgger episodes only when no PPO run is given
    for name, key, runs, title, color in (
        ("fig4a_reward_pi1.png", "reward1_per_step", old1, "pi1 (front): r1 per step", "C0"),
        ("fig4b_reward_pi2.png", "reward2_per_step", old1, "pi2 (rear): r2 per step", "C1"),
        ("fig4c_reward_pi3.png", "reward3_per_step", p2, "pi3 (k): r3 per step", "C2"),
    ):
        series = _series(runs, key)
        if not series:
            continue
        fig, ax = plt.subplots(figsize=(6, 3.6))
        how = _plot_band(ax, series, window, key, color)
        ax.set_xlabel("training episode")
        ax.set_ylabel("average reward per step")
        ax.set_title(f"{title}\n({how})", fontsize=9)
        save(fig, name)

    if p1 or p2:
        fig, ax = plt.subplots(figsize=(6, 3.6))
        groups5 = [
            (rs, f"phase 1 (PPO, {init})", f"C{i}")
            for i, (init, rs) in enumerate(_by_init(ppo1).items())
        ]
        for runs, label, color in (
            *groups5,
            (dagger1, "phase 1 (DAgger episodes)", "C4"),
            (p2, "phase 2 (PPO pi3 episodes)", "C2"),
        ):
            series = _series(runs, "success")
            if series:
                _plot_band(ax, series, max(window, 10), label, color)
        ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel("training episode")
        ax.set_ylabel("task success (rolling mean)")
        ax.legend(fontsize=8)
        ax.set_title("Fig. 5: task success per training episode", fontsize=9)
        save(fig, "fig5_success.png")

    if p2:
        fig, ax = plt.subplots(figsize=(6, 3.6))
        _plot_band(ax, _series(p2, "mean_k_front"), window, "k^f", "C3")
        how = _plot_band(ax, _series(p2, "mean_k_rear"), window, "k^r", "C4")
        ax.set_xlabel("training episode")
        ax.set_ylabel("mean k per slot")
        ax.legend(fontsize=8)
        ax.set_title(f"Fig. 6: k^f, k^r per phase-2 training episode\n({how})", fontsize=9)
        save(fig, "fig6_k.png")

    rows = [json.loads(Path(p).read_text()) for p in eval_jsons]
    rows = [r for r in rows if "strategy" in r]  # pipeline evals (not the bare expert runs)
    if rows:
        fig, ax = plt.subplots(figsize=(7, 4.2))
        groups: dict[str, list[dict[str, Any]]] = {}
        for r in rows:
            st = r["strategy"]
            kind = "fixed:K" if st.startswith("fixed:") or st == "full" else st
            lbl = f"{r.get('controller', '')} {kind}"
            if kind != "fixed:K":
                lbl += f" (k_initial {_k_initial(r)})"
            if not r.get("encoders"):
                lbl += f" [{r.get('lidar_preset')}]"
            groups.setdefault(lbl, []).append(r)
        markers = "osD^v<>px*h"
        for i, (lbl, rs) in enumerate(sorted(groups.items())):
            rs = sorted(rs, key=lambda r: r["mean_k_front"] + r["mean_k_rear"])
            k = np.asarray([(r["mean_k_front"] + r["mean_k_rear"]) / 2 for r in rs])
            sr = np.asarray([r["success_rate"] for r in rs])
            lo = sr - np.asarray([r["ci95"][0] for r in rs])
            hi = np.asarray([r["ci95"][1] for r in rs]) - sr
            ax.errorbar(
                k,
                sr,
                yerr=[lo, hi],
                fmt=markers[i % len(markers)] + "-",
                capsize=3,
                label=lbl,
                alpha=0.85,
            )
        ax.set_xlabel("mean k per UGV")
        ax.set_ylabel("success rate (Wilson 95% CI)")
        ax.set_ylim(-0.05, 1.05)
        ax.legend(fontsize=7, loc="lower left")
        ax.set_title("success vs mean k (evaluation seeds)", fontsize=9)
        save(fig, "success_vs_k.png")
    return written


def _k_initial(r: dict[str, Any]) -> str:
    st = r["strategy"]
    if st == "full":
        return "127"
    if st.startswith("fixed:"):
        return st.split(":", 1)[1]
    return str(r.get("k_initial", "?"))


def update_readme(readme: Path, table: str, note: str = "") -> None:
    """Replace the text between the results markers (appending a section if absent)."""
    from training.doc_blocks import put_block

    put_block(
        readme,
        README_START,
        README_END,
        f"{note}{table}",
        heading="## Results (generated by `ugvedge frontier --from-json ... --readme`)",
    )
