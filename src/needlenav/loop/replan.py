"""When and how the ``replan`` strategy replans (CONTRACTS §6): a policy on the estimate only.

What it looks at
----------------
The controller's own prediction (:mod:`.predictive`): at every solve (every 0.5 mm) the
receding-horizon controller predicts the leading tip, under the offsets it has chosen, to the target plane
— the nominal model with the torsion law, k_hat, the slew limit, and (this strategy knows
the scene) a penalty on every predicted point whose clearance falls short of the margin.
When even the best offsets on the current path are predicted to fail, the path is what
must change. At most every ``check_every_mm`` of commanded insertion the policy reads that
prediction and replans when either

* the predicted target error (the predicted leading tip where it crosses the target plane,
  against the target) exceeds ``error_threshold_mm`` (1.5 mm), or the prediction does not
  reach the target plane within its horizon;
* the exact surface clearance (CONTRACTS §2, :meth:`Scene.surface_clearance`) of the
  predicted track falls short of the margin m = ``margin_sigmas`` x pos_std +
  ``margin_floor_mm`` (2 sigma + 0.25 mm; pos_std = the estimate's sqrt(trace P_pos) of the
  rear segment, from the EKF's covariance) — relaxed to half the distance to the target
  within twice the margin of it (a target may lie closer than m to an obstacle; the
  controller's penalty uses the same ramp);

and at most one replan per ``min_interval_mm`` (10 mm) of insertion; none when less than
``min_remaining_mm`` (10 mm) of path remains before the leading tip (too short to correct
anything).

Replanning
----------
:func:`needlenav.planning.from_pose.solve_pose` (``ksv``, no wall-clock budget: deterministic
per seed; its iteration budget is :data:`REPLAN_PARAMS`) from the predicted leading tip
``latency_mm`` (1 mm) of insertion ahead, along its predicted tangent there — the
replan is assumed to take that much insertion (a fixed, documented latency; its measured
milliseconds are reported, not simulated) and the needle keeps following the old path
meanwhile — to the original target, with the clearance margin m: the path is planned for a
needle of radius r_n + m (so the verified path keeps m from every obstacle). A target (or
a tip) closer than m to an obstacle cannot be planned with that radius; the planner is then
run with the true radius and its search margin raised to max(1 mm, m). The replan's
curvature limit is what the needle as estimated can follow with the margin the loop asks of
a plan (CONTRACTS §6: 0.8 k 20 mm): min(the plan's k_max, ``curvature_fraction`` x k_hat x
20 mm).

Adopting it (``compare``): the controller solves its horizon on the new path from the
current state; the new path is followed only when that prediction's outcome — its target
and obstacle terms, :attr:`HorizonPrediction.outcome_cost` — is smaller than the current
path's; otherwise the replan is recorded as not ``ok`` with both predictions in its reason.
A planner's verified path is not necessarily one the needle can follow.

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
from typing import Callable

import numpy as np

from ..errors import BadInputError
from ..planning.pose_planner import PoseParams
from ..planning.problem import NeedleSpec
from ..planning.rrt_star import RRTStarParams
from .path import ReferencePath
from .predictive import HorizonPrediction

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
    margin_sigmas: float = 2.0
    margin_floor_mm: float = 0.25
    curvature_fraction: float = 0.8
    compare: bool = True
    params: PoseParams = field(default_factory=lambda: REPLAN_PARAMS)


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
             "trigger": self.trigger,
             # inf when the prediction did not reach the target plane: JSON has no infinity
             "predicted_error_mm": float(self.predicted_error_mm) if math.isfinite(self.predicted_error_mm) else None,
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

    def consider(self, t: float, depth: float, path: ReferencePath, pred: HorizonPrediction, remaining_mm: float,
                 pos_std_mm: float, kmax: float,
                 evaluate: Callable[[ReferencePath], HorizonPrediction | None]) -> ReplanEvent | None:
        """A :class:`ReplanEvent` when the triggers fire (module docstring), else None.

        ``path``, ``pred``: the current path and the controller's prediction on it (world track);
        ``remaining_mm``: the path left before the leading tip; ``kmax``: k_hat x 20 mm;
        ``evaluate(path)``: the controller's prediction on another path from the same state."""
        st = self.settings
        if depth - self.last_check < st.check_every_mm or depth - self.last_replan < st.min_interval_mm:
            return None
        self.last_check = depth
        if remaining_mm < st.min_remaining_mm or len(pred.track) < 2:
            return None
        m = self.margin(pos_std_mm)
        trigger = ""
        if pred.terminal_error_mm > st.error_threshold_mm:
            trigger = (f"predicted terminal error {pred.terminal_error_mm:.2f} mm > {st.error_threshold_mm:g} mm"
                       if pred.reached else "the prediction does not reach the target plane")
        else:
            short = self.shortfall(pred.track, m)
            if short > 0.0:
                trigger = f"predicted clearance {m - short:.2f} mm < margin {m:.2f} mm"
        if not trigger:
            return None
        self.last_replan = depth
        # the leading tip after latency_mm of insertion (the prediction's steps are of the rear's depth)
        i = int(np.clip(round(st.latency_mm / pred.step_mm) - 1, 0, len(pred.track) - 1))
        tip, heading = pred.track[i], pred.heading[i] / np.linalg.norm(pred.heading[i])
        kmax_plan = min(self.kmax, st.curvature_fraction * float(kmax))
        t0 = time.perf_counter()
        event = self._plan(t, depth, tip, heading, m, trigger, pred.terminal_error_mm, kmax_plan)
        if event.ok and st.compare:
            new = evaluate(ReferencePath.from_candidate(event.points, event.curve))
            old = evaluate(path) or pred   # the same state for both (the row's command is already out)
            ms = 1000.0 * (time.perf_counter() - t0)   # the whole decision: the replan and the comparison
            if new is None or new.outcome_cost >= old.outcome_cost:
                why = ("kept the current path: on the new one the controller predicts "
                       + (f"{new.terminal_error_mm:.2f} mm off the target, obstacle term {new.obstacle_cost:.3g}"
                          if new is not None else "nothing") +
                       f" (now {old.terminal_error_mm:.2f} mm, {old.obstacle_cost:.3g})")
                event = dataclasses.replace(event, ms=ms, ok=False, reason=why, points=None, curve=None,
                                            length_mm=None)
            else:
                event = dataclasses.replace(event, ms=ms)
        self.count += 1
        return event

    def shortfall(self, track: np.ndarray, margin_mm: float) -> float:
        """How far (mm) the exact surface clearance of ``track`` ndarray(n, 3) falls short of the
        margin, relaxed to half the distance to the target near it; 0 when it keeps it."""
        clear = self.scene.surface_clearance(track, self.radius)
        need = np.minimum(margin_mm, 0.5 * np.linalg.norm(track - self.target, axis=1))
        return float(max(0.0, np.max(need - clear)))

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
