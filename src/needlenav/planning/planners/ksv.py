"""The KSV planner (thesis chapter 3): KSV-confined RRT* raw paths -> EOP NURBS -> best by F_cost.

For one entry point (:meth:`KSVPlanner.plan`):

1. search region: the kinematic search volume (:mod:`..search_volume`); when
   |TP - EP| >= sqrt(8) r it does not exist and the planner uses an ellipsoid with foci
   EP, TP and minor semi-axis ``fallback_semi_minor_mm`` (recorded in ``info``);
2. raw paths: RRT* over the region's free 1.3 mm grid points (:mod:`..rrt_star`);
3. EOP on every raw path, shortest first (:mod:`..eop`); an attempt whose
   ``give_up_after`` (5) shortest raw paths in a row give no feasible NURBS is abandoned
   (consecutive raw paths differ by a vertex or two); each raw path's feasible individuals are
   resampled every ``output_spacing_mm`` along the curve and *verified*
   (:func:`..verify.verify_path`, 0.1 mm, CONTRACTS §2) — the first that passes is that
   raw path's candidate;
4. the candidate with the lowest F_cost (:mod:`..metrics`) is the entry point's path.

Safety margin (our d_safe): the raw-path search keeps surface clearance >=
``search_margin_mm`` (1 mm) and the EOP >= ``eop_margin_mm`` (0.5 mm), both ramping
up from 0 at EP and TP with slope ``margin_slope`` (see ``FreeSpace``). The wider search
margin leaves room for the NURBS to cut the raw path's corners. If an attempt yields no
verified path, the planner retries (in order): the same region without margins, then —
when ``widen_on_failure`` — the free constant-curvature arcs from EP to TP (any
plane, k <= 0.95 k_max: :func:`arc_raw_paths`, the paths of a needle inserted at an angle
to the axis, which the KSV leaves out) as raw paths, then free curvature-bounded cubic
C- and S-curves (:func:`bezier_raw_paths`), then the fallback ellipsoid, each with and
without margins. The attempt
that succeeded is in ``PathResult.info["attempt"]``; the KSV then has only narrowed the
first search, as the issue asks, and correctness still comes from verification.

The straight chord (ours, not the thesis's): when the straight segment EP -> TP verifies
(CONTRACTS §2, margin 0), it is a candidate of its own — the degree-1 NURBS through EP and
TP, whose curvature is exactly 0 (a NURBS fitted to a raw path keeps a little curvature and
loses F_cost to the line it approximates); ``info["attempt"]`` is then ``"straight chord"``.
When the chord also keeps the raw-path search's safety margin d_safe (checked every
0.1 mm), it is returned at once: the KSV attempts minimise length and curvature in a
volume about the chord that then contains it, and gain clearance only where the margin
pushes them off it. Measured before this rule, on the 10 demo areas (200 entry points,
seed 0): the chord verified at 105 points, kept the margin at 63, and the KSV's path was
never cheaper than the chord by more than 3e-8 in F_cost at any of the 105 (at 5, by
rounding: its NURBS is the chord), while the search cost ~0.6 s per point. When the chord
is free only without the margin, the KSV attempts (with and without margin) still run and
the cheaper by F_cost wins, since there the margin pushes their paths off the obstacle the
chord grazes, which may buy clearance worth more than the length. The wider fallbacks run
only when neither exists, since the chord already is a feasible path.

:class:`KSVThesisPlanner` (``ksv-thesis``) is the thesis's planner alone: Fig. 3.2's volume
with and without margin, no chord, no fallback (and no path when |TP - EP| >= sqrt(8) r,
where Fig. 3.2 cannot be drawn; the thesis notes that this needs |TP - EP| > 202 mm).

The pose fallback (ours): when every attempt fails, the entry point is planned *from a
pose* (:class:`..pose_planner.PosePlanner`: single arc, two-arc C/S curves, a pose-rooted
tree + EOP) with ``pose_headings`` headings drawn uniformly by solid angle in the cone
about EP -> TP of half-angle alpha, sin alpha = min(1, k_max |TP - EP| / 2) — the thesis's
tilted insertion (theta of Fig. 3.2) restricted to the headings from which the target is
not in the pose's dead zone (:mod:`..reachability`: beyond alpha the single arc to TP
needs k > k_max, so TP lies inside the horn torus) — tried closest to the axis first; the
first heading that yields a verified path wins (``info["attempt"]`` "pose fallback (heading
N deg from EP->TP)"), which is how entry points on sulcal rims, where every curve through
the KSV grazes the rim, are recovered.

Timing: ``raw_paths``/``optimisation`` sum over every attempt; ``raw_paths_first_attempt``
is the raw-path search of the first attempt alone (what Table 3.3 times);
``first_verified`` is the time from the call to the first verified path in hand (the
chord, or the first raw path's first verified NURBS), what an anytime user waits for.

First path (``KSVParams(first_path=True)``): the same attempts, stopped at the first
verified path, for an anytime caller and for the time-to-first-path comparison with
planners that return their first feasible path (OMPL's, the UNC steerable-needle planner).
The chord is returned whenever it verifies; the closed-form arcs (milliseconds) come
before the KSV and are verified as they are (each is an exact NURBS of constant curvature
<= 0.95 k_max); in a search attempt the RRT* stops at its first raw path (sol_1) and the
EOP at its first feasible individual (``EOPParams.first_feasible``). The path is feasible
and verified but not optimised (sol_1 is the longest raw path of a run).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from enum import Enum

import numpy as np

from ...errors import NoFeasiblePathError
from ...geometry import polyline
from ...geometry.frames import chord_frame
from ...geometry.nurbs import NurbsCurve
from ..eop import EOPParams, optimise_raw_path_all
from ..metrics import CostWeights, path_metrics
from ..pose_planner import PoseParams, PosePlanner
from ..problem import PathResult, PlanningProblem
from ..reachability import reachable_cone_half_angle, sample_cone_heading
from ..rrt_star import GridSampler, RRTStarParams, grow_raw_paths
from ..search_volume import EllipsoidRegion, KinematicSearchVolume
from ..validity import FreeSpace
from ..verify import verify_path


@dataclass(frozen=True)
class KSVParams:
    rrt: RRTStarParams = field(default_factory=RRTStarParams)
    eop: EOPParams = field(default_factory=EOPParams)
    cost: CostWeights = field(default_factory=CostWeights)
    search_margin_mm: float = 1.0
    eop_margin_mm: float = 0.5
    margin_slope: float = 0.2
    fallback_margin_mm: float = 0.05  # the "no margin" retry keeps a hair of slack for the 0.1 mm check
    output_spacing_mm: float = 0.25
    widen_on_failure: bool = True
    fallback_semi_minor_mm: float = 25.0
    optimise_last: int | None = None  # EOP on the N shortest raw paths only (None: all, as the thesis)
    give_up_after: int = 5  # consecutive raw paths without a feasible NURBS before an attempt is abandoned
    pose_headings: int = 8  # headings of the pose fallback (0: no pose fallback)
    first_path: bool = False  # stop at the first verified path (module docstring)


class RawPathFamily(Enum):
    """Closed-form raw paths tried instead of a search region (the value names them in reasons)."""

    ARCS = "arcs"  # constant-curvature arcs in any plane through EP and TP: arc_raw_paths
    BEZIERS = "cubic curves"  # cubic Bezier C- and S-curves: bezier_raw_paths


@dataclass(frozen=True)
class _Attempt:
    region: object  # a search region (contains, bounds, describe), or a RawPathFamily
    search_margin: float
    eop_margin: float
    label: str


def arc_raw_paths(problem: PlanningProblem, free: FreeSpace, kmax_fraction: float = 0.95, n_curvatures: int = 8,
                  n_planes: int = 36, keep: int = 3) -> list[tuple[np.ndarray, np.ndarray]]:
    """Free constant-curvature arcs EP -> TP as exact cubic NURBS: [(control points (4,3), weights (4))].

    The family: curvatures k = kmax_fraction * k_max * j / n_curvatures (j = 1..n) in
    ``n_planes`` planes through the chord. An arc is kept when its points, 0.5 mm apart,
    are free for ``free`` (margin included); the ``keep`` kept arcs with the smallest
    curvature (shortest), ties broken by clearance, are returned. Each is the exact
    rational cubic of the arc: the rational quadratic Bezier (P0, tangent intersection
    P1, P2; weights 1, cos h, 1 for half-angle h, NURBS Book eq. 7.33) elevated to degree
    3 (eq. 5.36 in homogeneous coordinates: Q1 = (P0 + 2 cos h P1)/(1 + 2 cos h), weight
    (1 + 2 cos h)/3; Q2 symmetric), so the EOP starts from a feasible individual.
    These are the single-arc paths of a needle inserted at an angle to the EP->TP axis;
    the thesis's KSV, drawn for an insertion along the axis, leaves them out (its radial
    extent at D = 78 mm is 7.6 mm, a k_max arc bulges 11.5 mm).
    """
    entry, target = np.asarray(problem.entry, float), np.asarray(problem.target, float)
    u, a, b, L = chord_frame(entry, target, helper="z")
    kmax = problem.needle.kmax_per_mm * kmax_fraction
    found = []
    for j in range(1, n_curvatures + 1):
        k = kmax * j / n_curvatures
        R = 1.0 / k
        if L > 2 * R:
            continue
        half = np.arcsin(L / (2 * R))
        theta = np.linspace(-half, half, int(np.ceil(2 * half * R / 0.5)) + 1)
        phis = np.arange(n_planes) * 2 * np.pi / n_planes
        n = np.cos(phis)[:, None] * a + np.sin(phis)[:, None] * b  # (planes, 3)
        centre = entry + (target - entry) / 2 - n * R * np.cos(half)
        pts = centre[:, None, :] + R * (np.cos(theta)[None, :, None] * n[:, None, :]
                                        + np.sin(theta)[None, :, None] * u)
        ok = free.rows_free(pts)
        c = np.cos(half)
        for i in np.flatnonzero(ok):
            sc = problem.scene.surface_clearance(pts[i], problem.needle.radius_mm)
            apex = centre[i] + (R / c) * n[i]  # where the end tangents meet
            wq = (1.0 + 2.0 * c) / 3.0
            q1 = (entry + 2.0 * c * apex) / (1.0 + 2.0 * c)
            q2 = (target + 2.0 * c * apex) / (1.0 + 2.0 * c)
            found.append((k, -float(sc.min()), np.stack([entry, q1, q2, target]), np.array([1.0, wq, wq, 1.0])))
        if len(found) >= keep:
            break
    found.sort(key=lambda f: (f[0], f[1]))
    return [(f[2], f[3]) for f in found[:keep]]


def bezier_raw_paths(problem: PlanningProblem, free: FreeSpace, angles_deg=(5, 10, 20, 30),
                     n_azimuths: int = 8, handle: float = 1.0 / 3.0, curvature_margin: float = 0.95,
                     keep: int = 3) -> list[tuple[np.ndarray, np.ndarray]]:
    """Free, curvature-bounded cubic Beziers EP -> TP (C-curves and S-curves): [(control points (4,3), ones(4))].

    Control points EP, EP + h D t0, TP - h D t1, TP (h = ``handle``, D = |TP - EP|) with
    the end tangents t0, t1 on cones of half-angle ``angles_deg`` about the chord, in
    ``n_azimuths`` directions each (every pair: C- and S-shaped curves). A curve is kept
    when its points (0.5 mm apart) are free for ``free`` and its true curvature stays
    below ``curvature_margin`` k_max; the ``keep`` shortest are returned. A polynomial
    cubic is a NURBS of unit weights, so the EOP starts from a feasible individual.
    """
    entry, target = np.asarray(problem.entry, float), np.asarray(problem.target, float)
    u, a, b, L = chord_frame(entry, target, helper="z")
    dirs = [u]
    for ang in np.radians(angles_deg):
        for phi in np.arange(n_azimuths) * 2 * np.pi / n_azimuths:
            dirs.append(np.cos(ang) * u + np.sin(ang) * (np.cos(phi) * a + np.sin(phi) * b))
    dirs = np.array(dirs)  # (M, 3)
    m = len(dirs)
    i0, i1 = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
    i0, i1 = i0.ravel(), i1.ravel()
    P1 = entry + handle * L * dirs[i0]
    P2 = target - handle * L * dirs[i1]
    S = int(np.ceil(L * 1.3 / 0.5)) + 1
    t = np.linspace(0.0, 1.0, S)[None, :, None]
    P0, P3 = entry[None, None, :], target[None, None, :]
    Q1, Q2 = P1[:, None, :], P2[:, None, :]
    pts = (1 - t) ** 3 * P0 + 3 * (1 - t) ** 2 * t * Q1 + 3 * (1 - t) * t**2 * Q2 + t**3 * P3
    d1 = 3 * (1 - t) ** 2 * (Q1 - P0) + 6 * (1 - t) * t * (Q2 - Q1) + 3 * t**2 * (P3 - Q2)
    d2 = 6 * (1 - t) * (Q2 - 2 * Q1 + P0) + 6 * t * (P3 - 2 * Q2 + Q1)
    speed = np.linalg.norm(d1, axis=-1)
    kappa = np.linalg.norm(np.cross(d1, d2), axis=-1) / np.maximum(speed, 1e-12) ** 3
    ok = kappa.max(axis=1) <= curvature_margin * problem.needle.kmax_per_mm
    idx = np.flatnonzero(ok)
    if len(idx):
        idx = idx[free.rows_free(pts[idx])]
    lengths = polyline.length(pts[idx])
    order = idx[np.argsort(lengths, kind="stable")][:keep]
    return [(np.stack([entry, P1[i], P2[i], target]), np.ones(4)) for i in order]


_FAMILIES = {RawPathFamily.ARCS: arc_raw_paths, RawPathFamily.BEZIERS: bezier_raw_paths}
_FAMILY_TEXT = {RawPathFamily.ARCS: "constant-curvature arcs in any plane through entry and target",
                RawPathFamily.BEZIERS: "cubic Bezier C- and S-curves between tangent cones at entry and target"}


class KSVPlanner:
    """Planner protocol (planning.problem.Planner): ``plan(problem, rng) -> PathResult``."""

    name = "ksv"
    curvature_bounded = True

    def __init__(self, params: KSVParams | None = None, **overrides):
        params = params or KSVParams()
        self.params = replace(params, **overrides) if overrides else params

    def attempts(self, problem: PlanningProblem) -> list[_Attempt]:
        p = self.params
        entry, target = np.asarray(problem.entry, float), np.asarray(problem.target, float)
        ksv = KinematicSearchVolume.build(entry, target, problem.needle.kmax_per_mm)
        ellipsoid = EllipsoidRegion(entry, target, p.fallback_semi_minor_mm)
        arcs, curves = RawPathFamily.ARCS, RawPathFamily.BEZIERS
        high, low = (p.search_margin_mm, p.eop_margin_mm), (p.fallback_margin_mm, p.fallback_margin_mm)
        if ksv is None:
            label = "ellipsoid (|TP - EP| >= sqrt(8)/k_max: no kinematic search volume)"
            return [_Attempt(ellipsoid, *high, label),
                    _Attempt(ellipsoid, *low, label + ", no margin"),
                    _Attempt(arcs, *high, "free-heading arcs after ellipsoid failure"),
                    _Attempt(arcs, *low, "free-heading arcs after ellipsoid failure, no margin")]
        out = [_Attempt(ksv, *high, "ksv"),
               _Attempt(ksv, *low, "ksv, no margin")]
        if p.widen_on_failure:
            out += [_Attempt(arcs, *high, "free-heading arcs after ksv failure"),
                    _Attempt(arcs, *low, "free-heading arcs after ksv failure, no margin"),
                    _Attempt(curves, *high, "cubic C/S-curves after ksv failure"),
                    _Attempt(curves, *low, "cubic C/S-curves after ksv failure, no margin"),
                    _Attempt(ellipsoid, *high, "ellipsoid after ksv failure"),
                    _Attempt(ellipsoid, *low, "ellipsoid after ksv failure, no margin")]
        return out

    offers_chord = True  # the straight chord as a candidate (module docstring)
    offers_pose_fallback = True  # plan from the entry pose when every attempt fails (module docstring)
    n_ksv_attempts = 2  # the KSV with and without margin: the attempts a chord without the margin competes with

    def _chord_keeps_margin(self, problem: PlanningProblem) -> bool:
        """The chord keeps the raw-path search's d_safe (every 0.1 mm): then it is returned at once."""
        p = self.params
        points = polyline.densify(np.stack([problem.entry, problem.target]), 0.1)
        return bool(FreeSpace(problem, p.search_margin_mm, p.margin_slope).points_free(points).all())

    def plan(self, problem: PlanningProblem, rng) -> PathResult:
        rng = np.random.default_rng(rng)
        t0, c0 = time.perf_counter(), time.process_time()
        # wall seconds per stage, and CPU seconds (which a busy shared machine does not inflate)
        timing = {"raw_paths": 0.0, "optimisation": 0.0, "cpu_raw_paths": 0.0, "cpu_optimisation": 0.0}
        chord = self.straight_chord(problem) if self.offers_chord else None
        if chord is not None:
            timing["first_verified"] = time.perf_counter() - t0
            if self.params.first_path or self._chord_keeps_margin(problem):
                # no search ran: no stage times (Table 3.3 must not read a 0 s search)
                return self._finish(chord, [], {"first_verified": timing["first_verified"]}, t0, c0)
        reasons = []
        attempts = self.attempts(problem)
        if self.params.first_path:  # the closed-form arcs take milliseconds: a first path is likeliest there
            attempts.sort(key=lambda a: a.region is not RawPathFamily.ARCS)
        for i, attempt in enumerate(attempts):
            if chord is not None and i >= self.n_ksv_attempts:
                break
            result, why = self._try(problem, attempt, rng, timing, t0)
            if i == 0:
                timing["raw_paths_first_attempt"] = timing["raw_paths"]
            if result is not None:
                if chord is not None and chord.info["cost"] <= result.info["cost"]:
                    chord.info["ksv_attempt_cost"] = result.info["cost"]
                    result = chord
                return self._finish(result, reasons, timing, t0, c0)
            reasons.append(f"{attempt.label}: {why}")
        if chord is not None:
            return self._finish(chord, reasons, timing, t0, c0)
        if self.offers_pose_fallback and self.params.pose_headings > 0:
            result, why = self._pose_fallback(problem, rng)
            if result is not None:
                timing["first_verified"] = time.perf_counter() - t0
                return self._finish(result, reasons, timing, t0, c0)
            reasons.append(f"pose fallback: {why}")
        raise NoFeasiblePathError("; ".join(reasons))

    def _pose_fallback(self, problem: PlanningProblem, rng) -> tuple[PathResult | None, str]:
        """Plan from the entry point with headings in the reachable cone (module docstring)."""
        p = self.params
        entry, target = np.asarray(problem.entry, float), np.asarray(problem.target, float)
        kmax = problem.needle.kmax_per_mm
        axis = (target - entry) / np.linalg.norm(target - entry)
        headings = [sample_cone_heading(entry, target, kmax, rng) for _ in range(p.pose_headings)]
        headings.sort(key=lambda h: -float(h @ axis))  # closest to the axis first
        planner = PosePlanner(PoseParams(cost=p.cost))
        for h in headings:
            t = np.arccos(np.clip(float(h @ axis), -1.0, 1.0))
            best = planner.solve(problem, h, rng.spawn(1)[0]).best
            if best is not None:
                info = {"attempt": f"pose fallback (heading {np.degrees(t):.1f} deg from EP->TP)",
                        "cost": best.metrics["cost"], "pose_stage": best.stage, "heading": h.tolist()}
                return PathResult(points=best.points, curve=best.curve, timing_s={}, info=info), ""
        alpha = reachable_cone_half_angle(entry, target, kmax)
        return None, (f"no verified path from {p.pose_headings} headings within {np.degrees(alpha):.1f} deg "
                      "of EP->TP")

    @staticmethod
    def _finish(result: PathResult, reasons, timing, t0, c0) -> PathResult:
        timing["total"] = time.perf_counter() - t0
        timing["cpu_total"] = time.process_time() - c0
        result.timing_s.update(timing)
        if reasons:
            result.info["earlier_attempts"] = reasons
        return result

    def _verified_points(self, problem: PlanningProblem, curve) -> np.ndarray | None:
        """The curve's output points (``output_spacing_mm`` apart, ends exactly EP and TP) when
        they pass :func:`..verify.verify_path`, else None."""
        points = curve.resample(self.params.output_spacing_mm)
        points[0], points[-1] = problem.entry, problem.target
        return points if verify_path(problem, points, curve).ok else None

    def straight_chord(self, problem: PlanningProblem) -> PathResult | None:
        """The segment EP -> TP as a degree-1 NURBS (curvature exactly 0) when it verifies, else None."""
        entry, target = np.asarray(problem.entry, float), np.asarray(problem.target, float)
        curve = NurbsCurve.clamped(np.stack([entry, target]), degree=1)
        points = self._verified_points(problem, curve)
        if points is None:
            return None
        m = path_metrics(problem, points, curve, self.params.cost)
        return PathResult(points=points, curve=curve, timing_s={},
                          info={"attempt": "straight chord", "cost": m["cost"]})

    def _try(self, problem, attempt: _Attempt, rng, timing, t_start) -> tuple[PathResult | None, str]:
        p = self.params
        eop = replace(p.eop, first_feasible=True) if p.first_path else p.eop
        search_free = FreeSpace(problem, attempt.search_margin, p.margin_slope)
        eop_free = FreeSpace(problem, attempt.eop_margin, p.margin_slope)
        t, c = time.perf_counter(), time.process_time()
        family = attempt.region if isinstance(attempt.region, RawPathFamily) else None
        if family is not None:
            raws = _FAMILIES[family](problem, search_free)[::-1]  # the loop below takes the last first
            n_grid = 0
            region_text = _FAMILY_TEXT[family]
        else:
            sampler = GridSampler(problem, attempt.region, search_free, p.rrt.grid_spacing_mm)
            n_grid = sampler.size
            raws = grow_raw_paths(problem, sampler, rng.spawn(1)[0], p.rrt, search_free,
                                  max_solutions=1 if p.first_path else None)
            region_text = attempt.region.describe()
        timing["raw_paths"] += time.perf_counter() - t
        timing["cpu_raw_paths"] += time.process_time() - c
        if not raws:
            if family is not None:
                return None, f"no free {family.value}"
            return None, f"no raw path ({n_grid} free grid samples)"
        if p.first_path and family is not None:  # each is already a curvature-bounded NURBS: verify it as it is
            return self._first_closed_form(problem, raws[::-1], attempt, timing, t_start)
        # shortest raw path first; consecutive raw paths differ little, so after
        # `give_up_after` EOP failures in a row the attempt is abandoned
        chosen = raws[::-1] if p.optimise_last is None else raws[::-1][:p.optimise_last]
        t, c = time.perf_counter(), time.process_time()
        best, best_cost, n_feasible, n_rejected, streak = None, np.inf, 0, 0, 0
        for raw, child in zip(chosen, rng.spawn(len(chosen))):
            if p.give_up_after and streak >= p.give_up_after:
                break
            raw, w_init = raw if isinstance(raw, tuple) else (raw, None)
            res = optimise_raw_path_all(problem, raw, child, eop, eop_free, initial_weights=w_init)
            n_feasible += bool(res.curves)
            streak = 0 if res.curves else streak + 1
            for curve in res.curves:
                points = self._verified_points(problem, curve)
                if points is None:
                    n_rejected += 1
                    continue
                timing.setdefault("first_verified", time.perf_counter() - t_start)
                m = path_metrics(problem, points, curve, p.cost)
                if m["cost"] < best_cost:
                    best, best_cost = (points, curve, m, len(raw)), m["cost"]
                break
            if p.first_path and best is not None:
                break
        timing["optimisation"] += time.perf_counter() - t
        timing["cpu_optimisation"] += time.process_time() - c
        if best is None:
            return None, (f"{len(raws)} raw paths, {n_feasible} with a feasible NURBS, "
                          f"{n_rejected} rejected by verification")
        points, curve, m, n_vertices = best
        info = {"attempt": attempt.label, "cost": m["cost"], "search_volume": region_text, "raw_paths": len(raws),
                "optimised": len(chosen), "free_grid_samples": n_grid, "raw_path_vertices": n_vertices,
                "rejected_by_verification": n_rejected}
        return PathResult(points=points, curve=curve, timing_s={}, info=info), ""

    def _first_closed_form(self, problem, raws, attempt, timing, t_start) -> tuple[PathResult | None, str]:
        """First-path mode: the first closed-form curve (control points, weights) that verifies."""
        p = self.params
        for ctrl, weights in raws:
            curve = NurbsCurve.clamped(ctrl, weights, degree=3)
            points = self._verified_points(problem, curve)
            if points is not None:
                timing.setdefault("first_verified", time.perf_counter() - t_start)
                m = path_metrics(problem, points, curve, p.cost)
                return PathResult(points=points, curve=curve, timing_s={},
                                  info={"attempt": attempt.label, "cost": m["cost"]}), ""
        return None, f"{len(raws)} {attempt.region.value}, none verified"


class KSVThesisPlanner(KSVPlanner):
    """``ksv-thesis``: Fig. 3.2's volume, with and without margin, and nothing else (module docstring)."""

    name = "ksv-thesis"
    offers_chord = False
    offers_pose_fallback = False

    def attempts(self, problem: PlanningProblem) -> list[_Attempt]:
        p = self.params
        entry, target = np.asarray(problem.entry, float), np.asarray(problem.target, float)
        ksv = KinematicSearchVolume.build(entry, target, problem.needle.kmax_per_mm)
        if ksv is None:
            raise NoFeasiblePathError("ksv-thesis: |TP - EP| >= sqrt(8)/k_max, Fig. 3.2's search volume does not exist")
        return [_Attempt(ksv, p.search_margin_mm, p.eop_margin_mm, "ksv"),
                _Attempt(ksv, p.fallback_margin_mm, p.fallback_margin_mm, "ksv, no margin")]
