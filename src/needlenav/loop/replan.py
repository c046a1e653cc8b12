"""When and how the ``replan`` strategy replans (CONTRACTS §6): a policy on the estimate only.

Prediction
----------
At most every ``check_every_mm`` of commanded insertion the policy predicts the rest of the
insertion from the estimated rear pose (p, t): the closed loop itself — the law of
:mod:`.controller` with its saturation, on the nominal kinematics p' = t, t' = c (a
unicycle in 3D, no torsion, no lag, steering coefficient k_hat) — integrated in steps of
``step_mm`` (explicit midpoint) until it crosses the target plane (the plane through the
target normal to the path's end tangent) or has gone 1.5 x the remaining path length.
Extrapolating with the *current* curvature alone (a circle) would call every
correcting manoeuvre an error; the closed loop's own prediction asks the right question:
can the law still bring the needle onto the target from here, within what the needle can
do?

Triggers (either):

* predicted terminal error ``|P_end - target| > error_threshold_mm`` (1.5 mm);
* predicted clearance margin ahead: the exact surface clearance (CONTRACTS §2,
  :meth:`Scene.surface_clearance`) along the next ``lookahead_mm`` (20 mm) of the prediction
  below the margin m = ``margin_sigmas`` x pos_std + ``margin_floor_mm`` (2 sigma + 0.25 mm;
  pos_std = the estimate's sqrt(trace P_pos) of the rear segment).

and at most one replan per ``min_interval_mm`` (10 mm) of insertion; none when less than
``min_remaining_mm`` (10 mm) of path remains (too short to correct anything).

Replanning
----------
:func:`needlenav.planning.from_pose.solve_pose` (``ksv``, no wall-clock budget: deterministic
per seed; its iteration budget is :data:`REPLAN_PARAMS`) from the pose predicted
``latency_mm`` (1 mm) ahead on the prediction — the replan is assumed to take that much
insertion (a fixed, documented latency; its measured milliseconds are reported, not
simulated) and the needle keeps following the old path meanwhile — to the original target,
with the clearance margin m: the path is planned for a needle of radius r_n + m (so the
verified path keeps m from every obstacle). A target (or a tip) closer than m to an
obstacle cannot be planned with that radius; the planner is then run with the true radius and its
search margin raised to max(1 mm, m) (the margin then holds away from the target's
ramp). A failed replan is not an error: it is recorded (``ok`` false, the reason) and the
old path is kept. The replan's seed is a child of the run's seed and the replan's index.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import BadInputError
from ..planning.pose_planner import PoseParams
from ..planning.problem import NeedleSpec
from ..planning.rrt_star import RRTStarParams
from .controller import ControlPose, desired_curvature
from .path import ReferencePath

#: the pose planner's iteration budget in the loop: its stages as default, the tree stage
#: (D, only when no arc pair is free) smaller than the stand-alone default (600 samples)
REPLAN_PARAMS = PoseParams(tree=RRTStarParams(max_samples=300, max_solutions=5))


@dataclass(frozen=True)
class ReplanSettings:
    error_threshold_mm: float = 1.5
    check_every_mm: float = 2.0
    min_interval_mm: float = 10.0
    min_remaining_mm: float = 10.0
    latency_mm: float = 1.0
    lookahead_mm: float = 20.0
    margin_sigmas: float = 2.0
    margin_floor_mm: float = 0.25
    step_mm: float = 0.5
    params: PoseParams = field(default_factory=lambda: REPLAN_PARAMS)


@dataclass(frozen=True)
class Prediction:
    points: np.ndarray        # ndarray(P, 3) the predicted rear track from the current pose
    headings: np.ndarray      # ndarray(P, 3)
    s: np.ndarray             # ndarray(P) arc length from the current pose (mm)
    terminal_error_mm: float


def predict(pose: ControlPose, path: ReferencePath, length_mm: float, kmax: float, step_mm: float = 0.5,
            lead_mm: float = 0.0) -> Prediction:
    """The closed loop's prediction (module docstring) from ``pose`` on ``path``.

    ``lead_mm``: how far the leading tip is ahead of X_r along the centre line; the
    prediction stops when the point that far ahead on the current heading crosses the
    target plane (the stopping rule's point)."""
    p, t = pose.position.copy(), pose.heading.copy()
    target, n = path.target, path.end_tangent
    remaining = max(path.length - path.project(p).s, 0.0)
    limit = 1.5 * remaining + 5.0
    pts, hds, ss = [p.copy()], [t.copy()], [0.0]
    s = 0.0

    def rate(p, t):
        P = ControlPose(position=p, rotation=_frame(t), theta=0.0, psi=0.0, k=pose.k, lead_tip=p)
        return desired_curvature(P, path.project(p), length_mm, kmax)

    while s < limit and (p + lead_mm * t - target) @ n < 0:
        c = rate(p, t)
        pm = p + 0.5 * step_mm * t
        tm = t + 0.5 * step_mm * c
        tm /= np.linalg.norm(tm)
        cm = rate(pm, tm)
        p = p + step_mm * tm
        t = t + step_mm * cm
        t /= np.linalg.norm(t)
        s += step_mm
        pts.append(p.copy())
        hds.append(t.copy())
        ss.append(s)
    end = pts[-1] + lead_mm * hds[-1]
    if len(pts) >= 2:   # the crossing of the target plane, linear between the last two steps
        prev = pts[-2] + lead_mm * hds[-2]
        a, b = float((prev - target) @ n), float((end - target) @ n)
        if a < 0 <= b:
            end = prev + (a / (a - b)) * (end - prev)
    return Prediction(np.array(pts), np.array(hds), np.array(ss), float(np.linalg.norm(end - target)))


def _frame(t: np.ndarray) -> np.ndarray:
    """Any right-handed frame with x = t (the law uses only the heading)."""
    a = np.array([0.0, 0.0, 1.0]) if abs(t[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    y = np.cross(a, t)
    y /= np.linalg.norm(y)
    return np.stack([t, y, np.cross(t, y)], axis=1)


@dataclass(frozen=True)
class ReplanEvent:
    """One replan: when (t s, commanded depth mm), from where (tip, heading), why, the outcome
    (ok, the new path's points/curve, length_mm, reason) and the measured ms."""

    t: float
    depth_mm: float
    tip: np.ndarray
    heading: np.ndarray
    trigger: str
    predicted_error_mm: float
    margin_mm: float
    ok: bool
    ms: float
    length_mm: float | None
    points: np.ndarray | None
    curve: object | None
    reason: str
    switch_depth_mm: float

    def to_json(self) -> dict:
        d = {"t": float(self.t), "tip": [float(v) for v in self.tip], "heading": [float(v) for v in self.heading],
             "ok": bool(self.ok), "ms": float(self.ms),
             "length_mm": None if self.length_mm is None else float(self.length_mm),
             "depth_mm": float(self.depth_mm), "switch_depth_mm": float(self.switch_depth_mm),
             "trigger": self.trigger, "predicted_error_mm": float(self.predicted_error_mm),
             "margin_mm": float(self.margin_mm), "reason": self.reason}
        if self.points is not None:
            d["points"] = np.round(np.asarray(self.points, float), 4).tolist()
        return d


class ReplanPolicy:
    """The policy's state: where it last checked and replanned (commanded depth, mm)."""

    def __init__(self, scene, target: np.ndarray, kmax_per_mm: float, radius_mm: float, seed: int,
                 settings: ReplanSettings = ReplanSettings()):
        self.scene = scene
        self.target = np.asarray(target, float)
        self.kmax = float(kmax_per_mm)
        self.radius = float(radius_mm)
        self.seed = int(seed)
        self.settings = settings
        self.last_check = -math.inf
        self.last_replan = -math.inf
        self.count = 0

    def margin(self, pos_std_mm: float) -> float:
        sd = pos_std_mm if math.isfinite(pos_std_mm) else 0.0
        return self.settings.margin_sigmas * sd + self.settings.margin_floor_mm

    def consider(self, t: float, depth: float, pose: ControlPose, path: ReferencePath, pos_std_mm: float,
                 length_mm: float, kmax: float, lead_mm: float) -> ReplanEvent | None:
        """A :class:`ReplanEvent` when the triggers fire (module docstring), else None."""
        st = self.settings
        if depth - self.last_check < st.check_every_mm or depth - self.last_replan < st.min_interval_mm:
            return None
        self.last_check = depth
        proj = path.project(pose.position)
        if path.length - proj.s < st.min_remaining_mm:
            return None
        pred = predict(pose, path, length_mm, kmax, st.step_mm, lead_mm)
        m = self.margin(pos_std_mm)
        trigger = ""
        if pred.terminal_error_mm > st.error_threshold_mm:
            trigger = f"predicted terminal error {pred.terminal_error_mm:.2f} mm > {st.error_threshold_mm:g} mm"
        else:
            ahead = pred.points[pred.s <= st.lookahead_mm]
            clear = float(np.min(self.scene.surface_clearance(ahead, self.radius))) if len(ahead) else math.inf
            if clear < m:
                trigger = f"predicted clearance {clear:.2f} mm < margin {m:.2f} mm"
        if not trigger:
            return None
        self.last_replan = depth
        i = int(np.searchsorted(pred.s, st.latency_mm))
        i = min(i, len(pred.s) - 1)
        tip, heading = pred.points[i], pred.headings[i]
        event = self._plan(t, depth, tip, heading, m, trigger, pred.terminal_error_mm)
        self.count += 1
        return event

    def _plan(self, t, depth, tip, heading, m, trigger, err) -> ReplanEvent:
        from ..planning.from_pose import solve_pose

        seed = int(np.random.SeedSequence([self.seed, 0x4E9, self.count]).generate_state(1)[0])
        t0 = time.perf_counter()
        points = curve = None
        length = None
        try:
            try:
                needle = NeedleSpec(kmax_per_mm=self.kmax, diameter_mm=2.0 * (self.radius + m))
                res = solve_pose(self.scene, tip, heading, self.target, needle, params=self.settings.params,
                                 seed=seed)
                retry = res.info.get("failure_kind") == "bad tip"
            except BadInputError:
                retry = True
            if retry:   # the target (or the tip) closer than m to an obstacle: the true radius, margin in the search
                needle = NeedleSpec(kmax_per_mm=self.kmax, diameter_mm=2.0 * self.radius)
                params = dataclasses.replace(self.settings.params, search_margin_mm=max(1.0, m))
                res = solve_pose(self.scene, tip, heading, self.target, needle, params=params, seed=seed)
            plan = res.plan
            ok = plan.feasible
            if ok:
                points, curve = plan.best.points, plan.best.curve
                length = float(plan.best.metrics["length_mm"])
                reason = ""
            else:
                reason = "; ".join(f.reason for f in plan.failures)
        except BadInputError as exc:
            ok, reason = False, str(exc)
        ms = 1000.0 * (time.perf_counter() - t0)
        return ReplanEvent(t=t, depth_mm=depth, tip=np.asarray(tip, float), heading=np.asarray(heading, float),
                           trigger=trigger, predicted_error_mm=err, margin_mm=m, ok=ok, ms=ms, length_mm=length,
                           points=points, curve=curve, reason=reason,
                           switch_depth_mm=depth + self.settings.latency_mm)
