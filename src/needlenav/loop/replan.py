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
do? What the needle can do includes how fast its curvature can change: the navigator
passes the curvature of the offsets just commanded and the slew limit's rate
(k_hat x 5 mm/s / 1 mm/s = 4.6e-3 mm^-1 per mm), and the predicted curvature follows the
law's at most that fast — the junction of a two-arc path, where the path's curvature
reverses, is then predicted with the heading error the needle really builds up there
(the law alone changes its curvature at once).

Triggers (either):

* predicted terminal error ``|P_end - target| > error_threshold_mm`` (1.5 mm);
* predicted clearance margin ahead: the exact surface clearance (CONTRACTS §2,
  :meth:`Scene.surface_clearance`) of the needle the prediction sweeps, over its first
  ``lookahead_mm`` (default: all of it, to the target), below the margin
  m = ``margin_sigmas`` x pos_std + ``margin_floor_mm`` (2 sigma + 0.25 mm; pos_std = the
  estimate's sqrt(trace P_pos) of the rear segment, from the EKF's covariance). The needle
  there is the predicted rear track *and* the leading tip's trace, ``lead`` = max l_i -
  min l_i ahead of X_r on the arc of the predicted curvature (p + lead t + lead^2/2 c): the
  rear track alone stops ``lead`` short of the target plane, so a narrow passage in the last
  ``lead`` mm before the target was never looked at (measured: R4-amygdala tilt 12, the
  plan's 0.22 mm passage 5 mm before the target, touched with no replan). The whole
  remaining prediction, not its next 20 mm: a narrow passage of the path is known as soon as
  the needle starts, and the needle's reach only shrinks as it advances (late replans fail
  as "unreachable from this pose"), so the earliest replan has the most room.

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
ramp). The replan's curvature limit is what the needle as estimated can follow with the
margin the loop asks of a plan (CONTRACTS §6: 0.8 k 20 mm): min(the plan's k_max,
``curvature_fraction`` x k_hat x 20 mm) — a path that needs the needle's whole authority
leaves nothing for the feedback (the true k is off by up to +-20 %).

Adopting it (``compare``): the new path is followed only when the closed loop is predicted
to do better on it than on the current path from the switch pose on — less of the margin m
violated along the whole remaining prediction (differences below pos_std do not count),
then a smaller predicted terminal error; otherwise the replan is recorded as not ``ok``
with both predictions in its reason and the current path is kept. A planner's verified
path is not necessarily one the needle can follow (a curvature reversal it cannot slew
through in time).

The scene and the planner's compiled kernels are warmed (:func:`needlenav.planning.warm.warm_up`,
milliseconds after the first time in a process) when the policy is made, outside every
replan's clock: no replan pays kernel loading. A replan's ``ms`` is the whole decision (planning
and the comparison). A failed replan is not an error: it is recorded (``ok`` false, the
reason) and the old path is kept. The replan's seed is a child of the run's seed and the
replan's index.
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
    lookahead_mm: float = math.inf
    margin_sigmas: float = 2.0
    margin_floor_mm: float = 0.25
    step_mm: float = 0.5
    curvature_fraction: float = 0.8
    compare: bool = True
    params: PoseParams = field(default_factory=lambda: REPLAN_PARAMS)


@dataclass(frozen=True)
class Prediction:
    points: np.ndarray        # ndarray(P, 3) the predicted rear track from the current pose
    headings: np.ndarray      # ndarray(P, 3)
    s: np.ndarray             # ndarray(P) arc length from the current pose (mm)
    terminal_error_mm: float
    curvatures: np.ndarray    # ndarray(P, 3) the needle's predicted curvature (mm^-1)


def predict(pose: ControlPose, path: ReferencePath, length_mm: float, kmax: float, step_mm: float = 0.5,
            lead_mm: float = 0.0, curvature: np.ndarray | None = None,
            curvature_rate: float | None = None) -> Prediction:
    """The closed loop's prediction (module docstring) from ``pose`` on ``path``.

    ``lead_mm``: how far the leading tip is ahead of X_r along the centre line; the
    prediction stops when the point that far ahead on the current heading crosses the
    target plane (the stopping rule's point). ``curvature`` ndarray(3) (the needle's
    curvature now, world mm^-1) and ``curvature_rate`` (mm^-1 per mm of insertion, the
    actuators' slew limit through the model): the predicted needle's curvature then follows
    the law's at most that fast instead of at once — a path whose curvature jumps (the
    junction of two arcs) is predicted as the needle will follow it."""
    p, t = pose.position.copy(), pose.heading.copy()
    target, n = path.target, path.end_tangent
    remaining = max(path.length - path.project(p).s, 0.0)
    limit = 1.5 * remaining + 5.0
    slewed = curvature is not None and curvature_rate is not None
    k_now = np.asarray(curvature, float).copy() if slewed else np.zeros(3)
    pts, hds, ss, ks = [p.copy()], [t.copy()], [0.0], []
    s = 0.0

    def rate(p, t):
        P = ControlPose(position=p, rotation=_frame(t), theta=0.0, psi=0.0, k=pose.k, lead_tip=p)
        return desired_curvature(P, path.project(p), length_mm, kmax)

    while s < limit and (p + lead_mm * t - target) @ n < 0:
        if slewed:
            d = rate(p, t) - k_now
            dn = float(np.linalg.norm(d))
            cap = curvature_rate * step_mm
            k_now = k_now + (d if dn <= cap else d * (cap / dn))
            k_now = k_now - (k_now @ t) * t
            c = cm = k_now
        else:
            c = k_now = rate(p, t)
        pm = p + 0.5 * step_mm * t
        tm = t + 0.5 * step_mm * c
        tm /= np.linalg.norm(tm)
        if not slewed:
            cm = rate(pm, tm)
        p = p + step_mm * tm
        t = t + step_mm * cm
        t /= np.linalg.norm(t)
        s += step_mm
        pts.append(p.copy())
        hds.append(t.copy())
        ss.append(s)
        ks.append(k_now.copy())
    ks.append(k_now.copy())   # ks[j]: the curvature the needle leaves point j with (the last: as it arrives)
    end = pts[-1] + lead_mm * hds[-1]
    if len(pts) >= 2:   # the crossing of the target plane, linear between the last two steps
        prev = pts[-2] + lead_mm * hds[-2]
        a, b = float((prev - target) @ n), float((end - target) @ n)
        if a < 0 <= b:
            end = prev + (a / (a - b)) * (end - prev)
    return Prediction(np.array(pts), np.array(hds), np.array(ss), float(np.linalg.norm(end - target)),
                      np.array(ks))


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
        if scene is not None:  # milliseconds once the kernels are loaded and the scene's index built
            from ..planning.warm import warm_up

            warm_up(scene)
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
                 length_mm: float, kmax: float, lead_mm: float, curvature: np.ndarray | None = None,
                 curvature_rate: float | None = None) -> ReplanEvent | None:
        """A :class:`ReplanEvent` when the triggers fire (module docstring), else None.

        ``curvature``, ``curvature_rate``: the needle's curvature now and its slew limit
        (:func:`predict`); None: the prediction's curvature changes at once."""
        st = self.settings
        if depth - self.last_check < st.check_every_mm or depth - self.last_replan < st.min_interval_mm:
            return None
        self.last_check = depth
        proj = path.project(pose.position)
        if path.length - proj.s < st.min_remaining_mm:
            return None
        pred = predict(pose, path, length_mm, kmax, st.step_mm, lead_mm, curvature, curvature_rate)
        m = self.margin(pos_std_mm)
        trigger = ""
        if pred.terminal_error_mm > st.error_threshold_mm:
            trigger = f"predicted terminal error {pred.terminal_error_mm:.2f} mm > {st.error_threshold_mm:g} mm"
        else:
            clear = self._clearance(pred, lead_mm, st.lookahead_mm)
            if clear < m:
                trigger = f"predicted clearance {clear:.2f} mm < margin {m:.2f} mm"
        if not trigger:
            return None
        self.last_replan = depth
        i = int(np.searchsorted(pred.s, st.latency_mm))
        i = min(i, len(pred.s) - 1)
        tip, heading = pred.points[i], pred.headings[i]
        kmax_plan = min(self.kmax, st.curvature_fraction * float(kmax))
        t0 = time.perf_counter()
        event = self._plan(t, depth, tip, heading, m, trigger, pred.terminal_error_mm, kmax_plan)
        if event.ok and st.compare:
            event = self._compare(event, pred, i, pose, length_mm, kmax, lead_mm, curvature_rate, m, t0)
        self.count += 1
        return event

    def _clearance(self, pred: Prediction, lead_mm: float, within_mm: float = math.inf) -> float:
        """The exact surface clearance (mm) of the needle a prediction sweeps over its first
        ``within_mm``: the rear track and the leading tip's trace, ``lead_mm`` ahead of it on
        the arc of the predicted curvature (p + l t + l^2/2 c)."""
        near = pred.s <= within_mm
        if not near.any():
            return math.inf
        tips = pred.points[near] + lead_mm * pred.headings[near] + 0.5 * lead_mm ** 2 * pred.curvatures[near]
        ahead = np.concatenate([pred.points[near], tips])
        return float(np.min(self.scene.surface_clearance(ahead, self.radius)))

    def _compare(self, event: ReplanEvent, old: Prediction, i: int, pose: ControlPose, length_mm: float,
                 kmax: float, lead_mm: float, curvature_rate: float | None, m: float, t0: float) -> ReplanEvent:
        """Follow the new path only when the closed loop is predicted to do better on it
        than on the current one, from the switch pose on: less of the margin m violated
        (clearance of the whole remaining prediction), then a smaller terminal error."""
        new_path = ReferencePath.from_candidate(event.points, event.curve)
        start = dataclasses.replace(pose, position=old.points[i], motion=old.headings[i],
                                    rotation=_frame(old.headings[i]), twist_curvature=None)
        k0 = old.curvatures[i] if curvature_rate is not None else None
        new = predict(start, new_path, length_mm, kmax, self.settings.step_mm, lead_mm, k0, curvature_rate)
        rest = dataclasses.replace(old, points=old.points[i:], headings=old.headings[i:], s=old.s[i:] - old.s[i],
                                   curvatures=old.curvatures[i:])
        v_old = max(0.0, m - self._clearance(rest, lead_mm))
        v_new = max(0.0, m - self._clearance(new, lead_mm))
        tol = 0.5 * (m - self.settings.margin_floor_mm)   # pos_std: differences the estimate cannot tell apart
        better = v_new < v_old - tol or (v_new <= v_old + tol and new.terminal_error_mm < old.terminal_error_mm)
        ms = 1000.0 * (time.perf_counter() - t0)   # the whole decision: the replan and the comparison
        if better:
            return dataclasses.replace(event, ms=ms)
        why = (f"kept the current path: on the new one the loop is predicted to end {new.terminal_error_mm:.2f} mm "
               f"off (now {old.terminal_error_mm:.2f}) with {v_new:.2f} mm of the margin violated (now {v_old:.2f})")
        return dataclasses.replace(event, ms=ms, ok=False, reason=why, points=None, curve=None, length_mm=None)

    def _plan(self, t, depth, tip, heading, m, trigger, err, kmax_plan) -> ReplanEvent:
        from ..planning.from_pose import solve_pose

        seed = int(np.random.SeedSequence([self.seed, 0x4E9, self.count]).generate_state(1)[0])
        t0 = time.perf_counter()
        points = curve = None
        length = None
        try:
            try:
                needle = NeedleSpec(kmax_per_mm=kmax_plan, diameter_mm=2.0 * (self.radius + m))
                res = solve_pose(self.scene, tip, heading, self.target, needle, params=self.settings.params,
                                 seed=seed)
                retry = res.info.get("failure_kind") == "bad tip"
            except BadInputError:
                retry = True
            if retry:   # the target (or the tip) closer than m to an obstacle: the true radius, margin in the search
                needle = NeedleSpec(kmax_per_mm=kmax_plan, diameter_mm=2.0 * self.radius)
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
