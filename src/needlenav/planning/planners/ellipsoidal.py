"""The ellipsoidal baseline: Favaro et al. 2018b as the thesis describes it (§2.3.4, §3.2, §3.3.4, §3.4.2).

What the thesis says about 2018b (quoted):

- §2.3.4: "an RRT* approach that runs within a dynamic subset of the original configuration
  space. This subset is shaped as an ellipsoidal volume, heuristically defined so that to
  change according to the planning phase [...]. Path length, curvature and obstacle
  clearance are optimized according to a cost function while control errors are included
  in the planning phase by increasing the path uncertainty over the insertion length."
- §3.2: "the cost used to shape the search region is a function only of the length of the
  current best path and includes parts of the workspace that cannot be reached by the
  catheter due to its kinematic limits. Additionally, the path optimization was hindered by
  the intrinsically limited flexibility of cardinal splines used in the work for the path
  interpolation."
- §3.3.4: "d_safe is a safety margin used to take into consideration possible control
  errors that may happen during the PBN insertion and that linearly increases as the
  insertion proceeds, as in Favaro et al., 2018b."
- Appendix (mutation): when a change "leads to exceed k_PBN or to approach another
  obstacle [...], the weight variation (Δ) is reduced, according to a 'divide and conquer'
  approach, as in Favaro et al., 2018b".
- §3.4.2: "As foci for the Ellipsoidal method, the EP and TP are considered. Variation in
  the ellipsoidal shape happens when a number N_v = 5*k*N_reshape of new vertexes are added
  to the graph without reaching the TP, where N_reshape is the number of reshape iterations
  and k=1.5 is an increasing factor. Ellipsoidal shape variation is carried out by enlarging
  the minor axis by a factor k, starting from a value of 10 mm. An upper limit of 1000
  samples is considered for all algorithms before quitting the search."

**1. Raw paths.** From the *same* RRT* as the KSV planner, with the same search margin
(1 mm, ramped with slope 0.2 from EP and TP; ``validity.FreeSpace``;
:func:`~needlenav.planning.rrt_star.grow_raw_paths`: 1.3 mm grid samples in random order,
40 mm maximum edge, TP offered with probability 10 %, at most 1000 samples, every shorter
EP→TP path recorded as sol_j, at most N_sol^max = 20); only the sample region differs: an
ellipsoid with foci EP and TP (:class:`~needlenav.planning.search_volume.EllipsoidRegion`,
|q−EP| + |q−TP| ≤ 2a, a = √(b² + (D/2)²)) whose minor semi-axis b starts at 10 mm (we read
"minor axis from 10 mm" as the *semi*-axis b₀) and is multiplied by k = 1.5 whenever
N_v = 5 · k · N_reshape vertices have been added since the last reshape without reaching TP
(N_reshape = reshapes so far + 1: the first reshape after 7.5 → 8 vertices, then 15, 22.5,
…; the thesis's N_reshape would make the first threshold 0). Once TP is reached the
ellipsoid is left as it is. §3.2 says the region was *also* shaped by the best length found
(an informed ellipsoid, a = l_best/2); the RRT*'s sample-stream events do not carry the
best length (``rrt_star.TreeEvent``), so that shrinking is not implemented. It could only
drop samples that cannot shorten the best path; every recorded sol_j would still be found.

**2. Uncertainty margin (control error growing with depth).** A spline is accepted when at
every sample q (arc length s from EP along the spline)

    surface clearance(q) ≥ d_unc(q) = min(ε · s,  τ · |q − TP|)

with ε = ``uncertainty_rate`` = 0.01 mm/mm (1 mm of lateral control error per 100 mm of
insertion: the thesis gives no value; the PBN tracking errors it cites are of that order)
and τ = ``margin_slope`` = 0.2, the search's ramp into TP. The taper into TP is our choice:
the target need only have surface clearance ≥ 0 (CONTRACTS §2) and the surgeon places it,
so an uncertainty that kept growing to TP would forbid every target near a structure.
Clearances here are the trilinear field (``FreeSpace.points_free`` with that requirement);
the returned path is then verified exactly (``verify.verify_path``) before it is returned.

**3. Cardinal-spline interpolation and its repair.** Each raw path is interpolated by a
cardinal spline through its vertices (:mod:`needlenav.geometry.cardinal_spline`,
chord-length knots). The thesis does not say what 2018b did with a spline over k_max; we
implement the most capable reading that stays within cardinal splines (no NURBS, no EOP),
as a cascade of stages, each applied to *every* raw path before the next is tried:

1. ``catmull-rom``: tension 0 through the raw vertices;
2. ``tension``: tensions 0.25 and 0.5 (tighter tangents: less overshoot between vertices);
3. ``shortcut``: vertices dropped — greedily from EP, each vertex is joined to the farthest
   later vertex whose straight edge is free under the search margin — then tension 0;
4. ``fairing``: the shortcut polygon with midpoints inserted until no edge exceeds
   ``fair_edge_mm`` = 10 mm, then shifted vertices: a constrained fairing, every interior
   vertex moved towards its position Q_i in the faired polygon
   Q = argmin_X |X − P|² + μ₂ |D₂X|² + μ₃ |D₃X|² (X_0 = EP, X_{n−1} = TP fixed, D_k the
   k-th difference, (μ₂, μ₃) = ``fair_stiffness`` = (5, 50), one implicit step),
   P_i ← P_i + λ (Q_i − P_i), λ = 0.5 to start. D₂X is the polygon's curvature and D₃X
   its variation. A plain Laplacian (P_i towards the midpoint of its neighbours) only pulls
   a corner inwards, usually into the obstacle that made it; pure bending energy (D₂)
   piles the curvature up at a vertex held by an obstacle; the variation term spreads a
   turn evenly over the stretch next to it (a shallow arc costs nothing), so that its
   curvature drops, while the small D₂ term keeps straightening the path. A step after
   which the spline comes too close (new spans below the uncertainty margin) is refused; the vertices that shape those spans
   (P_i, P_{i+1} of span i) are pinned where they are, so the next fairing bends around
   them (pins are released after every accepted step, or the pinned vertices would keep
   their corners), and when they are pinned already the step λ is halved — the "divide and
   conquer" of 2018b — until λ < 1/64, every vertex is pinned, or ``fair_iterations`` =
   150 rounds. (λ is one scalar: per-vertex steps would put kinks between vertices.)

A stage's candidate is kept when its curvature is ≤ k_max everywhere (0.995 k_max in the
search, for the verifier's different sampling) and it meets the uncertainty margin. The
first stage with a kept candidate wins; its candidates are ranked by F_cost (§3.3.4, the
same cost with the curvature term c · k_max / k_PBN that the KSV planner ranks with,
:func:`~needlenav.planning.metrics.path_cost`) and the first that passes the exact
verification is returned, with the spline as its ``curve`` written as the exact cubic NURBS
it is (:meth:`CardinalSpline.to_nurbs`: the verifier, plan.json and the report read
curves as NURBS). ``info["repair"]`` names the stage; ``info["repair_tally"]``
counts, per stage, the candidates ``ok``, over k_max (``curvature``), too close
(``clearance``), both (``both``) and refused by the exact check (``verification``).
A failure's message carries the same tally.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ...errors import NoFeasiblePathError
from ...geometry.cardinal_spline import CardinalSpline
from ...geometry.polyline import cumulative_length, segment_lengths
from ..metrics import path_cost
from ..problem import PathResult, PlanningProblem
from ..rrt_star import GridSampler, RRTStarParams, grow_raw_paths
from ..search_volume import EllipsoidRegion
from ..validity import FreeSpace
from ..verify import verify_path

CHECK_SPACING_MM = 0.25  # spline samples while searching (by knot parameter, 2 per spacing)
OUTPUT_SPACING_MM = 0.25  # returned points, by arc length
STAGES = ("catmull-rom", "tension", "shortcut", "fairing")
KAPPA_HEADROOM = 0.995


class GrowingEllipsoid:
    """Sample stream: the RRT*'s grid sampler over an ellipsoid that grows (see module doc)."""

    def __init__(self, problem: PlanningProblem, free, semi_minor_mm: float = 10.0, factor: float = 1.5,
                 spacing_mm: float = 1.3):
        self.factor = float(factor)
        self.region = EllipsoidRegion(np.asarray(problem.entry, float), np.asarray(problem.target, float),
                                      float(semi_minor_mm))
        self.sampler = GridSampler(problem, self.region, free, spacing_mm)
        self.reshapes = 0
        self._added_since = 0
        self._max_semi_minor = 0.5 * float(np.linalg.norm(np.subtract(*_box_of(problem.scene))))

    def threshold(self) -> float:
        """N_v = 5 · k · N_reshape with N_reshape = reshapes so far + 1."""
        return 5.0 * self.factor * (self.reshapes + 1)

    def draw(self, rng):
        point = self.sampler.draw(rng)
        while point is None and self.region.semi_minor_mm < self._max_semi_minor:
            self._grow()  # the current ellipsoid has run dry before TP was reached: grow it
            point = self.sampler.draw(rng)
        return point

    def _grow(self):
        self.region = self.region.grown(self.factor)
        self.sampler.set_region(self.region)
        self.reshapes += 1
        self._added_since = 0

    def notify(self, event) -> None:
        if event.goal_reached:
            return
        if event.added:
            self._added_since += 1
        if self._added_since >= self.threshold() and self.region.semi_minor_mm < self._max_semi_minor:
            self._grow()


def _box_of(scene):
    ijk = np.array(scene.obstacles.shape) - 1
    return scene.obstacles.voxel_to_world(np.zeros(3)), scene.obstacles.voxel_to_world(ijk)


def uncertainty_margin(points: np.ndarray, target: np.ndarray, rate: float, taper_slope: float) -> np.ndarray:
    """d_unc ndarray(N) (mm) along a path ndarray(N,3) from EP: min(rate · s, taper_slope · |q − TP|).

    s is the arc length of the polyline through ``points`` from its first point.
    """
    pts = np.asarray(points, dtype=float)
    s = cumulative_length(pts)
    return np.minimum(rate * s, taper_slope * np.linalg.norm(pts - np.asarray(target, float), axis=1))


def _sample_parameters(spline: CardinalSpline, spacing_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """(u ndarray(M), span ndarray(M)): 2 samples per ``spacing_mm`` of each span's chord, knots included."""
    t = spline.knots
    counts = np.maximum(np.ceil(np.diff(t) / spacing_mm).astype(int) * 2, 2)
    u = np.concatenate([np.linspace(a, b, k, endpoint=False) for a, b, k in zip(t[:-1], t[1:], counts)] + [t[-1:]])
    span = np.concatenate([np.full(k, i) for i, k in enumerate(counts)] + [[len(t) - 2]])
    return u, span


def _difference(n: int, order: int) -> np.ndarray:
    """The (n − order) × n matrix of ``order``-th forward differences."""
    D = np.eye(n)
    for _ in range(order):
        D = D[1:] - D[:-1]
    return D


def _faired(V: np.ndarray, stiffness: tuple, fixed: np.ndarray) -> np.ndarray:
    """The polygon X minimising |X − V|² + μ₂ |D₂X|² + μ₃ |D₃X|², X_i = V_i where ``fixed`` (ndarray(n,3)).

    D₂X is the polygon's discrete curvature and D₃X its variation: the μ₃ term rounds a
    corner into an arc-like bend spread over its neighbours (a quadratic, i.e. a shallow
    arc, costs nothing), the smaller μ₂ term straightens the path slowly, lowering the
    curvature of that bend. One implicit (unconditionally stable) fairing step.
    """
    n = len(V)
    A = np.eye(n)
    for order, mu in zip((2, 3), stiffness):
        if n > order and mu > 0:
            D = _difference(n, order)
            A += mu * D.T @ D
    free = np.nonzero(~fixed)[0]
    X = V.copy()
    if len(free):
        rhs = V[free] - A[np.ix_(free, np.nonzero(fixed)[0])] @ V[fixed]
        X[free] = np.linalg.solve(A[np.ix_(free, free)], rhs)
    return X


@dataclass
class _Check:
    status: str  # "ok" | "curvature" | "clearance" | "both"
    k_max: float
    bad_spans: np.ndarray  # spans with a sample below the uncertainty margin


@dataclass(frozen=True)
class EllipsoidalPlanner:
    """RRT* in a growing ellipsoid + cardinal-spline interpolation with repair (Favaro 2018b)."""

    semi_minor_mm: float = 10.0
    growth: float = 1.5
    tension: float = 0.0
    repair_tensions: tuple = (0.25, 0.5)
    max_samples: int = 1000
    max_solutions: int = 20
    search_margin_mm: float = 1.0  # the KSV planner's raw-path margin, so Table 3.3 compares regions only
    margin_slope: float = 0.2
    uncertainty_rate: float = 0.01  # mm of required clearance per mm of insertion (module doc, §2)
    fair_edge_mm: float = 10.0
    fair_iterations: int = 150
    fair_step: float = 0.5
    fair_min_step: float = 1.0 / 64.0
    fair_stiffness: tuple = (5.0, 50.0)  # (μ₂, μ₃) of _faired
    name: str = "ellipsoidal"
    curvature_bounded: bool = True

    def raw_paths(self, problem: PlanningProblem, rng) -> tuple[list[np.ndarray], dict]:
        """The raw paths sol_j (list of ndarray(K,3)) and search info."""
        free = FreeSpace(problem, self.search_margin_mm, self.margin_slope)
        stream = GrowingEllipsoid(problem, free, self.semi_minor_mm, self.growth)
        params = RRTStarParams(max_samples=self.max_samples, max_solutions=self.max_solutions)
        sols = grow_raw_paths(problem, stream, rng, params, free)
        return sols, {"reshapes": stream.reshapes, "semi_minor_mm": stream.region.semi_minor_mm}

    # ------------------------------------------------------------------ checks

    def required_clearance(self, problem: PlanningProblem, points: np.ndarray) -> np.ndarray:
        """d_unc (mm) at the points ndarray(N,3) of a path from EP (module doc, §2)."""
        return uncertainty_margin(points, problem.target, self.uncertainty_rate, self.margin_slope)

    def check(self, problem: PlanningProblem, free: FreeSpace, spline: CardinalSpline) -> _Check:
        """Curvature ≤ k_max (with headroom) and surface clearance ≥ d_unc along ``spline``."""
        u, span = _sample_parameters(spline, CHECK_SPACING_MM)
        pts = spline.point(u)
        kappa = spline.curvature(u)
        k_max = float(np.max(kappa))
        over = not (np.isfinite(k_max) and k_max <= KAPPA_HEADROOM * problem.needle.kmax_per_mm)
        ok = free.points_free(pts, self.required_clearance(problem, pts))
        bad = np.unique(span[~ok])
        status = ("both" if len(bad) else "curvature") if over else ("clearance" if len(bad) else "ok")
        return _Check(status, k_max, bad)

    # ------------------------------------------------------------------ repairs

    @staticmethod
    def shortcut(vertices: np.ndarray, search: FreeSpace, step_mm: float) -> np.ndarray:
        """Greedy vertex dropping: from each kept vertex, jump to the farthest later vertex it sees."""
        V = np.asarray(vertices, float)
        keep, i = [0], 0
        while i < len(V) - 1:
            later = np.arange(i + 1, len(V))
            seen = search.edges_free(np.repeat(V[i:i + 1], len(later), axis=0), V[later], step_mm)
            seen[0] = True  # the raw edge itself was free when the tree made it
            i = int(later[np.nonzero(seen)[0].max()])
            keep.append(i)
        return V[keep]

    def subdivide(self, vertices: np.ndarray) -> np.ndarray:
        """Midpoints inserted until no edge is longer than ``fair_edge_mm`` (each edge split evenly)."""
        V = np.asarray(vertices, float)
        out = [V[0]]
        for a, b, d in zip(V[:-1], V[1:], segment_lengths(V)):
            parts = 2 ** int(max(0, np.ceil(np.log2(d / self.fair_edge_mm)))) if d > self.fair_edge_mm else 1
            out.extend(a + (b - a) * (np.arange(1, parts + 1)[:, None] / parts))
        return np.array(out)

    def fair(self, problem: PlanningProblem, free: FreeSpace, vertices: np.ndarray):
        """Constrained bending-energy fairing with divide-and-conquer steps (module doc, stage 4).

        Returns (spline, check, rounds); the check's status says whether it succeeded.
        """
        V = self.subdivide(vertices)
        n = len(V)
        lam = self.fair_step
        pinned = np.zeros(n, dtype=bool)
        pinned[[0, -1]] = True
        spline = CardinalSpline.through(V, self.tension)
        res = self.check(problem, free, spline)
        best = (spline, res)  # the last collision-free state (an accepted step)
        for rounds in range(1, self.fair_iterations + 1):
            if res.status == "ok":
                return spline, res, rounds - 1
            if lam < self.fair_min_step or pinned.all():
                break
            Q = _faired(V, self.fair_stiffness, pinned)
            step = lam * (Q - V)
            step[pinned] = 0.0
            if np.max(np.linalg.norm(step, axis=1)) < 1e-6:
                break
            trial = CardinalSpline.through(V + step, self.tension)
            if len(trial.vertices) != n:  # two vertices met: this fairing cannot go on
                break
            trial_res = self.check(problem, free, trial)
            if len(trial_res.bad_spans) > len(res.bad_spans) or (
                    len(trial_res.bad_spans) and not set(trial_res.bad_spans) <= set(res.bad_spans)):
                # the step brought the spline too close: pin the vertices that shape the new
                # offending spans where they are; when they are pinned already, halve the step
                new = np.setdiff1d(trial_res.bad_spans, res.bad_spans)
                near = np.unique(np.clip((new[:, None] + np.arange(0, 2)).ravel(), 0, n - 1))
                fresh = near[~pinned[near]]
                if len(fresh):
                    pinned[fresh] = True
                else:
                    lam *= 0.5
                continue
            V = V + step
            spline, res = trial, trial_res
            pinned[1:-1] = False  # a pin shapes the next step only: a pinned corner must stay fairable
            if not len(res.bad_spans):
                best = (spline, res)
        spline, res = (spline, res) if res.status == "ok" else best
        return spline, res, rounds

    def _candidates(self, stage: str, problem, free, search, sols, tally):
        """Yield (spline, check) of one stage over all raw paths; counts outcomes in ``tally``."""
        for sol in sols:
            if stage == "catmull-rom":
                splines = [CardinalSpline.through(sol, self.tension)]
            elif stage == "tension":
                splines = [CardinalSpline.through(sol, c) for c in self.repair_tensions]
            elif stage == "shortcut":
                short = self.shortcut(sol, search, RRTStarParams().edge_step_mm)
                splines = [CardinalSpline.through(short, self.tension)] if len(short) < len(sol) else []
            else:
                short = self.shortcut(sol, search, RRTStarParams().edge_step_mm)
                spline, res, _ = self.fair(problem, free, short)
                tally[res.status] += 1
                yield spline, res
                continue
            for spline in splines:
                res = self.check(problem, free, spline)
                tally[res.status] += 1
                yield spline, res

    # ------------------------------------------------------------------ plan

    def smooth(self, problem: PlanningProblem, sols: list) -> tuple:
        """The repair cascade over raw paths ``sols`` (module doc, §3).

        Returns (points ndarray(N,3), spline, stage, cost, tallies) of the path chosen;
        raises NoFeasiblePathError with the per-stage tally when no stage gives one.
        """
        free = FreeSpace(problem)  # margin 0: the uncertainty margin is passed as ``required``
        search = FreeSpace(problem, self.search_margin_mm, self.margin_slope)
        tallies: dict[str, dict] = {}
        for stage in STAGES:
            tally = tallies[stage] = dict.fromkeys(("ok", "curvature", "clearance", "both", "verification"), 0)
            kept = [(sp, r) for sp, r in self._candidates(stage, problem, free, search, sols, tally)
                    if r.status == "ok"]
            ranked = []
            for spline, res in kept:
                pts = spline.point(spline.arc_length_parameters(OUTPUT_SPACING_MM))
                ranked.append((float(path_cost(problem, pts, res.k_max)), len(ranked), pts, spline))
            ranked.sort(key=lambda c: c[:2])
            for cost, _, pts, spline in ranked:
                if verify_path(problem, pts, spline.to_nurbs()).ok:
                    return pts, spline, stage, cost, tallies
                tally["verification"] += 1
                tally["ok"] -= 1
        detail = "; ".join(f"{s}: {t['curvature'] + t['both']} over k_max, {t['clearance'] + t['both']} too close"
                           + (f", {t['verification']} refused by the exact check" if t["verification"] else "")
                           for s, t in tallies.items())
        raise NoFeasiblePathError(f"ellipsoidal: none of the {len(sols)} raw paths gives a feasible cardinal "
                                  f"spline ({detail})")

    def plan(self, problem: PlanningProblem, rng) -> PathResult:
        rng = np.random.default_rng(rng)
        t0 = time.perf_counter()
        sols, info = self.raw_paths(problem, rng)
        t_raw = time.perf_counter() - t0
        if not sols:
            raise NoFeasiblePathError(f"ellipsoidal: the RRT* found no raw path "
                                      f"(ellipsoid grown {info['reshapes']} times)")
        pts, spline, stage, cost, tallies = self.smooth(problem, sols)
        t_total = time.perf_counter() - t0
        info.update(raw_paths=len(sols), repair=stage, repair_tally=tallies, spline_vertices=len(spline.vertices),
                    spline_tension=spline.tension,
                    spline_k_max_per_mm=float(np.max(spline.curvature(spline.arc_length_parameters(0.1)))),
                    cost=cost)
        return PathResult(points=pts, curve=spline.to_nurbs(),
                          timing_s={"raw_paths": t_raw, "smoothing": t_total - t_raw, "total": t_total}, info=info)
