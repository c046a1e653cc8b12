"""OMPL peers: the planners a user would otherwise pick today (OMPL 2.x Python bindings).

OMPL is an optional extra: ``ompl`` is imported when a planner of this module first plans,
so the package imports and runs without it (``registry.get_planner`` then reports the
missing dependency).

(a) ℝ³ planners — RRT* (Karaman & Frazzoli 2011), BIT* (Gammell et al. 2015) and Informed
RRT* (Gammell et al. 2014) — in a ``RealVectorStateSpace(3)`` bounded by the workspace's box,
with path length as the objective and the same validity test as our raw-path search: a
state is valid when it lies in the workspace and its surface clearance (trilinear
clearance − needle radius, CONTRACTS §2) is ≥ the KSV planner's search margin d_safe(q)
(1 mm, ramped from EP and TP with slope 0.2, ``planning.validity.FreeSpace``); motions are
checked by OMPL's discrete motion validator every 0.25 mm. The solution is shortcut with
OMPL's ``PathSimplifier`` (rope shortcut, then reduce vertices; same validity test), as an
OMPL user would. The piece-wise linear result is not curvature-feasible, so it goes through our EOP (:mod:`needlenav.planning.eop`, the
NURBS optimisation of thesis §3.3.3) exactly as a KSV raw path does: EOP margin 0.5 mm,
then 0.05 mm, each feasible individual verified (``planning.verify``) best first.

(b) A natively curvature-bounded planner: OMPL's 3D Dubins airplane space
``VanaStateSpace`` (Váňa et al. 2020: bounded curvature, bounded pitch) with turning radius
ρ = 1 / (0.7 k_max): OMPL's Vana path keeps its horizontal and its vertical turning radius
each ≥ ρ, so the 3D curvature of a combined turn reaches up to √2/ρ (measured: ρ = 1/(0.98
k_max) gave 0.0149 > 0.014 mm⁻¹ on 3 of 8 seeds); 0.7 < 1/√2 keeps it ≤ 0.99 k_max and pitch |γ| ≤ 80°. Its pitch is bounded below 90°, so it plans in a frame
rotated to make EP→TP the local +x axis (the path is then close to horizontal). Start
states: EP with the heading along +x and on two rings of 15° and 30° around it (17 starts:
the insertion direction is free within the thesis's θ range). Goal: TP with any heading
within ±30° of +x in yaw and pitch (a ``GoalSampleableRegion`` whose distance is the
Euclidean distance to TP, threshold 1 µm: only a Vana segment that ends on a goal sample,
i.e. exactly at TP, counts; a 0.5 mm threshold let the tree stop short of TP and the straight
link that closed the gap broke the curvature bound). Vana distance and interpolation are
asymmetric, so the planner is OMPL's RRT (RRT* needs symmetric steering) with the range
unbounded (like RG-RRT's arcs) and 10 % goal bias. RRT stops at its first solution.

Start pose (planning from a pose, ``start_heading=h``): one start state, the entry (the
needle's tip) with heading h, instead of the 17. The local frame is then rotated about
the chord so that h lies in its x-y plane (a = the unit part of h across the chord; the
"least" helper axis when h is along the chord): the start pitch is 0 and the yaw is
the angle between h and the chord, so the 80 degree pitch bound never excludes the
start. OMPL's Vana path leaves the start state exactly along its heading.

Budgets and timing. Each planner gets ``budget_s`` seconds of wall time (the bench gives
the same budget as our planner's). For the ℝ³ planners the solve runs in slices of
``slice_s`` so the time to the first raw solution is recorded (the bindings do not take a
Python intermediate-solution callback), then continues to the budget; ``timing_s``
reports ``first_solution`` (OMPL), ``ompl`` (all OMPL time), ``eop`` (our smoothing) and
``to_first_feasible`` = first_solution + the EOP time of the first raw solution when that
one is smoothed into a feasible curve (``probe_first=True``), which is what a user waits
for a curvature-feasible path. The returned path is the EOP of the final (most optimised)
solution, or of the first one when the final one cannot be smoothed: an optimal ℝ³ path
is taut around obstacles, and a NURBS lies in the convex hull of its control polygon, so a
taut polygon often leaves no collision-free curve within k_max. OMPL runs are exempt from the byte-identical rule: wall-
clock budgets, and OMPL's global seed (``ompl.util.RNG.setSeed``) takes effect only once
per process.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ...errors import NoFeasiblePathError
from ...geometry.frames import chord_transform
from ..eop import optimise_raw_path_all
from ..problem import PathResult, PlanningProblem
from ..validity import FieldLookup, FreeSpace
from ..verify import verify_path

CHECK_SPACING_MM = 0.25
OUTPUT_SPACING_MM = 0.4

_SEEDED = []  # OMPL's RNG seed can only be set once per process; remember that it was


def _ompl():
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    ou.setLogLevel(ou.LOG_NONE)
    return ob, og, ou


def _seed_ompl(ou, rng: np.random.Generator) -> None:
    if not _SEEDED:
        ou.RNG.setSeed(int(rng.integers(1, 2**31 - 1)))
        _SEEDED.append(True)


@dataclass(frozen=True)
class _OMPLR3Planner:
    """Shared ℝ³ machinery; subclasses name the OMPL planner class."""

    budget_s: float = 2.0
    slice_s: float = 0.05
    probe_first: bool = True
    search_margin_mm: float = 1.0  # the KSV planner's raw-path margin (KSVParams.search_margin_mm)
    eop_margins_mm: tuple = (0.5, 0.05)  # the KSV planner's EOP margin, then its "no margin" retry
    margin_slope: float = 0.2
    shortcut: bool = True  # OMPL's PathSimplifier (rope shortcut + reduce vertices) before the EOP
    name: str = ""
    curvature_bounded: bool = True
    ompl_class: str = ""

    def raw_path(self, problem: PlanningProblem, rng) -> tuple[np.ndarray | None, np.ndarray | None, dict]:
        """(first raw path, final raw path, timing) from OMPL; paths ndarray(K,3) or None."""
        ob, og, ou = _ompl()
        _seed_ompl(ou, rng)
        lo, hi = problem.scene.workspace_box
        space = ob.RealVectorStateSpace(3)
        bounds = ob.RealVectorBounds(3)
        for d in range(3):
            bounds.setLow(d, float(lo[d]))
            bounds.setHigh(d, float(hi[d]))
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)
        si = ss.getSpaceInformation()
        free = FreeSpace(problem, self.search_margin_mm, self.margin_slope)
        ss.setStateValidityChecker(lambda s: free.point_free(s[0], s[1], s[2]))
        si.setStateValidityCheckingResolution(CHECK_SPACING_MM / space.getMaximumExtent())
        start, goal = space.allocState(), space.allocState()
        for d in range(3):
            start[d] = float(problem.entry[d])
            goal[d] = float(problem.target[d])
        ss.setStartAndGoalStates(start, goal, 1e-6)
        ss.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
        ss.setPlanner(getattr(og, self.ompl_class)(si))
        ss.setup()

        simplifier = og.PathSimplifier(si)

        def current() -> np.ndarray:
            # shortcut the solution (a copy) as an OMPL user would before smoothing: RRT*'s
            # path zig-zags between samples, and zig-zags as NURBS control points exceed k_max
            path = og.PathGeometric(ss.getSolutionPath())
            if self.shortcut:
                simplifier.ropeShortcutPath(path)
                simplifier.reduceVertices(path)
            return np.array([[path.getState(i)[d] for d in range(3)] for i in range(path.getStateCount())])

        t0 = time.perf_counter()
        first, t_first = None, None
        while time.perf_counter() - t0 < self.budget_s:
            remaining = self.budget_s - (time.perf_counter() - t0)
            ss.solve(min(self.slice_s, remaining) if first is None else remaining)
            if first is None and ss.haveExactSolutionPath():
                t_first = time.perf_counter() - t0
                first = current()
        final = current() if ss.haveExactSolutionPath() else None
        return first, final, {"first_solution": t_first, "ompl": time.perf_counter() - t0}

    def smooth(self, problem: PlanningProblem, raw: np.ndarray, rng):
        """Our EOP on an OMPL raw path, as the KSV planner does it: (points, curve) verified, or None."""
        for margin in self.eop_margins_mm:
            res = optimise_raw_path_all(problem, raw, rng, free=FreeSpace(problem, margin, self.margin_slope))
            for curve in res.curves:
                points = curve.resample(OUTPUT_SPACING_MM)
                points[0], points[-1] = problem.entry, problem.target
                if verify_path(problem, points, curve).ok:
                    return points, curve
        return None

    def plan(self, problem: PlanningProblem, rng) -> PathResult:
        rng = np.random.default_rng(rng)
        t_start = time.perf_counter()
        first, final, timing = self.raw_path(problem, rng)
        if final is None:
            raise NoFeasiblePathError(f"{self.name}: OMPL found no exact solution in {self.budget_s:g} s")
        t1 = time.perf_counter()
        smoothed = self.smooth(problem, final, rng)
        timing["eop"] = time.perf_counter() - t1
        used = "final"
        if (self.probe_first or smoothed is None) and first is not None:
            same = np.array_equal(first, final)
            t2 = time.perf_counter()
            first_smoothed = smoothed if same else self.smooth(problem, first, rng)
            timing["eop_first"] = timing["eop"] if same else time.perf_counter() - t2
            timing["to_first_feasible"] = (timing["first_solution"] + timing["eop_first"]
                                           if first_smoothed is not None else None)
            if smoothed is None and first_smoothed is not None:
                smoothed, used = first_smoothed, "first"
        timing["total"] = time.perf_counter() - t_start
        if smoothed is None:
            raise NoFeasiblePathError(f"{self.name}: the EOP found no verified NURBS for OMPL's first or final path "
                                      f"({len(first) if first is not None else 0} and {len(final)} vertices)")
        points, curve = smoothed
        return PathResult(points=points, curve=curve, timing_s={k: v for k, v in timing.items() if v is not None},
                          info={"raw_vertices": len(final), "budget_s": self.budget_s, "smoothed_solution": used})


@dataclass(frozen=True)
class OMPLRRTStarPlanner(_OMPLR3Planner):
    """OMPL RRT* in ℝ³ + our EOP."""

    name: str = "ompl-rrtstar"
    ompl_class: str = "RRTstar"


@dataclass(frozen=True)
class OMPLBITStarPlanner(_OMPLR3Planner):
    """OMPL BIT* in ℝ³ + our EOP."""

    name: str = "ompl-bitstar"
    ompl_class: str = "BITstar"


@dataclass(frozen=True)
class OMPLInformedRRTStarPlanner(_OMPLR3Planner):
    """OMPL Informed RRT* in ℝ³ + our EOP."""

    name: str = "ompl-informed-rrtstar"
    ompl_class: str = "InformedRRTstar"


@dataclass(frozen=True)
class OMPLVanaPlanner:
    """OMPL RRT in the 3D Dubins airplane space (VanaStateSpace); see the module docstring."""

    budget_s: float = 2.0
    max_pitch_deg: float = 80.0
    goal_cone_deg: float = 30.0
    curvature_safety: float = 0.7  # horizontal and vertical radii are each >= rho: 3D curvature <= sqrt(2)/rho
    goal_tolerance_mm: float = 1e-3  # only a connection to a goal sample (exactly TP) counts
    start_heading: tuple | None = None  # plan from a pose: the one start heading (world, any length)
    name: str = "ompl-vana"
    curvature_bounded: bool = True

    def plan(self, problem: PlanningProblem, rng) -> PathResult:
        ob, og, ou = _ompl()
        rng = np.random.default_rng(rng)
        _seed_ompl(ou, rng)
        t0 = time.perf_counter()
        ep, tp = np.asarray(problem.entry, float), np.asarray(problem.target, float)
        T = (chord_transform(ep, tp, helper="least") if self.start_heading is None  # local -> world: origin EP,
             else _heading_transform(ep, tp, np.asarray(self.start_heading, float)))  # +x along EP→TP
        D = float(np.linalg.norm(tp - ep))
        rho = 1.0 / (self.curvature_safety * problem.needle.kmax_per_mm)
        space = ob.VanaStateSpace(rho, math.radians(self.max_pitch_deg))
        lo, hi = problem.scene.workspace_box
        corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])])
        local = (corners - ep) @ T[:3, :3]
        bounds = ob.RealVectorBounds(3)
        for d in range(3):
            bounds.setLow(d, float(local[:, d].min()))
            bounds.setHigh(d, float(local[:, d].max()))
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)
        si = ss.getSpaceInformation()
        test = FieldLookup(problem.scene, problem.needle.radius_mm, transform=T)  # local points, margin 0
        # The checker must not hold `si`: si owns the checker, and a cycle through C++ is
        # invisible to Python's GC (nanobind then reports leaks at exit).
        ss.setStateValidityChecker(lambda s: space.satisfiesBounds(s) and test.point_free(s[0], s[1], s[2]))
        si.setMotionValidator(ob.VanaMotionValidator(si))
        si.setStateValidityCheckingResolution(CHECK_SPACING_MM / space.getMaximumExtent())
        if self.start_heading is not None:
            h_local = T[:3, :3].T @ (np.asarray(self.start_heading, float) / np.linalg.norm(self.start_heading))
            s = space.allocState()
            s[0] = s[1] = s[2] = 0.0
            s.setYaw(math.atan2(h_local[1], h_local[0]))
            s.setPitch(math.asin(float(np.clip(h_local[2], -1.0, 1.0))))
            ss.addStartState(s)
        for tilt in ((0.0, 15.0, 30.0) if self.start_heading is None else ()):
            for turn in (range(1) if tilt == 0 else range(8)):
                a = 2 * math.pi * turn / 8
                s = space.allocState()
                s[0] = s[1] = s[2] = 0.0
                s.setYaw(math.radians(tilt) * math.cos(a))
                s.setPitch(math.radians(tilt) * math.sin(a))
                ss.addStartState(s)
        cone = math.radians(self.goal_cone_deg)
        goal_rng = np.random.default_rng(rng.integers(2**63))

        class _Goal(ob.GoalSampleableRegion):
            def distanceGoal(self, s):
                return math.sqrt((s[0] - D) ** 2 + s[1] ** 2 + s[2] ** 2)

            def sampleGoal(self, s):
                s[0], s[1], s[2] = D, 0.0, 0.0
                s.setYaw(float(goal_rng.uniform(-cone, cone)))
                s.setPitch(float(goal_rng.uniform(-cone, cone)))

            def maxSampleCount(self):
                return 10**9

        goal = _Goal(si)
        goal.setThreshold(self.goal_tolerance_mm)
        ss.setGoal(goal)
        ss.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
        planner = og.RRT(si)
        planner.setRange(1e4)
        planner.setGoalBias(0.1)
        ss.setPlanner(planner)
        ss.setup()
        ss.solve(self.budget_s)
        t_solve = time.perf_counter() - t0
        if not ss.haveExactSolutionPath():
            raise NoFeasiblePathError(f"ompl-vana: no curvature-bounded path reached the target in {self.budget_s:g} s")
        path = ss.getSolutionPath()
        path.interpolate(max(int(math.ceil(path.length() / OUTPUT_SPACING_MM)) + 1, 2))
        loc = np.array([[path.getState(i)[d] for d in range(3)] for i in range(path.getStateCount())])
        points = loc @ T[:3, :3].T + ep
        gap = float(np.linalg.norm(points[-1] - tp))  # <= the 1 µm goal tolerance
        points[-1] = tp
        return PathResult(points=points, curve=None,
                          timing_s={"first_solution": t_solve, "to_first_feasible": t_solve,
                                    "ompl": t_solve, "total": time.perf_counter() - t0},
                          info={"turning_radius_mm": rho, "goal_gap_mm": gap, "budget_s": self.budget_s})


def _heading_transform(entry: np.ndarray, target: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """ndarray(4,4) local -> world: origin at entry, x along entry -> target, y = heading's part across it."""
    T = chord_transform(entry, target, helper="least")
    u = T[:3, 0]
    across = heading - (heading @ u) * u
    if np.linalg.norm(across) > 1e-9 * np.linalg.norm(heading):
        a = across / np.linalg.norm(across)
        T[:3, 1] = a
        T[:3, 2] = np.cross(u, a)
    return T
