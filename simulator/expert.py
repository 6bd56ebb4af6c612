"""ExpertController: a privileged, hand-written controller. NOT a policy.

It reads the simulator's ground truth (``PrivilegedState``: the layout's reference route, both
poses, hinge angles) that no deployed robot or learned policy gets. It exists to prove the task
is feasible in this physics and to serve as teacher and baseline.

* **Front UGV.** The layout's centreline route, corners rounded with circular fillets (radius up
  to ``SimSettings.route_fillet_radius_m``, so the hinges stay inside +-30 deg; simulator/route.py),
  followed by pure pursuit at ``v_front_mps`` after the soft start of
  ``ugvedge.observation.front_speed_mps`` (the edge commands the same speed); angular speed
  clipped to ``w_max_radps``.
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

from simulator.layout import Layout
from simulator.robot import wrap
from simulator.route import RouteTracker
from simulator.world import PrivilegedState
from ugvedge.config import SimSettings
from ugvedge.observation import front_speed_mps


@dataclass(frozen=True)
class ExpertParams:
    """Tuning of the expert (its own knobs, not world physics)."""

    lookahead_m: float = 0.9  # pure-pursuit carrot (the route itself: SimSettings.route_*)
    mirror_gain: float = 2.0  # rad/s of rear yaw rate per rad of hinge asymmetry (no delay)
    mirror_gain_delay: float = 0.35  # with delay T the gain is at most this / T (loop stability)
    force_target_n: float = 35.0  # rear boosts its push when its plate force falls below this
    force_gain: float = 0.004  # m/s per N of missing force
    delay_s: float = 0.0


class ExpertController:
    """Privileged route-following expert for both UGVs (see the module docstring)."""

    def __init__(self, sim: SimSettings, params: ExpertParams | None = None) -> None:
        self.sim = sim
        self.params = params or ExpertParams()
        self._layout: Layout | None = None
        self._tracker: RouteTracker | None = None

    def plan(self, layout: Layout) -> RouteTracker:
        """The front UGV's route tracker for ``layout`` (rebuilt when the layout changes)."""
        if layout is not self._layout or self._tracker is None:
            self._tracker = RouteTracker.for_layout(layout, self.sim, self.params.lookahead_m)
            self._layout = layout
        return self._tracker

    def act(
        self, state: PrivilegedState, delay_s: float | None = None
    ) -> dict[str, tuple[float, float]]:
        """Commands {role: (linear m/s, angular rad/s)} for this slot.

        ``delay_s``: how long after ``state`` these commands take effect (default: the params').
        """
        tracker = self.plan(state.layout)
        sim, pr = self.sim, self.params
        delay = pr.delay_s if delay_s is None else max(0.0, float(delay_s))
        f, r = state.front, state.rear
        v_f = front_speed_mps(state.slot, sim)
        # front: pure pursuit from the pose predicted at the command's apply time
        x, y, yaw = f.x, f.y, f.yaw
        if delay > 0.0:
            x += f.v * math.cos(yaw) * delay
            y += f.v * math.sin(yaw) * delay
            yaw += f.w * delay
        tracker.update(x, y)
        tx, ty, _ = tracker.carrot()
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
