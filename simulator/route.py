"""The front UGV's navigation route: the layout's centreline route with filleted corners.

A deployed warehouse robot gets its route from the fleet's planner and tracks its progress on it
with its localization; ``RouteTracker`` is that piece. The goal vector the front UGV sends
(DESIGN.md section 8) comes from it, and the privileged expert follows the same path.
"""

from __future__ import annotations

import math

import numpy as np

from simulator.layout import Layout
from simulator.robot import wrap
from ugvedge.config import SimSettings


def smooth_route(
    route: tuple[tuple[float, float], ...], radius: float, extend: float, step: float
) -> np.ndarray:
    """Centreline route -> dense (N, 2) path with filleted corners, extended past its end."""
    pts = [np.asarray(q, dtype=float) for q in route]
    d_end = pts[-1] - pts[-2]
    pts[-1] = pts[-1] + d_end / np.linalg.norm(d_end) * extend
    legs = [float(np.linalg.norm(b - a)) for a, b in zip(pts, pts[1:], strict=False)]
    out: list[np.ndarray] = [pts[0]]
    for i in range(1, len(pts) - 1):
        a, b, c = pts[i - 1], pts[i], pts[i + 1]
        u = (b - a) / legs[i - 1]
        v = (c - b) / legs[i]
        turn = math.atan2(u[0] * v[1] - u[1] * v[0], float(u @ v))
        if abs(turn) < 1e-6:
            out.append(b)
            continue
        avail_in = legs[i - 1] * (0.5 if i - 1 > 0 else 0.9)
        avail_out = legs[i] * (0.5 if i < len(pts) - 2 else 0.9)
        tan_half = math.tan(abs(turn) / 2.0)
        r = min(radius, avail_in / tan_half, avail_out / tan_half)
        t = r * tan_half  # distance from the corner to each tangent point
        p_in = b - u * t  # the arc starts here and ends at b + v * t
        normal = np.array([-u[1], u[0]]) * math.copysign(1.0, turn)
        centre = p_in + normal * r
        a0 = math.atan2(*(p_in - centre)[::-1])
        n_arc = max(2, int(abs(turn) * r / step))
        for k in range(n_arc + 1):
            ang = a0 + turn * k / n_arc
            out.append(centre + r * np.array([math.cos(ang), math.sin(ang)]))
    out.append(pts[-1])
    return _resample(np.asarray(out), step)


def _resample(path: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], seg > 1e-9])
    path, s = path[keep], s[keep]
    grid = np.arange(0.0, s[-1], step)
    return np.stack([np.interp(grid, s, path[:, 0]), np.interp(grid, s, path[:, 1])], axis=1)


class RouteTracker:
    """Progress of a robot along a dense path, and the goal vector it implies.

    The progress index only searches a short window around its last value, so a route that
    passes near itself (two legs of a U) can't make it jump ahead.
    """

    def __init__(
        self,
        route: tuple[tuple[float, float], ...],
        *,
        fillet_radius_m: float,
        extend_past_end_m: float,
        step_m: float,
        lookahead_m: float,
    ) -> None:
        self.step_m = step_m
        self.lookahead_m = lookahead_m
        self.path = smooth_route(route, fillet_radius_m, extend_past_end_m, step_m)
        self.idx = 0
        end = np.asarray(route[-1], dtype=float)
        self.end_idx = int(np.argmin(np.sum((self.path - end) ** 2, axis=1)))

    @classmethod
    def for_layout(
        cls, layout: Layout, sim: SimSettings, lookahead_m: float | None = None
    ) -> RouteTracker:
        """The tracker of ``layout``'s route with the route settings of ``sim``."""
        return cls(
            layout.route,
            fillet_radius_m=sim.route_fillet_radius_m,
            extend_past_end_m=sim.route_extend_past_zone_m,
            step_m=sim.route_step_m,
            lookahead_m=sim.route_lookahead_m if lookahead_m is None else lookahead_m,
        )

    def update(self, x: float, y: float) -> int:
        """Move the progress index to the path point nearest (x, y) within the window."""
        lo = max(0, self.idx - 5)
        hi = min(len(self.path), self.idx + 80)
        d2 = np.sum((self.path[lo:hi] - (x, y)) ** 2, axis=1)
        self.idx = lo + int(np.argmin(d2))
        return self.idx

    def carrot(self, lookahead_m: float | None = None) -> tuple[float, float, float]:
        """(x, y, path heading) of the point ``lookahead_m`` ahead of the current progress."""
        ahead = int(round((self.lookahead_m if lookahead_m is None else lookahead_m) / self.step_m))
        i = min(len(self.path) - 1, self.idx + ahead)
        j = min(len(self.path) - 1, i + 1)
        i0 = j - 1 if j > 0 else 0
        d = self.path[j] - self.path[i0]
        return float(self.path[i, 0]), float(self.path[i, 1]), math.atan2(d[1], d[0])

    def remaining_m(self) -> float:
        """Path length from the current progress to the route's end (0 once past it)."""
        return max(0.0, (self.end_idx - self.idx) * self.step_m)

    def goal_vector(self, x: float, y: float, yaw: float) -> tuple[float, float, float]:
        """(route distance left, bearing to the carrot, heading error to the path) in the
        robot's own frame, after updating progress from the pose (x, y, yaw)."""
        self.update(x, y)
        cx, cy, heading = self.carrot()
        bearing = wrap(math.atan2(cy - y, cx - x) - yaw)
        return (self.remaining_m(), bearing, wrap(heading - yaw))
