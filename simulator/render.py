"""Top-down pictures of a world: PyBullet's TinyRenderer (works in DIRECT mode) + trajectories.

``topdown_rgb`` renders a near-orthographic view straight down onto the hall; ``episode_figure``
draws trajectories of both UGVs and the box over it with matplotlib (zone outlined, start and end
marked); ``episode_gif`` writes an animation from frames captured during the episode.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pybullet as p

from simulator.episodes import EpisodeResult, Trajectory
from simulator.layout import Layout
from simulator.world import WarehouseWorld

MARGIN_M = 0.6
CAMERA_HEIGHT_M = 300.0
COLORS = {"front": "#1f5fbf", "rear": "#c0392b", "box": "#6b4a1f"}


def view_extent(layout: Layout) -> tuple[float, float, float, float]:
    """World rectangle (x0, x1, y0, y1) the top-down views show."""
    lx, ly = layout.size
    return (-MARGIN_M, lx + MARGIN_M, -MARGIN_M, ly + MARGIN_M)


def topdown_rgb(world: WarehouseWorld, px_per_m: float = 40.0) -> np.ndarray:
    """(H, W, 3) uint8 orthographic top view of the whole hall (TinyRenderer, no GUI needed)."""
    assert world.layout is not None
    x0, x1, y0, y1 = view_extent(world.layout)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    w, h = int((x1 - x0) * px_per_m), int((y1 - y0) * px_per_m)
    c = world.client_id
    # TinyRenderer ignores orthographic matrices, so look from far above through a narrow lens:
    # from 300 m up a 2.5 m shelf top shifts by under 1% of its distance from the image centre.
    view = p.computeViewMatrix(
        (cx, cy, CAMERA_HEIGHT_M), (cx, cy, 0.0), (0.0, 1.0, 0.0), physicsClientId=c
    )
    fov = math.degrees(2.0 * math.atan((y1 - y0) / 2.0 / CAMERA_HEIGHT_M))
    proj = p.computeProjectionMatrixFOV(
        fov, (x1 - x0) / (y1 - y0), CAMERA_HEIGHT_M - 10.0, CAMERA_HEIGHT_M + 1.0, physicsClientId=c
    )
    _, _, rgba, _, _ = p.getCameraImage(
        w,
        h,
        viewMatrix=view,
        projectionMatrix=proj,
        lightDirection=(0.4, -0.3, 1.0),
        shadow=0,
        renderer=p.ER_TINY_RENDERER,
        physicsClientId=c,
    )
    return np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[:, :, :3]


def episode_figure(
    background: np.ndarray, layout: Layout, result: EpisodeResult, out: str | Path, title: str = ""
) -> Path:
    """Save a PNG: top view, zone, trajectories of front/rear UGV and box, start/end markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    assert result.trajectory is not None
    tr = result.trajectory.arrays()
    x0, x1, y0, y1 = view_extent(layout)
    fig_w = 10.0
    fig, ax = plt.subplots(figsize=(fig_w, fig_w * (y1 - y0) / (x1 - x0) + 0.9), dpi=130)
    ax.imshow(background, extent=(x0, x1, y0, y1), origin="upper", interpolation="bilinear")
    z = layout.zone
    ax.add_patch(
        Rectangle(
            (z.cx - z.size / 2, z.cy - z.size / 2), z.size, z.size, fill=False, ec="#e0a800", lw=2.0
        )
    )
    ax.annotate(
        "loading zone", (z.cx, z.cy + z.size / 2 + 0.15), ha="center", fontsize=8, color="#8a6d00"
    )
    route = np.asarray(layout.route)
    ax.plot(
        route[:, 0], route[:, 1], ":", color="0.35", lw=1.0, label="reference route (centrelines)"
    )
    for key, label in (("front", "front UGV"), ("rear", "rear UGV"), ("box", "cargo box")):
        xy = tr[key][:, :2]
        style = "--" if key == "box" else "-"
        ax.plot(xy[:, 0], xy[:, 1], style, color=COLORS[key], lw=1.8, label=label)
        ax.plot(*xy[0], "o", color=COLORS[key], ms=5)
        ax.plot(*xy[-1], "s", color=COLORS[key], ms=5)
    ax.plot([], [], "o", color="0.3", ms=5, label="start")
    ax.plot([], [], "s", color="0.3", ms=5, label="end")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper right", fontsize=7, framealpha=0.85)
    ax.set_title(
        title
        or f"seed {result.seed}: {result.reason} after {result.slots} slots "
        f"({result.slots / 10:.1f} s), route {result.route_length_m:.1f} m, {result.turns} turn(s)",
        fontsize=9,
    )
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def draw_trail(frame: np.ndarray, layout: Layout, traj: Trajectory) -> np.ndarray:
    """Draw the trajectory so far onto a top-down frame (PIL), for the GIF."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(frame)
    draw = ImageDraw.Draw(img)
    x0, x1, y0, y1 = view_extent(layout)
    h, w = frame.shape[:2]

    def px(x: float, y: float) -> tuple[float, float]:
        return ((x - x0) / (x1 - x0) * w, (y1 - y) / (y1 - y0) * h)

    arr = traj.arrays()
    for key in ("front", "rear", "box"):
        pts = [px(x, y) for x, y in arr[key][:, :2]]
        if len(pts) > 1:
            draw.line(pts, fill=COLORS[key], width=2)
    return np.asarray(img)


def save_gif(frames: Sequence[np.ndarray], out: str | Path, fps: float = 10.0) -> Path:
    """Write frames as an animated GIF (PIL)."""
    from PIL import Image

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    imgs = [Image.fromarray(f) for f in frames]
    imgs[0].save(out, save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
    return out
