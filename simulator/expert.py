"""ExpertController: a privileged, hand-written controller. NOT a policy.

It reads the simulator's ground truth (``PrivilegedState``: the layout's reference route, both
poses, hinge angles) that no deployed robot or learned policy gets. It exists to prove the task
is feasible in this physics and to serve as teacher and baseline.

* **Front UGV.** The layout's centreline route, corners rounded with circular fillets (radius up
  to ``fillet_radius_m``, so the train's hinges stay inside +-30 deg), followed by pure pursuit at
  the constant ``v_front_mps``; angular speed clipped to ``w_max_radps``.
* **Rear UGV.** "Mirror" steering: turn so its hinge angle mirrors the front's (``q_r = -q_f``),
  which puts both UGVs on the same circle in a steady turn, so the rear tracks the front's path
  and the box stays centred; yaw-rate feed-forward from the front. Linear speed: the front's
  plus ``clamp_preload_mps`` (the push that keeps the clamp force, about 40 N), plus a boost when
  the plate force sags.
* **Latency.** ``act(state, delay_s)``: commands that take effect ``delay_s`` after ``state``
  (apply_at = scan time + delay). The expert dead-reckons the front's pose and the hinge
  asymmetry over the delay and caps the mirror gain at ``mirror_gain_delay / delay_s`` (the
  delayed loop oscillates otherwise). 100/100 eval seeds at 150 ms, 20/20 at 300 ms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from simulator.layout import Layout
from simulator.robot import wrap
from simulator.world import PrivilegedState
from ugvedge.config import SimSettings


@dataclass(frozen=True)
class ExpertParams:
    """Tuning of the expert (its own knobs, not world physics)."""

    fillet_radius_m: float = 1.6
    lookahead_m: float = 0.9
    path_step_m: float = 0.05
    extend_past_zone_m: float = 4.0
    mirror_gain: float = 2.0  # rad/s of rear yaw rate per rad of hinge asymmetry (no delay)
    mirror_gain_delay: float = 0.35  # with delay T the gain is at most this / T (loop stability)
    force_target_n: float = 35.0  # rear boosts its push when its plate force falls below this
    force_gain: float = 0.004  # m/s per N of missing force
    delay_s: float = 0.0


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


class ExpertController:
    """Privileged route-following expert for both UGVs (see the module docstring)."""

    def __init__(self, sim: SimSettings, params: ExpertParams | None = None) -> None:
        self.sim = sim
        self.params = params or ExpertParams()
        self._layout: Layout | None = None
        self._path = np.zeros((0, 2))
        self._idx = 0

    def plan(self, layout: Layout) -> np.ndarray:
        """The front UGV's path for ``layout`` (cached until the layout changes)."""
        if layout is not self._layout:
            pr = self.params
            self._path = smooth_route(
                layout.route, pr.fillet_radius_m, pr.extend_past_zone_m, pr.path_step_m
            )
            self._layout = layout
            self._idx = 0
        return self._path

    def act(
        self, state: PrivilegedState, delay_s: float | None = None
    ) -> dict[str, tuple[float, float]]:
        """Commands {role: (linear m/s, angular rad/s)} for this slot.

        ``delay_s``: how long after ``state`` these commands take effect (default: the params').
        """
        path = self.plan(state.layout)
        sim, pr = self.sim, self.params
        delay = pr.delay_s if delay_s is None else max(0.0, float(delay_s))
        f, r = state.front, state.rear
        v_f = sim.v_front_mps
        # front: pure pursuit from the pose predicted at the command's apply time
        x, y, yaw = f.x, f.y, f.yaw
        if delay > 0.0:
            x += f.v * math.cos(yaw) * delay
            y += f.v * math.sin(yaw) * delay
            yaw += f.w * delay
        lo = max(0, self._idx - 5)
        hi = min(len(path), self._idx + 80)
        d2 = np.sum((path[lo:hi] - (x, y)) ** 2, axis=1)
        self._idx = lo + int(np.argmin(d2))
        ahead = min(len(path) - 1, self._idx + int(round(pr.lookahead_m / pr.path_step_m)))
        tx, ty = path[ahead]
        alpha = wrap(math.atan2(ty - y, tx - x) - yaw)
        dist = max(math.hypot(tx - x, ty - y), 1e-3)
        w_front = max(f.v, v_f) * 2.0 * math.sin(alpha) / dist
        w_front = max(-sim.w_max_radps, min(sim.w_max_radps, w_front))
        # rear: mirror the front hinge, push to keep the clamp
        asym = f.hinge_rad + r.hinge_rad
        gain = pr.mirror_gain
        if delay > 0.0:  # hinge asymmetry expected when this command takes effect
            asym += delay * (2.0 * state.box.yaw_rate - f.w - r.w)
            gain = min(gain, pr.mirror_gain_delay / delay)
        w_rear = f.w + gain * asym
        w_rear = max(-sim.w_max_radps, min(sim.w_max_radps, w_rear))
        boost = pr.force_gain * max(0.0, pr.force_target_n - r.plate_force_n)
        v_rear = min(sim.v_max_mps, max(0.0, v_f + sim.clamp_preload_mps + boost))
        return {"front": (v_f, w_front), "rear": (v_rear, w_rear)}
