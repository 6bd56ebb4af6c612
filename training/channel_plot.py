"""The channel's three gain modes over one episode, and the rayleigh mode's calibration
(``ugvedge channel plot`` / ``ugvedge channel calibrate``; docs/CHANNEL.md).

Calibration: the rayleigh gain is -10 alpha log10(d / d_ref) + S + F_dB, so changing d_ref shifts
every gain by the same 10 alpha log10(d_ref) dB. ``calibrate_rayleigh`` samples the positions
UGVs occupy — every layout's reference route (the centrelines the expert tracks, the front UGV's
path, with the rear 1-2 m behind on the same aisles) every ``spacing_m`` metres, for the first
``n_layouts`` training and evaluation seeds — takes each point's gain on that episode's channel
(``episode_channel``: its own shadowing field) with the fading of the slot at which the front
passes there at cruise speed, and returns the d_ref that puts the median gain at the middle of
``levels_db`` together with the percentiles at the configured d_ref. ``expert_positions`` gives
the UGVs' real positions from expert rollouts in the simulator, the cross-check of the route
sample (``ugvedge channel calibrate --rollouts N``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from training.figures import save_figure
from ugvedge.channel import ShannonChannel, episode_channel
from ugvedge.config import ROLES, ChannelSettings, Settings, SimSettings

PERCENTILES = (5, 25, 50, 75, 95)


def route_positions(layout: Any, spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``spacing_m`` along ``layout.route`` (shape (n, 2)) and their arc length."""
    pts = np.asarray(layout.route, dtype=np.float64)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(0.0, cum[-1], spacing_m)
    xy = np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], axis=1)
    return xy, s


def calibration_seeds(settings: Settings, n_layouts: int) -> list[int]:
    """The first ``n_layouts`` training and the first ``n_layouts`` evaluation seeds."""
    out: list[int] = []
    for split in ("train", "evaluation"):
        r = settings.seeds.range(split)
        out.extend(range(r.start, min(r.start + n_layouts, r.stop)))
    return out


def route_gains(
    channel: ChannelSettings,
    sim: SimSettings,
    seeds: list[int],
    *,
    spacing_m: float = 0.25,
    pair_id: str = "pair-0",
) -> dict[str, np.ndarray]:
    """Rayleigh gains (dB) along the routes of ``seeds``, each on its episode's channel: the
    full gain (front UGV's fading at the slot it passes the point), the local mean (path loss +
    shadowing) and the distance to the access point."""
    from simulator.layout import generate_layout

    rayleigh = channel.model_copy(update={"mode": "rayleigh"})
    gains, means, dists = [], [], []
    metres_per_slot = sim.v_front_mps * sim.slot_s
    for seed in seeds:
        layout = generate_layout(seed, sim)
        xy, s = route_positions(layout, spacing_m)
        ch = ShannonChannel(episode_channel(rayleigh, seed), pair_id)
        d = np.hypot(xy[:, 0] - rayleigh.access_point_xy[0], xy[:, 1] - rayleigh.access_point_xy[1])
        mean = ch.path_loss_gain_db(d) + ch.shadowing_db(xy)
        slots = np.rint(s / metres_per_slot).astype(int)
        g = [
            ch.gain_db("front", int(t), (float(x), float(y)))
            for t, (x, y) in zip(slots, xy, strict=True)
        ]
        gains.append(np.asarray(g))
        means.append(np.asarray(mean))
        dists.append(d)
    return {
        "gain_db": np.concatenate(gains),
        "local_mean_db": np.concatenate(means),
        "distance_m": np.concatenate(dists),
    }


def _percentiles(x: np.ndarray) -> dict[str, float]:
    return {f"p{q}": round(float(np.percentile(x, q)), 2) for q in PERCENTILES}


def gain_summary(gain_db: np.ndarray, channel: ChannelSettings) -> dict[str, Any]:
    """Percentiles of ``gain_db`` and the share inside the levels' range."""
    lo, hi = min(channel.levels_db), max(channel.levels_db)
    return {
        "samples": int(len(gain_db)),
        "percentiles_db": _percentiles(gain_db),
        "inside_levels_range": round(float(np.mean((gain_db >= lo) & (gain_db <= hi))), 4),
    }


def calibrate_rayleigh(
    settings: Settings, *, n_layouts: int = 500, spacing_m: float = 0.25
) -> dict[str, Any]:
    """The d_ref that puts the median rayleigh gain over the route sample at the middle of
    ``levels_db``, and the gain and distance percentiles at the configured d_ref (module
    docstring)."""
    ch = settings.channel
    seeds = calibration_seeds(settings, n_layouts)
    r = route_gains(ch, settings.sim, seeds, spacing_m=spacing_m)
    target = 0.5 * (min(ch.levels_db) + max(ch.levels_db))
    # gain(d_ref) = gain(d_ref = 1 m) + 10 alpha log10(d_ref): solve median = target for d_ref
    median_at_1m = float(np.median(r["gain_db"])) - 10.0 * ch.alpha * math.log10(
        ch.reference_distance_m
    )
    d_ref = 10.0 ** ((target - median_at_1m) / (10.0 * ch.alpha))
    return {
        "access_point_xy": list(ch.access_point_xy),
        "alpha": ch.alpha,
        "shadowing_sigma_db": ch.shadowing_sigma_db,
        "shadowing_decorrelation_m": ch.shadowing_decorrelation_m,
        "layouts": len(seeds),
        "seeds": f"{seeds[0]}.. (first {n_layouts} of train and of evaluation)",
        "spacing_m": spacing_m,
        "target_median_db": target,
        "reference_distance_for_target_m": round(d_ref, 3),
        "configured_reference_distance_m": ch.reference_distance_m,
        "distance_m": _percentiles(r["distance_m"]),
        "gain": gain_summary(r["gain_db"], ch),
        "local_mean": gain_summary(r["local_mean_db"], ch),
    }


def expert_positions(settings: Settings, seeds: list[int]) -> list[dict[str, np.ndarray]]:
    """Both UGVs' (x, y) per slot (slot 0 = after reset) of one expert rollout per seed."""
    from simulator.episodes import CONTROLLERS, run_episode
    from simulator.quiet import quiet_stdout

    with quiet_stdout():
        from simulator.world import WarehouseWorld

        world = WarehouseWorld(settings.sim)
    out = []
    try:
        ctrl = CONTROLLERS["expert"](settings.sim)
        for seed in seeds:
            with quiet_stdout():
                res = run_episode(world, ctrl, seed, record=True)
            assert res.trajectory is not None
            arrays = res.trajectory.arrays()
            out.append({role: arrays[role][:, :2] for role in ROLES})
    finally:
        world.close()
    return out


def expert_gains(
    settings: Settings, seeds: list[int], *, pair_id: str = "pair-0"
) -> dict[str, np.ndarray]:
    """Rayleigh gains of both UGVs at their real positions, slot by slot, over one expert
    rollout per seed (the in-process pair's channel of each episode)."""
    rayleigh = settings.channel.model_copy(update={"mode": "rayleigh"})
    gains: list[float] = []
    means: list[float] = []
    for seed, pos in zip(seeds, expert_positions(settings, seeds), strict=True):
        ch = ShannonChannel(episode_channel(rayleigh, seed), pair_id)
        for role in ROLES:
            for t, (x, y) in enumerate(pos[role]):
                gains.append(ch.gain_db(role, t, (float(x), float(y))))
                means.append(ch.local_mean_gain_db((float(x), float(y))))
    return {"gain_db": np.asarray(gains), "local_mean_db": np.asarray(means)}


def episode_traces(settings: Settings, seed: int, *, pair_id: str = "pair-0") -> dict[str, Any]:
    """The front UGV's g(t) over one expert episode of layout ``seed`` in each mode, on the
    channel the in-process pair runs for that episode (``episode_channel``)."""
    pos = expert_positions(settings, [seed])[0]["front"]
    slots = np.arange(len(pos))
    out: dict[str, Any] = {"seed": seed, "slot_s": settings.sim.slot_s, "slots": slots}
    for mode in ("levels", "markov", "rayleigh"):
        cs = settings.channel.model_copy(update={"mode": mode})
        ch = ShannonChannel(episode_channel(cs, seed), pair_id)
        out[mode] = np.asarray(
            [
                ch.gain_db("front", int(t), (float(x), float(y)))
                for t, (x, y) in zip(slots, pos, strict=True)
            ]
        )
        if mode == "rayleigh":
            out["rayleigh_local_mean"] = np.asarray(
                [ch.local_mean_gain_db((float(x), float(y))) for x, y in pos]
            )
            ap = np.asarray(cs.access_point_xy)
            out["distance_m"] = np.linalg.norm(pos - ap, axis=1)
    return out


def plot_channel_modes(settings: Settings, path: str | Path, *, seed: int | None = None) -> Path:
    """Draw the front UGV's g(t) over one expert episode in the three modes (one panel each;
    rayleigh with its path-loss + shadowing part) and save the PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seed = settings.seeds.range("evaluation").start if seed is None else int(seed)
    tr = episode_traces(settings, seed)
    cs = settings.channel
    t = tr["slots"] * tr["slot_s"]
    lo, hi = min(cs.levels_db), max(cs.levels_db)
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    titles = {
        "levels": "levels: i.i.d. uniform over the levels each slot (the paper's experiment)",
        "markov": f"markov (default): stay_prob = {cs.stay_prob}, one level up/down otherwise",
        "rayleigh": (
            f"rayleigh: AP at {tuple(cs.access_point_xy)}, alpha = {cs.alpha}, d_ref = "
            f"{cs.reference_distance_m} m, shadowing {cs.shadowing_sigma_db} dB / "
            f"{cs.shadowing_decorrelation_m} m, Rayleigh fading"
        ),
    }
    for ax, mode in zip(axes, ("levels", "markov", "rayleigh"), strict=True):
        style = {"drawstyle": "steps-post"} if mode != "rayleigh" else {}
        ax.plot(t, tr[mode], lw=0.9, color="tab:blue", label="g(t)", **style)
        if mode == "rayleigh":
            ax.plot(t, tr["rayleigh_local_mean"], lw=2.0, color="tab:orange",
                    label="path loss + shadowing (no fading)")  # fmt: skip
            twin = ax.twinx()
            twin.plot(t, tr["distance_m"], lw=1.0, ls="--", color="0.4", label="distance to AP")
            twin.set_ylabel("distance to AP (m)", color="0.4")
            handles = ax.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
            ax.legend(handles=handles, loc="best", fontsize=8)
        for level in cs.levels_db:
            ax.axhline(level, color="0.85", lw=0.6, zorder=0)
        ax.axhspan(lo, hi, color="0.95", zorder=-1)
        ax.set_ylabel("g (dB)")
        ax.set_title(titles[mode], fontsize=9)
    axes[-1].set_xlabel(f"time (s), front UGV, expert episode of layout seed {seed}")
    return save_figure(fig, path, dpi=120)
