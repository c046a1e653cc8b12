"""The pose planner (``--planner ksv`` with ``--tip``): anytime stages from the cheapest raw path to a tree.

Given a :class:`~.problem.PlanningProblem` whose entry is the tip and a unit heading h,
:meth:`PosePlanner.solve` runs, in order (each stage stops at the deadline, when one is
given):

A. **single arc**: the arc tangent to h through TP (:func:`.pose_arcs.arc_to`), when its
   curvature is <= k_max and it turns <= 90 degrees; verified directly (exact clearance),
   so a free single arc is always found (well under a millisecond of geometry);
B. **two arcs** (:func:`.pose_arcs.two_arc_candidates`): a coarse grid of first-arc plane
   (``azimuths``), curvature and length, completed by the single arc to TP; every
   candidate sampled every ``coarse_step_mm`` and tested with the searches' free test
   (:class:`~.validity.FreeSpace`, margin d_safe = ``search_margin_mm`` ramped with
   ``margin_slope`` from tip and target; then ``fallback_margin_mm``) and for t.h >= 0
   (the thesis's 90-degree assumption, so that the paths stay in the reachable set
   that certifies the dead zones, :mod:`.reachability`); the free ones are ranked by an
   estimate of F_cost (the search clearance field on the samples) and verified densely
   best first until ``verify_best`` pass;
C. **two arcs, fine grid** (only when A and B found nothing): the same with
   ``fine_azimuths`` x ``fine_curvatures`` x ``fine_lengths``;
D. **tree + EOP** (only when nothing was found yet): RRT* (:mod:`.rrt_star`) rooted at the
   end of a straight lead tip + ``lead_mm`` h (so its first edge is along the heading) over
   the free 1.3 mm grid points of the reachable set within an ellipsoid
   (:class:`.reachability.PoseRegion`), then the EOP with the heading constraint
   (:func:`.eop.optimise_raw_path_all` with ``heading``: P_1 = P_0 + alpha h) on the raw
   paths, shortest first, with the KSV planner's margins and ``give_up_after``.

Every accepted path is verified (:func:`.verify.verify_path`: starts at the tip, ends at
TP, exact clearance, curvature) and heading-checked (:func:`heading_error_deg` <= 0.5
degrees over the first 1 mm); the result is every verified path with its metrics, and
the time of the first. Without a deadline nothing depends on the clock: the stages run to
their limits and the answer is a function of the seed. "Converged" = the stages that
apply have run; the planner then returns before any budget runs out.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..geometry.polyline import cumulative_length
from .eop import EOPParams, optimise_raw_path_all
from .metrics import CostWeights, path_metrics
from .pose_arcs import arc_to, arcs_nurbs, sample_arcs, sample_two_arcs, two_arc_candidates
from .problem import PlanningProblem
from .reachability import PoseReach, PoseRegion
from .rrt_star import GridSampler, RRTStarParams, grow_raw_paths
from .validity import FreeSpace
from .verify import verify_path

HEADING_CHORD_MM = 1.0
HEADING_TOLERANCE_DEG = 0.5


def heading_error_deg(points: np.ndarray, heading: np.ndarray, chord_mm: float = HEADING_CHORD_MM) -> float:
    """Angle (degrees) between ``heading`` and the chord from points[0] to the point ``chord_mm``
    along the polyline (linear interpolation; the last point on a shorter path)."""
    pts = np.asarray(points, dtype=float)
    s = cumulative_length(pts)
    end = np.array([np.interp(min(chord_mm, s[-1]), s, pts[:, a]) for a in range(3)])
    chord = end - pts[0]
    norm = float(np.linalg.norm(chord))
    if norm <= 0:
        return 180.0
    h = np.asarray(heading, float) / np.linalg.norm(heading)
    return math.degrees(math.acos(float(np.clip(chord @ h / norm, -1.0, 1.0))))


@dataclass(frozen=True)
class PoseParams:
    search_margin_mm: float = 1.0
    fallback_margin_mm: float = 0.05
    margin_slope: float = 0.2
    coarse_step_mm: float = 1.0
    output_spacing_mm: float = 0.25
    curvature_fraction: float = 1.0 - 1e-6  # arcs are exact: k <= (this) k_max
    azimuths: int = 12
    curvatures: tuple = (0.0, 0.25, 0.5, 0.75, 1.0)  # fractions of k_max
    lengths: tuple = (0.05, 0.1, 0.2, 0.3, 0.45, 0.6, 0.8)  # fractions of |TP - tip|
    fine_azimuths: int = 24
    fine_curvatures: tuple = (0.0, 0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875, 1.0)
    fine_lengths: tuple = (0.02, 0.05, 0.08, 0.12, 0.16, 0.2, 0.25, 0.3, 0.38, 0.45, 0.55, 0.65, 0.75, 0.85)
    verify_best: int = 3  # verified two-arc paths compared by F_cost per stage
    max_verify: int = 24  # dense verifications tried per stage at most
    lead_mm: float = 2.0
    tree: RRTStarParams = field(default_factory=lambda: RRTStarParams(max_samples=600, max_solutions=10))
    tree_semi_minor_mm: float = 25.0
    eop: EOPParams = field(default_factory=EOPParams)
    eop_margin_mm: float = 0.5
    give_up_after: int = 3
    cost: CostWeights = field(default_factory=CostWeights)


@dataclass(frozen=True, eq=False)
class PosePath:
    points: np.ndarray
    curve: object
    metrics: dict
    stage: str
    seconds: float  # since the clock's start
    curve_checked: bool = True  # False: verified on its points (Menger curvature), the curve not yet


@dataclass(eq=False)
class PoseOutcome:
    paths: list = field(default_factory=list)  # PosePath, in the order found
    reasons: list = field(default_factory=list)
    stage_s: dict = field(default_factory=dict)
    rejected: int = 0
    single_arc_free: bool = False
    out_of_time: bool = False

    @property
    def best(self) -> PosePath | None:
        return min(self.paths, key=lambda p: p.metrics["cost"]) if self.paths else None

    @property
    def first_seconds(self) -> float | None:
        return self.paths[0].seconds if self.paths else None


class _DeadlineSampler:
    """A sample stream that runs dry at the deadline (so the RRT* stops gracefully); the
    compiled RRT* gets blocks of ``block_size`` samples, so the deadline is checked every
    64 iterations (well under a millisecond of tree work)."""

    block_size = 64

    def __init__(self, inner, deadline):
        self.inner, self.deadline = inner, deadline

    def draw_many(self, rng, count):
        if self.deadline is not None and time.perf_counter() >= self.deadline:
            return np.zeros((0, 3))
        return self.inner.draw_many(rng, count)

    def notify(self, event):
        self.inner.notify(event)


class PosePlanner:
    """Plans from a pose; see the module docstring."""

    name = "ksv"
    curvature_bounded = True

    def __init__(self, params: PoseParams | None = None):
        self.params = params or PoseParams()

    def solve(self, problem: PlanningProblem, heading, rng, deadline: float | None = None,
              clock_start: float | None = None) -> PoseOutcome:
        rng = np.random.default_rng(rng)
        start = time.perf_counter() if clock_start is None else clock_start
        h = np.asarray(heading, float) / np.linalg.norm(heading)
        out = PoseOutcome()
        ctx = _Context(self.params, problem, h, deadline, start, out)
        stages = [("single arc", ctx.single_arc, True), ("two arcs", ctx.two_arcs_coarse, True),
                  ("two arcs (fine)", ctx.two_arcs_fine, False), ("tree + EOP", lambda: ctx.tree(rng), False)]
        for name, run, always in stages:
            if out.paths and not always:
                break
            if ctx.expired():
                out.out_of_time = True
                break
            t = time.perf_counter()
            why = run()
            out.stage_s[name] = time.perf_counter() - t
            if why:
                out.reasons.append(f"{name}: {why}")
        ctx.finish()
        return out


class _Context:
    """One solve: the problem, the clock and the accepted paths."""

    def __init__(self, params: PoseParams, problem: PlanningProblem, h, deadline, start, out: PoseOutcome):
        self.p, self.problem, self.h = params, problem, h
        self.deadline, self.start, self.out = deadline, start, out
        self.tip = np.asarray(problem.entry, float)
        self.target = np.asarray(problem.target, float)
        self.kmax = problem.needle.kmax_per_mm
        self.k_lim = params.curvature_fraction * self.kmax

    def expired(self) -> bool:
        return self.deadline is not None and time.perf_counter() >= self.deadline

    def accept(self, points, curve, stage: str, check_curve: bool = True) -> bool:
        """Verify a path (with its curve, or — arcs, ``check_curve=False`` — on its exact
        points by Menger curvature, which is exact on arcs) and keep it with its metrics."""
        points = np.array(points, dtype=float)
        points[0], points[-1] = self.tip, self.target
        used = curve if check_curve else None
        if not verify_path(self.problem, points, used).ok or heading_error_deg(points, self.h) > HEADING_TOLERANCE_DEG:
            self.out.rejected += 1
            return False
        m = path_metrics(self.problem, points, used, self.p.cost)
        self.out.paths.append(PosePath(points, curve, m, stage, time.perf_counter() - self.start, check_curve))
        return True

    def accept_arcs(self, arcs: list, stage: str) -> bool:
        return self.accept(sample_arcs(arcs, self.p.output_spacing_mm), arcs_nurbs(arcs), stage, check_curve=False)

    def finish(self) -> None:
        """The best path's curve verified too (its true curvature), or the path kept without it."""
        best = self.out.best
        if best is None or best.curve_checked:
            return
        i = self.out.paths.index(best)
        if verify_path(self.problem, best.points, best.curve).ok:
            m = path_metrics(self.problem, best.points, best.curve, self.p.cost)
            self.out.paths[i] = PosePath(best.points, best.curve, m, best.stage, best.seconds, True)
        else:  # rounding at a join: the points alone are the (verified) path
            self.out.paths[i] = PosePath(best.points, None, best.metrics, best.stage, best.seconds, True)

    # ---------------------------------------------------------------- A. single arc
    def single_arc(self) -> str:
        k, n, L, x = arc_to(self.tip, self.h, self.target)
        k, L, x = float(k), float(L), float(x)
        if not x > 0:
            return "the target is not ahead of the tip"
        if k > self.k_lim:
            return f"the single arc needs curvature {k:.4g} mm^-1 > k_max"
        if k * L > math.pi / 2 + 1e-12:
            return "the single arc turns more than 90 deg"
        if self.accept_arcs([(self.tip, self.h, n, k, L)], "single arc"):
            self.out.single_arc_free = True
            return ""
        return "the single arc is not free"

    # ---------------------------------------------------------------- B, C. two arcs
    def two_arcs_coarse(self) -> str:
        return self._two_arcs(self.p.azimuths, self.p.curvatures, self.p.lengths, "two arcs")

    def two_arcs_fine(self) -> str:
        return self._two_arcs(self.p.fine_azimuths, self.p.fine_curvatures, self.p.fine_lengths, "two arcs (fine)")

    def _two_arcs(self, azimuths, curvatures, lengths, stage) -> str:
        p = self.p
        cand = two_arc_candidates(self.tip, self.h, self.target, self.k_lim, azimuths, curvatures, lengths)
        if len(cand["k1"]) == 0:
            return "no two-arc path within k_max"
        pts, tan = sample_two_arcs(self.tip, self.h, cand, p.coarse_step_mm)
        forward = np.all(tan @ self.h >= -1e-9, axis=1)
        n_free, before = 0, len(self.out.paths)
        for margin in (p.search_margin_mm, p.fallback_margin_mm):
            free = FreeSpace(self.problem, margin, p.margin_slope)
            ok = np.flatnonzero(forward)
            ok = ok[free.rows_free(pts[ok])] if len(ok) else ok
            n_free = max(n_free, len(ok))
            if not len(ok):
                continue
            order = ok[np.argsort(self._estimated_cost(pts[ok], cand, ok), kind="stable")]
            passed = tried = 0
            for i in order:
                if passed >= p.verify_best or tried >= p.max_verify or self.expired():
                    break
                tried += 1
                passed += self.accept_arcs([(self.tip, self.h, cand["n1"][i], cand["k1"][i], cand["s1"][i]),
                                            (cand["p1"][i], cand["t1"][i], cand["n2"][i], cand["k2"][i],
                                             cand["L2"][i])], stage)
            if passed:
                break
        if len(self.out.paths) > before:
            return ""
        return (f"{len(cand['k1'])} two-arc paths within k_max, {int(forward.sum())} turning <= 90 deg, "
                f"{n_free} free, none verified")

    def _estimated_cost(self, pts, cand, idx) -> np.ndarray:
        """F_cost with the search field's clearance on the coarse samples (ranking only)."""
        sc = self.problem.scene.clearance.clearance(pts) - self.problem.needle.radius_mm
        l_min = float(np.linalg.norm(self.target - self.tip))
        k = np.maximum(cand["k1"][idx], cand["k2"][idx])
        w = self.p.cost  # F_cost of metrics.f_cost, vectorised
        return (w.a / np.maximum(sc.min(axis=1) + sc.mean(axis=1), 1e-6)
                + w.b * (cand["length"][idx] - l_min) / l_min + w.c * k / self.kmax)

    # ---------------------------------------------------------------- D. tree + EOP
    def tree(self, rng) -> str:
        p = self.p
        lead = None
        for length in (p.lead_mm, p.lead_mm / 2):
            root = self.tip + length * self.h
            edge_free = FreeSpace(self.problem, 0.0).edges_free(self.tip[None], root[None], 0.1)[0]
            if edge_free and np.linalg.norm(self.target - root) > 1e-6:
                lead = root
                break
        if lead is None:
            return f"the first {p.lead_mm / 2:g} mm along the heading are not free"
        sub = PlanningProblem(self.problem.scene, lead, self.target, self.problem.needle)
        region = PoseRegion(PoseReach.build(self.tip, self.h, self.kmax), self.target, p.tree_semi_minor_mm)
        tried, n_grid = 0, 0
        for margin, eop_margin in ((p.search_margin_mm, p.eop_margin_mm), (p.fallback_margin_mm, p.fallback_margin_mm)):
            if self.expired():
                break
            search_free = FreeSpace(sub, margin, p.margin_slope)
            sampler = GridSampler(sub, region, search_free, p.tree.grid_spacing_mm)
            n_grid = sampler.size
            raws = grow_raw_paths(sub, _DeadlineSampler(sampler, self.deadline), rng.spawn(1)[0], p.tree, search_free)
            eop_free = FreeSpace(self.problem, eop_margin, p.margin_slope)
            streak = 0
            for raw, child in zip(raws[::-1], rng.spawn(max(len(raws), 1))):
                if streak >= p.give_up_after or self.expired():
                    break
                tried += 1
                vertices = np.concatenate([self.tip[None], raw])
                res = optimise_raw_path_all(self.problem, vertices, child, p.eop, eop_free, heading=self.h,
                                            deadline=self.deadline)
                ok = any(self.accept(c.resample(p.output_spacing_mm), c, "tree + EOP") for c in res.curves)
                if ok:
                    return ""
                streak += 1
        return f"no verified NURBS ({tried} raw paths optimised, last region {n_grid} free grid samples)"
