"""The success-vs-latency frontier: every k strategy on one set of seeds (``ugvedge frontier``).

Why: whether pi3 buys anything is only visible against the best fixed k at the same latency. So
every strategy runs the same episodes (the first N seeds of one split, paired), the fixed-k
points trace the frontier (success against the mean per-slot max(T_up^f, T_up^r), and against
bits per slot), and drl is tested against the fixed k nearest it in latency: exact McNemar on
success, a paired bootstrap on the per-episode mean of the paper's r3 (success saturates near
100%, r3 does not).

Work: one task = (strategy, seed). Tasks run in seed blocks: every strategy's episodes of block
b before any of block b + 1, so a run stopped early still compares all strategies on the seeds
it reached. Workers are ``training.evaluate``'s (its ``EvalSpec`` and worker initializer: one
pair, encoders, codecs and policies per process); a worker parses each strategy once. Every
finished episode is appended at once to ``<out_dir>/<strategy>.jsonl`` (its
``EpisodeStats.summary()`` plus the strategy), which makes a run resumable: a restart skips the
(strategy, seed) pairs already recorded. ``<out_dir>/run.json`` holds what the records depend on
(the settings that change an episode and the artifacts' hashes); resuming under other settings
is refused rather than mixing two experiments in one file.

Figures (``assemble_frontier``), per strategy over its seeds: success rate with the Wilson 95%
interval (``ugvedge.stats``), slot-weighted mean k per UGV, bits per slot and mean max T_up (the
pair loop's own ``summarize_episodes``: its ``mean_t_up_ms`` is already the mean of the per-slot
max over both UGVs), and ``r3_per_step``: the mean over episodes of each episode's mean per-slot
r3 (no terminal bonus), with a percentile bootstrap 95% interval. A fixed k is dominated when
another fixed k has at least its success at no more latency (one of them strictly better); an
adaptive strategy is above the frontier when no fixed k reaches its success rate at or below its
mean max T_up.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from training.figures import save_figure
from ugvedge.config import ROLES, Settings
from ugvedge.stats import bootstrap_mean_ci, mcnemar_exact_p, paired_bootstrap_p
from ugvedge.workers import map_in_workers, worker_state

FIXED_KS: tuple[int, ...] = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64, 127)
ADAPTIVE: tuple[str, ...] = ("full", "random", "greedy", "drl")
# budget:MS defaults. Under the default channel, with the lean frame and a gain that stays put,
# 5 ms gives a mean per-slot max T_up of about 3.6 ms (near drl's and fixed:8-16's), 20 ms about
# 7.7 ms: two points of the rule's own curve instead of one
DEFAULT_BUDGET_MS: tuple[float, ...] = (5.0, 20.0)
MIN_RELIABLE_PAIRS = 20  # below this many paired seeds the bootstrap p value is anti-conservative
DEFAULT_BLOCK = 10  # seeds per block: every strategy finishes a block before the next starts
RUN_FILE = "run.json"
DOC_MARK = "<!-- frontier:{key}:{end} -->"
Task = tuple[str, int]  # (strategy spec, layout seed)
log = logging.getLogger(__name__)


class FrontierError(RuntimeError):
    """A frontier run that cannot go on as asked (bad plan, records of other settings)."""


# -- the plan ------------------------------------------------------------------------------------
def default_strategies(budget_ms: Sequence[float] = DEFAULT_BUDGET_MS) -> list[str]:
    """fixed:K for the issue's K list, the adaptive baselines, then one budget:MS per budget."""
    return (
        [f"fixed:{k}" for k in FIXED_KS] + list(ADAPTIVE) + [f"budget:{ms:g}" for ms in budget_ms]
    )


def canonical_strategies(
    specs: Iterable[str], settings: Settings, budget_ms: Sequence[float] = DEFAULT_BUDGET_MS
) -> list[str]:
    """Each spec as ``parse_strategy`` spells it (StrategyError on a bad one), duplicates
    refused; a bare ``budget`` stands for budget:MS of every ``budget_ms``."""
    out: list[str] = []
    for raw in specs:
        spec = raw.strip()
        if not spec:
            continue
        expanded = [f"budget:{ms:g}" for ms in budget_ms] if spec.lower() == "budget" else [spec]
        for one in expanded:
            name = make_strategy(one, settings).spec
            if name in out:
                raise FrontierError(f"strategy {name!r} is listed twice")
            out.append(name)
    if not out:
        raise FrontierError("no strategy to run")
    return out


def make_strategy(spec: str, settings: Settings) -> Any:
    """The k strategy of ``spec`` under ``settings`` (channel and dtype for budget:MS)."""
    from edge_service.strategies import strategy_from_settings

    return strategy_from_settings(spec, settings)


def fixed_k_of(name: str) -> int | None:
    """K of a ``fixed:K`` spec, None for any other (``full`` is an adaptive marker here)."""
    m = re.fullmatch(r"fixed:(\d+)", name)
    return int(m.group(1)) if m else None


def plan_tasks(
    strategies: Sequence[str], seeds: Sequence[int], episodes: dict[str, int], block: int
) -> list[Task]:
    """All (strategy, seed) tasks, strategy s on the first ``episodes[s]`` seeds, ordered by
    seed block first, then strategy, then seed."""
    if block < 1:
        raise FrontierError(f"block size must be >= 1, got {block}")
    for s in strategies:
        if not 1 <= episodes[s] <= len(seeds):
            raise FrontierError(f"{s}: episodes must be in 1..{len(seeds)}, got {episodes[s]}")
    tasks: list[Task] = []
    for b in range(0, len(seeds), block):
        for s in strategies:
            tasks += [(s, int(seeds[i])) for i in range(b, min(b + block, episodes[s]))]
    return tasks


# -- per-episode records -------------------------------------------------------------------------
class RecordStore:
    """One JSONL file of per-episode records per strategy under ``out_dir`` (append-only)."""

    def __init__(self, out_dir: str | Path) -> None:
        self.out_dir = Path(out_dir)

    def path_for(self, strategy: str) -> Path:
        return self.out_dir / (re.sub(r"[^A-Za-z0-9._-]", "_", strategy) + ".jsonl")

    def load(self) -> dict[str, dict[int, dict[str, Any]]]:
        """strategy -> seed -> record. A line that does not parse (a run killed mid-write) is
        skipped; its episode simply runs again."""
        out: dict[str, dict[int, dict[str, Any]]] = {}
        if not self.out_dir.is_dir():
            return out
        for path in sorted(self.out_dir.glob("*.jsonl")):
            for line in path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                    name, seed = str(rec["strategy"]), int(rec["seed"])
                except (ValueError, KeyError, TypeError):
                    continue
                out.setdefault(name, {})[seed] = rec
        return out

    def append(self, record: dict[str, Any]) -> None:
        path = self.path_for(record["strategy"])
        path.parent.mkdir(parents=True, exist_ok=True)
        prefix = ""
        if path.exists() and path.stat().st_size:
            with path.open("rb") as f:  # a killed run may have left a line without its newline
                f.seek(-1, 2)
                prefix = "" if f.read(1) == b"\n" else "\n"
        with path.open("a") as f:
            f.write(prefix + json.dumps(record, allow_nan=True) + "\n")
            f.flush()

    def clear(self, strategies: Iterable[str]) -> None:
        for s in strategies:
            self.path_for(s).unlink(missing_ok=True)

    def check_run(
        self,
        run: dict[str, Any],
        *,
        resume: bool,
        pi3_artifact: str = "pi3",
        reads_pi3: Callable[[str], bool] = lambda name: name == "drl",
    ) -> list[str]:
        """Write ``run.json``; when resuming over records of another run, refuse (FrontierError
        naming what differs). One difference is not refused: another pi3 (a retrained one).
        The strategies that read pi3 (``reads_pi3``) have their records set aside as
        ``<file>.pi3-<old sha256[:8]>`` and run again; the others did not use pi3, so their
        records stay. A run that loads no pi3 keeps the recorded pi3's hash. Returns the
        strategies set aside."""
        path = self.out_dir / RUN_FILE
        set_aside: list[str] = []
        done = self.load() if resume and path.exists() else {}
        if done:
            old = json.loads(path.read_text())
            diff = sorted(k for k in set(old) | set(run) if old.get(k) != run.get(k))
            if diff == ["artifacts_sha256"]:
                oa, na = dict(old[diff[0]]), dict(run[diff[0]])
                old_pi3, new_pi3 = oa.pop(pi3_artifact, None), na.pop(pi3_artifact, None)
                if oa == na:
                    diff = []
                    if old_pi3 is not None and new_pi3 is None:
                        run = {**run, "artifacts_sha256": {**na, pi3_artifact: old_pi3}}
                    elif old_pi3 is not None and new_pi3 != old_pi3:
                        for name in sorted(done):
                            if reads_pi3(name):
                                f = self.path_for(name)
                                f.rename(f.with_name(f"{f.name}.pi3-{old_pi3[:8]}"))
                                set_aside.append(name)
            if diff:
                raise FrontierError(
                    f"{self.out_dir} holds records of a run with other {', '.join(diff)}; use "
                    "another --out-dir, or --no-resume to start over there"
                )
        self.out_dir.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(run, indent=2, sort_keys=True) + "\n")
        return set_aside


def pending_tasks(tasks: Sequence[Task], done: dict[str, dict[int, Any]]) -> list[Task]:
    """The tasks whose (strategy, seed) has no record yet, in plan order."""
    return [(s, seed) for s, seed in tasks if seed not in done.get(s, {})]


def run_fingerprint(settings: Settings, artifacts: dict[str, Any]) -> dict[str, Any]:
    """What a recorded episode depends on: the settings sections that change an episode (with
    the LiDAR preset applied), the k strategies' own settings and the artifacts' hashes."""
    d = settings.model_dump(mode="json")
    e = d["edge"]
    if d["sim"].get("lidar_backend") == "pybullet":
        # the reference caster hashes as runs recorded before the backend setting existed
        del d["sim"]["lidar_backend"]
    relevant = {
        **{k: d[k] for k in ("sim", "channel", "codec", "reward", "encoder")},
        "edge": {
            k: e[k]
            for k in ("strategy_seed", "greedy_threshold_db", "policy_artifacts", "codec_artifact")
        },
    }
    blob = json.dumps(relevant, sort_keys=True).encode()
    return {
        "channel_mode": settings.channel.mode,
        "lidar_preset": settings.sim.lidar_preset,
        "settings_sha256": hashlib.sha256(blob).hexdigest(),
        "artifacts_sha256": {k: v["sha256"] for k, v in sorted(artifacts.items())},
    }


def artifact_versions(settings: Settings, *, need_pi3: bool) -> dict[str, dict[str, Any]]:
    """Hash-verified versions of the artifacts a run loads (ArtifactError if one is missing or
    modified): sha256 and the manifest's identifying meta."""
    from ugv_client.artifacts_loader import codec_artifact_name, encoder_artifact_name
    from ugvedge.artifacts import ArtifactStore

    store = ArtifactStore(settings.paths.models_dir)
    names = [encoder_artifact_name(r) for r in ROLES] + [
        codec_artifact_name(settings, r) for r in ROLES
    ]
    pis = settings.edge.policy_artifacts
    names += [pis["pi1"], pis["pi2"]] + ([pis["pi3"]] if need_pi3 else [])
    out: dict[str, dict[str, Any]] = {}
    for name in names:
        store.path(name)  # verifies the file against its sha256
        entry = store.entry(name)
        meta = entry.get("meta", {})
        keep = ("version", "method", "trained", "steps", "seed", "lidar_preset")
        out[name] = {"sha256": entry["sha256"], **{k: meta[k] for k in keep if k in meta}}
    return out


# -- running -------------------------------------------------------------------------------------


def _init_worker(spec: Any) -> dict[str, Any]:
    """The eval workers' own set-up (pair, codecs, encoders, policies) plus the strategies this
    worker has parsed."""
    from training.evaluate import init_eval_worker

    return {**init_eval_worker(spec), "strategies": {}}


def _run_task(task: Task) -> dict[str, Any]:
    name, seed = task
    w = worker_state()
    strategies = w["strategies"]
    if name not in strategies:
        strategies[name] = make_strategy(name, w["pair"].settings)
    adaptive = fixed_k_of(name) is None
    st = w["pair"].run_episode(
        int(seed),
        controller=w["controller"],
        policies=w["policies"],
        strategy=strategies[name],
        record_k=adaptive,
    )
    rec = {"strategy": name, **st.summary()}
    if adaptive:  # what k_vs_gain needs: k against the gain seen, binned (a few hundred bytes)
        from training.k_vs_gain import episode_k_by_gain

        rec["k_by_gain"] = episode_k_by_gain(st.k_trace, st.gain_trace)
    return rec


def run_tasks(
    spec: Any,
    tasks: Sequence[Task],
    store: RecordStore,
    *,
    workers: int = 1,
    progress: bool = True,
    total: int | None = None,
) -> int:
    """Run ``tasks`` (an ``EvalSpec`` describes the pipeline), appending each record to
    ``store`` as it finishes; returns how many ran. A failing episode stops the run (the records
    so far stay)."""
    from tqdm import tqdm

    total = len(tasks) if total is None else total
    bar = tqdm(
        total=total, initial=total - len(tasks), desc="frontier", unit="ep", disable=not progress
    )
    ran = 0

    def done(rec: dict[str, Any]) -> None:
        nonlocal ran
        store.append(rec)
        ran += 1
        bar.update(1)
        bar.set_postfix_str(f"{rec['strategy']} seed {rec['seed']}: {rec['reason']}")

    try:
        if not tasks:
            return 0
        from training.evaluate import close_eval_worker

        # unordered: records are appended as episodes finish; the bounded window keeps the
        # plan's block order
        for rec in map_in_workers(
            _init_worker,
            (spec,),
            _run_task,
            list(tasks),
            workers=workers,
            close=close_eval_worker,
            ordered=False,
        ):
            done(rec)
        return ran
    finally:
        bar.close()


# -- aggregation ---------------------------------------------------------------------------------
def _episode_stats(rec: dict[str, Any]) -> Any:
    from training.pair_loop import EpisodeStats

    names = {f.name for f in fields(EpisodeStats)}
    try:
        return EpisodeStats(**{k: v for k, v in rec.items() if k in names})
    except TypeError as exc:
        raise FrontierError(
            f"record of {rec.get('strategy')} seed {rec.get('seed')} lacks a field ({exc}); it "
            "was written by another version: rerun with --no-resume"
        ) from None


def summarize_strategy(
    name: str, records: Sequence[dict[str, Any]], *, n_boot: int, boot_seed: int
) -> dict[str, Any]:
    """One strategy's frontier figures (module docstring) from its per-episode records."""
    from training.pair_loop import summarize_episodes

    recs = sorted(records, key=lambda r: int(r["seed"]))
    s = summarize_episodes([_episode_stats(r) for r in recs])
    r3 = [float(r["r3_per_step"]) for r in recs]
    lo, hi = bootstrap_mean_ci(r3, n_boot=n_boot, seed=boot_seed)
    k = fixed_k_of(name)
    extra: dict[str, Any] = {}
    binned = [r["k_by_gain"] for r in recs if "k_by_gain" in r]
    if binned:
        from training.k_vs_gain import aggregate_k_by_gain

        extra["k_by_gain"] = aggregate_k_by_gain(binned, seed=boot_seed)
    return {
        "name": name,
        "kind": "fixed" if k is not None else "adaptive",
        "k": k,
        "episodes": s["episodes"],
        "successes": s["successes"],
        "success_rate": s["success_rate"],
        "ci95": s["ci95"],
        "mean_k_front": s["mean_k_front"],
        "mean_k_rear": s["mean_k_rear"],
        "bits_per_slot": s["bits_per_slot"],
        "paper_bits_per_slot": s["paper_bits_per_slot"],
        "mean_max_t_up_ms": s["mean_t_up_ms"],  # slot-weighted mean of per-slot max T_up
        "r3_per_step": float(np.mean(r3)),
        "r3_ci95": [lo, hi],
        "reasons": s["reasons"],
        "mean_slots": s["mean_slots"],
        "seeds": [int(recs[0]["seed"]), int(recs[-1]["seed"])],
        **extra,
    }


def nearest_fixed(rows: Sequence[dict[str, Any]], t_up_ms: float, n: int = 1) -> list[str]:
    """The ``n`` fixed:K rows nearest ``t_up_ms`` in mean max T_up (ties: the smaller K)."""
    fixed = [r for r in rows if r["kind"] == "fixed"]
    fixed.sort(key=lambda r: (abs(r["mean_max_t_up_ms"] - t_up_ms), r["k"]))
    return [r["name"] for r in fixed[:n]]


def paired_test(
    a: dict[int, dict[str, Any]],
    b: dict[int, dict[str, Any]],
    *,
    n_boot: int,
    boot_seed: int,
) -> dict[str, Any]:
    """Strategy a vs b on the seeds both ran: exact McNemar on success, paired bootstrap on the
    per-episode r3_per_step (a minus b)."""
    common = sorted(set(a) & set(b))
    if not common:
        return {"seeds": 0, "p_value": None, "p_value_r3": None}
    sa = [bool(a[s]["success"]) for s in common]
    sb = [bool(b[s]["success"]) for s in common]
    only_a = sum(x and not y for x, y in zip(sa, sb, strict=True))
    only_b = sum(y and not x for x, y in zip(sa, sb, strict=True))
    diffs = [float(a[s]["r3_per_step"]) - float(b[s]["r3_per_step"]) for s in common]
    lo, hi = bootstrap_mean_ci(diffs, n_boot=n_boot, seed=boot_seed)
    out: dict[str, Any] = {}
    if len(common) < MIN_RELIABLE_PAIRS:
        out["note"] = (
            f"only {len(common)} paired seeds: the bootstrap p value is not reliable below "
            f"{MIN_RELIABLE_PAIRS} (it resamples too few differences)"
        )
    return {
        **out,
        "seeds": len(common),
        "success_rate": sum(sa) / len(common),
        "success_rate_other": sum(sb) / len(common),
        "only_this_succeeded": only_a,
        "only_other_succeeded": only_b,
        "p_value": mcnemar_exact_p(only_a, only_b),
        "r3_diff_mean": float(np.mean(diffs)),
        "r3_diff_ci95": [lo, hi],
        "p_value_r3": paired_bootstrap_p(diffs, n_boot=n_boot, seed=boot_seed),
    }


def frontier_points(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each fixed k (by K) with whether another fixed k dominates it on (success, latency)."""
    fixed = sorted((r for r in rows if r["kind"] == "fixed"), key=lambda r: r["k"])
    out = []
    for r in fixed:
        by = [
            o["name"]
            for o in fixed
            if o is not r
            and o["success_rate"] >= r["success_rate"]
            and o["mean_max_t_up_ms"] <= r["mean_max_t_up_ms"]
            and (
                o["success_rate"] > r["success_rate"]
                or o["mean_max_t_up_ms"] < r["mean_max_t_up_ms"]
            )
        ]
        out.append(
            {
                "name": r["name"],
                "k": r["k"],
                "success_rate": r["success_rate"],
                "mean_max_t_up_ms": r["mean_max_t_up_ms"],
                "bits_per_slot": r["bits_per_slot"],
                "dominated": bool(by),
                "dominated_by": by,
            }
        )
    return out


def above_frontier(row: dict[str, Any], rows: Sequence[dict[str, Any]]) -> bool | None:
    """True when no fixed k reaches ``row``'s success rate at or below its mean max T_up (None
    without any fixed k to compare with)."""
    fixed = [r for r in rows if r["kind"] == "fixed"]
    if not fixed:
        return None
    return not any(
        f["success_rate"] >= row["success_rate"]
        and f["mean_max_t_up_ms"] <= row["mean_max_t_up_ms"]
        for f in fixed
    )


def assemble_frontier(
    records: dict[str, dict[int, dict[str, Any]]],
    strategies: Sequence[str],
    *,
    planned: Mapping[str, Sequence[int]] | None = None,
    meta: dict[str, Any] | None = None,
    n_boot: int = 10_000,
    boot_seed: int = 0,
) -> dict[str, Any]:
    """The frontier JSON from per-episode records (strategy -> seed -> record).

    Only each strategy's ``planned`` seeds count (all its records when None), so a resumed run
    reports exactly what it was asked for. Strategies without records are left out."""
    chosen: dict[str, dict[int, dict[str, Any]]] = {}
    for s in strategies:
        recs = records.get(s, {})
        if planned is not None:
            keep = set(int(x) for x in planned.get(s, ()))
            recs = {seed: r for seed, r in recs.items() if seed in keep}
        if recs:
            chosen[s] = recs
    rows = [
        summarize_strategy(s, list(recs.values()), n_boot=n_boot, boot_seed=boot_seed)
        for s, recs in chosen.items()
    ]
    by_name = {r["name"]: r for r in rows}
    drl = by_name.get("drl")
    paired: dict[str, Any]
    if drl is None or not any(r["kind"] == "fixed" for r in rows):
        paired = {
            "drl_vs": None,
            "p_value": None,
            "p_value_r3": None,
            "why": "needs drl and at least one fixed:K",
        }
    else:
        nearest = nearest_fixed(rows, drl["mean_max_t_up_ms"], n=2)
        test = paired_test(chosen["drl"], chosen[nearest[0]], n_boot=n_boot, boot_seed=boot_seed)
        paired = {
            "drl_vs": nearest[0],
            "p_value": test["p_value"],
            "p_value_r3": test["p_value_r3"],
            **{k: v for k, v in test.items() if k not in ("p_value", "p_value_r3")},
            "nearest_fixed": nearest,
            "how": "drl minus drl_vs on the seeds both ran: exact McNemar on success, paired "
            f"bootstrap ({n_boot} resamples, seed {boot_seed}) on per-episode r3_per_step",
            "vs_all": {
                s: paired_test(chosen["drl"], recs, n_boot=n_boot, boot_seed=boot_seed)
                for s, recs in chosen.items()
                if s != "drl"
            },
        }
    adaptive = {r["name"]: above_frontier(r, rows) for r in rows if r["kind"] == "adaptive"}
    return {
        "strategies": rows,
        "paired": paired,
        "frontier": frontier_points(rows),
        "drl_above_frontier": adaptive.get("drl"),
        "above_frontier": adaptive,
        "settings": dict(meta or {}),
    }


# -- figures and tables --------------------------------------------------------------------------
_MARKERS: dict[str, tuple[str, str]] = {
    "drl": ("*", "C3"),
    "budget": ("D", "C2"),
    "greedy": ("^", "C4"),
    "random": ("v", "C5"),
    "full": ("s", "C1"),
}


def _is_floored_budget(name: str) -> bool:
    """budget:MS:KMIN, the latency-budget rule with a floor on k."""
    return re.fullmatch(r"budget:[^:]+:\d+", name) is not None


def _marker(name: str) -> tuple[str, str]:
    if _is_floored_budget(name):
        return ("d", "C9")
    return _MARKERS.get(name.split(":", 1)[0], ("P", "C7"))


def ray_caster(result: dict[str, Any]) -> str:
    """The run's LiDAR ray caster: ``sim.lidar_backend`` from its overrides, else the default."""
    over = result.get("settings", {}).get("overrides", {}) or {}
    return str((over.get("sim") or {}).get("lidar_backend", "pybullet"))


def _title(result: dict[str, Any]) -> str:
    st = result.get("settings", {})
    caster = ray_caster(result)
    rays = "" if caster == "pybullet" else f" ({caster} rays)"
    return f"channel {st.get('channel_mode', '?')}, LiDAR {st.get('lidar_preset', '?')}{rays}"


def plot_k_gain(result: dict[str, Any], path: str | Path) -> Path | None:
    """``training.k_vs_gain``'s plot of every adaptive strategy in ``result`` whose records
    carry the binned (gain seen, k) pairs; None when none does."""
    from training.k_vs_gain import plot_k_vs_gain

    by = {r["name"]: r["k_by_gain"] for r in result["strategies"] if r.get("k_by_gain")}
    if not by:
        return None
    return plot_k_vs_gain(by, path, title=f"k against the gain seen: {_title(result)}")


def plot_frontier(result: dict[str, Any], path: str | Path) -> Path:
    """Two panels, success (Wilson 95% CI) vs mean max T_up and vs bits per slot, log x: the
    fixed-k points joined as the frontier, each adaptive strategy its own marker."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import ticker

    rows = result["strategies"]
    fixed = sorted((r for r in rows if r["kind"] == "fixed"), key=lambda r: r["k"])
    adaptive = [r for r in rows if r["kind"] == "adaptive"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)

    def err(rs: list[dict[str, Any]]) -> list[np.ndarray]:
        sr = np.asarray([r["success_rate"] for r in rs])
        return [
            sr - np.asarray([r["ci95"][0] for r in rs]),
            np.asarray([r["ci95"][1] for r in rs]) - sr,
        ]

    for ax, key, label in (
        (axes[0], "mean_max_t_up_ms", "mean per-slot max(T_up^f, T_up^r) [ms]"),
        (axes[1], "bits_per_slot", "bits per slot (both UGVs, real frame size)"),
    ):
        if fixed:
            x = [r[key] for r in fixed]
            ax.errorbar(
                x,
                [r["success_rate"] for r in fixed],
                yerr=err(fixed),
                fmt="o-",
                color="C0",
                capsize=3,
                label="fixed:K (frontier)",
                alpha=0.85,
            )
            for r in fixed:
                ax.annotate(
                    str(r["k"]),
                    (r[key], r["success_rate"]),
                    textcoords="offset points",
                    xytext=(3, -10),
                    fontsize=6,
                    color="C0",
                )
        budgets = sorted(  # the unfloored budget:MS rules, by MS
            (r for r in adaptive if re.fullmatch(r"budget:[^:]+", r["name"])),
            key=lambda r: float(r["name"].split(":", 1)[1]),
        )
        floored = [r for r in adaptive if _is_floored_budget(r["name"])]
        if len(budgets) > 1:  # the budget family is an adaptive curve of its own
            ax.plot(
                [r[key] for r in budgets],
                [r["success_rate"] for r in budgets],
                "--",
                color=_marker("budget")[1],
                alpha=0.5,
            )
        for r in adaptive:
            m, c = _marker(r["name"])
            if r in budgets:  # one family, one marker: a shade per budget
                c = plt.get_cmap("Greens")(0.45 + 0.5 * budgets.index(r) / max(1, len(budgets) - 1))
            elif r in floored:  # the floored rules: a shade of their own each
                c = plt.get_cmap("cool")(0.1 + 0.8 * floored.index(r) / max(1, len(floored) - 1))
            ax.errorbar(
                [r[key]],
                [r["success_rate"]],
                yerr=err([r]),
                fmt=m,
                color=c,
                markersize=11 if r["name"] == "drl" else 7,
                capsize=3,
                label=r["name"],
            )
        ax.set_xscale("log")
        ax.xaxis.set_major_locator(ticker.LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        ax.xaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _pos: f"{v:g}"))
        ax.xaxis.set_minor_formatter(ticker.NullFormatter())  # no crowded 2x10^0 labels
        ax.set_xlabel(label)
        ax.grid(True, which="both", alpha=0.25)
    axes[0].set_ylabel("success rate (Wilson 95% CI)")
    axes[0].set_ylim(-0.05, 1.05)
    axes[0].legend(fontsize=7, loc="best")
    p = result.get("paired", {})
    note = ""
    if p.get("drl_vs"):
        note = (
            f"; drl vs {p['drl_vs']}: McNemar p = {p['p_value']:.3g}, "
            f"r3 bootstrap p = {p['p_value_r3']:.3g} ({p['seeds']} paired seeds)"
        )
    fig.suptitle(f"success vs latency, same seeds ({_title(result)}){note}", fontsize=9)
    return save_figure(fig, path, dpi=110)


def _fmt_p(p: float | None) -> str:
    if p is None:
        return "-"
    return f"{p:.2g}" if p < 0.001 else f"{p:.3f}"


def frontier_table(result: dict[str, Any]) -> str:
    """Markdown table of one frontier JSON, fixed k by K then the adaptive strategies, and a
    line with the paired test."""
    rows = result["strategies"]
    dominated = {f["name"]: f["dominated"] for f in result.get("frontier", [])}
    above = result.get("above_frontier", {})
    head = (
        "| strategy | episodes | success | 95% CI | k^f | k^r | bits/slot | mean max T_up ms | "
        "r3/step | r3 95% CI | frontier |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    # fixed k by K, then the adaptive strategies in the order they were run
    order = sorted(rows, key=lambda r: (r["kind"] != "fixed", r["k"] or 0, rows.index(r)))
    lines = []
    for r in order:
        if r["kind"] == "fixed":
            where = "dominated" if dominated.get(r["name"]) else "on the frontier"
        else:
            flag = above.get(r["name"])
            where = "-" if flag is None else ("above" if flag else "not above")
        lines.append(
            f"| {r['name']} | {r['episodes']} | {r['success_rate']:.0%} | "
            f"{r['ci95'][0]:.0%}-{r['ci95'][1]:.0%} | {r['mean_k_front']:.1f} | "
            f"{r['mean_k_rear']:.1f} | {r['bits_per_slot']:.0f} | "
            f"{r['mean_max_t_up_ms']:.2f} | {r['r3_per_step']:.4f} | "
            f"{r['r3_ci95'][0]:.4f} to {r['r3_ci95'][1]:.4f} | {where} |"
        )
    p = result.get("paired", {})
    if p.get("drl_vs"):
        tail = (
            f"\ndrl vs {p['drl_vs']} (the fixed k nearest drl in mean max T_up), "
            f"{p['seeds']} paired seeds: success {p['success_rate']:.0%} vs "
            f"{p['success_rate_other']:.0%}, exact McNemar p = {_fmt_p(p['p_value'])}; "
            f"r3/step difference {p['r3_diff_mean']:+.4f}, paired bootstrap p = "
            f"{_fmt_p(p['p_value_r3'])}. drl above the fixed-k frontier: "
            f"{'yes' if result.get('drl_above_frontier') else 'no'}.\n"
        )
    else:
        tail = ""
    slopes = []
    for r in rows:
        roles = (r.get("k_by_gain") or {}).get("roles", {})
        parts = [
            f"{role} {v['slope_k_per_db']:+.2f} k/dB ({v['slope_ci95'][0]:+.2f} to "
            f"{v['slope_ci95'][1]:+.2f})"
            for role, v in roles.items()
            if v.get("slope_k_per_db") is not None and v["slope_ci95"][0] is not None
        ]
        if parts:
            slopes.append(f"{r['name']}: " + ", ".join(parts))
    if slopes:
        tail += (
            "\nk sent against the gain seen one slot before (slot-weighted slope, 95% CI over "
            "episodes; positive: k falls as the gain falls): " + "; ".join(slopes) + ".\n"
        )
    return head + "\n".join(lines) + "\n" + tail


def table_note(result: dict[str, Any], source: str) -> str:
    """The line above a rendered table: where it comes from and under which settings."""
    st = result.get("settings", {})
    seeds = st.get("seeds", {})
    arts = st.get("artifacts", {})
    pis = ", ".join(f"{pi} {arts[pi]['sha256'][:8]}" for pi in ("pi1", "pi2", "pi3") if pi in arts)
    return (
        f"Generated from {source} by `ugvedge frontier`. {_title(result)}, "
        f"{seeds.get('split', '?')} seeds {seeds.get('first', '?')}..{seeds.get('last', '?')} "
        f"(every strategy on the same seeds), policies (sha256) {pis or '?'}; r3/step = mean "
        "per-slot r3 of an episode without terminal bonus, averaged over episodes.\n\n"
    )


def doc_key(result: dict[str, Any]) -> str:
    """``<mode>-<preset>``, plus ``-<caster>`` for a ray caster other than PyBullet (the
    reference), so runs that differ only in their caster get sections of their own."""
    st = result.get("settings", {})
    key = f"{st.get('channel_mode', 'unknown')}-{st.get('lidar_preset', 'unknown')}"
    caster = ray_caster(result)
    return key if caster == "pybullet" else f"{key}-{caster}"


def update_doc(doc: str | Path, result: dict[str, Any], block: str) -> Path:
    """Put ``block`` between this run's markers in ``doc`` (``frontier:<mode>-<preset>``), so
    one page holds one section per channel mode and preset; creates the page if absent."""
    from training.doc_blocks import put_block

    key = doc_key(result)
    return put_block(
        doc,
        DOC_MARK.format(key=key, end="start"),
        DOC_MARK.format(key=key, end="end"),
        block,
        heading=f"## {key}",
        new_page=(
            "# The success-vs-latency frontier\n\n"
            "Every k strategy on the same seeds (`ugvedge frontier`); sections below are generated "
            "from the frontier JSONs by `ugvedge frontier --from-json ... --doc`.\n"
        ),
    )


@dataclass(frozen=True)
class FrontierPlan:
    """What one ``ugvedge frontier`` invocation runs."""

    strategies: list[str]
    seeds: list[int]  # the shared seed list; strategy s runs its first episodes[s]
    episodes: dict[str, int]
    block: int = DEFAULT_BLOCK

    @property
    def tasks(self) -> list[Task]:
        return plan_tasks(self.strategies, self.seeds, self.episodes, self.block)

    @property
    def planned(self) -> dict[str, list[int]]:
        return {s: self.seeds[: self.episodes[s]] for s in self.strategies}


def run_frontier(
    settings: Settings,
    plan: FrontierPlan,
    out_dir: str | Path,
    *,
    split: str = "evaluation",
    workers: int = 1,
    resume: bool = True,
    progress: bool = True,
    n_boot: int = 10_000,
    meta: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run the plan's pending episodes into ``out_dir`` and assemble the frontier JSON.

    ``settings`` has the LiDAR preset applied; ``meta`` is added to the JSON's settings."""
    from training.evaluate import EvalSpec

    need_pi3 = "drl" in plan.strategies
    artifacts = artifact_versions(settings, need_pi3=need_pi3)
    store = RecordStore(out_dir)
    set_aside = store.check_run(
        run_fingerprint(settings, artifacts),
        resume=resume,
        pi3_artifact=settings.edge.policy_artifacts["pi3"],
        reads_pi3=lambda name: bool(make_strategy(name, settings).needs_pi3),
    )
    if set_aside:
        log.info("another pi3: the records of %s were set aside and run again", set_aside)
    if not resume:
        store.clear(plan.strategies)
    # ``full`` is fixed:k_max by construction (the same strategy, the same episodes): when both
    # are planned, only fixed:k_max runs and ``full`` reports its records
    aliases = full_alias(plan, settings)
    tasks = [t for t in plan.tasks if t[0] not in aliases]
    todo = pending_tasks(tasks, store.load())
    # the workers' pipeline: pi3 is loaded when drl is planned (the worker's own strategy is
    # unused, each task parses its own)
    spec = EvalSpec(
        settings_json=settings.model_dump_json(),
        strategy="drl" if need_pi3 else "full",
        controller="policies",
        lidar_preset=settings.sim.lidar_preset,
        models_dir=str(settings.paths.models_dir),
        policy_paths=None,
    )
    run_tasks(spec, todo, store, workers=workers, progress=progress, total=len(tasks))
    info = {
        "channel_mode": settings.channel.mode,
        "lidar_preset": settings.sim.lidar_preset,
        "controller": "policies",
        "k_initial": settings.codec.k_initial,
        "dtype": settings.codec.dtype,
        "seeds": {
            "split": split,
            "first": plan.seeds[0],
            "last": plan.seeds[-1],
            "count": len(plan.seeds),
        },
        "episodes": dict(plan.episodes),
        "artifacts": artifacts,
        "out_dir": str(out_dir),
        "n_boot": n_boot,
        "wilson_z": 1.96,
        "aliases": aliases,
        "records_set_aside": set_aside,
        **(meta or {}),
    }
    records = store.load()
    for name, same in aliases.items():
        records[name] = dict(records.get(same, {}))
    return assemble_frontier(
        records, plan.strategies, planned=plan.planned, meta=info, n_boot=n_boot
    )


def full_alias(plan: FrontierPlan, settings: Settings) -> dict[str, str]:
    """{"full": "fixed:<k_max>"} when both are planned on as many seeds, else {}."""
    fixed_max = f"fixed:{settings.codec.k_max}"
    if {"full", fixed_max} <= set(plan.strategies) and plan.episodes["full"] <= plan.episodes[
        fixed_max
    ]:
        return {"full": fixed_max}
    return {}
