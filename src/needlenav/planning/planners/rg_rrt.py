"""RG-RRT: reachability-guided RRT with circular-arc edges (Patil & Alterovitz, BioRob 2010).

The baseline of thesis §2.3.3 / §3.2.2 / §3.4.2 (Fig. 3.7). An RRT in the needle's state
space: a node is a pose (position p, unit heading t) — with a duty-cycled needle the roll
only picks the plane of the next arc, so (p, t) is all the tree has to remember. The root
is the entry pose (EP, t₀); every edge, the root's included, is the constant-curvature arc
that leaves its node tangent to the node's heading and ends at the sample q. With
d = q − p, its curvature and length are

    κ(q) = 2 ‖d − (d·t) t‖ / ‖d‖²,        L(q) = 2 φ / κ  with φ = ∠(t, d)   (L = ‖d‖ if κ = 0)

(the chord d subtends the angle 2φ at the centre), and the heading at q is t reflected in
the chord: t_q = 2 (t·d̂) d̂ − t. So the tree is tangent-continuous by construction and
every edge has constant curvature ≤ k_max in its own plane.

Reachability guidance (Patil & Alterovitz's distance metric): the reachable set of a node
is R(p, t) = {q : d·t > 0, κ(q) ≤ k_max} — the forward points outside the spindle torus
swept by the circles of radius 1/k_max tangent to t. The distance from a node to q is the
arc length L(q) when q ∈ R(p, t) and ∞ otherwise; a sample is connected to its nearest node
in that metric, and a sample that no node reaches is rejected (it costs one sample of the
budget). There is no maximum edge length (thesis §3.4.2: "No maximum Euclidean distance is
considered for arc reachability in the RG-RRT"): the edge is the whole arc to q. As in any
RRT, an edge that collides is dropped (the sample is spent) and no other node is tried.

The goal: TP is offered as the sample with probability 10 % (thesis §3.4.2, all methods);
it is reached when TP lies in the reachable set of its nearest node and that arc is free —
the arc then ends exactly at TP (a point target, where the paper has a goal region). The
first such arc ends the search (RG-RRT is an RRT, not an RRT*): the path is not optimised.

The root heading (the paper roots the tree at a given start configuration; the thesis's
queries give EP and TP only): t₀ is drawn once per run, uniformly by solid angle in the cone
of half-angle α about the EP→TP axis u, with

    sin α = min(1, k_max ‖TP − EP‖ / 2).

That is the thesis's insertion range θ ∈ [−π/2, π/2] about EP→TP (§3.3.2, the KSV's
"feasible space": the tip "can be oriented at any θ ... without preventing the possibility
for the needle tip to reach the TP"), kept to the headings that do not prevent it: for a
heading at angle θ from u, κ(TP) = 2 sin θ / ‖TP − EP‖, so TP lies in the root's reachable set
exactly when θ ≤ α; from a heading outside the cone TP lies inside the root's torus, which
forward arcs leave only by looping around (far longer than the thesis's paths, and "not
considered as far-fetched" there). It is uniform on the θ-range conditioned on that. (The
EP→TP axis itself was rejected: on it TP is on the root's heading line, so every free chord
is returned as a zero-curvature root arc — the straight chord, which the thesis's RG-RRT
never was: median k_max 0.01 mm⁻¹, l̂ 2.92 %. For a heading uniform in this cone the single
root arc to TP has median θ with cos θ = (1 + cos α)/2; at the thesis's median ‖TP − EP‖ of
78 mm and k_max 0.014 mm⁻¹ that is θ ≈ 23°, κ ≈ 0.010 mm⁻¹ and L/D − 1 = θ/sin θ − 1 ≈ 2.8 %.)
The straight chord can occur only as a zero-curvature arc (probability 0 for the root).
A start pose must let the needle in: the heading is redrawn (from the same generator, at most
100 draws, then the last is kept) while the straight lead of ℓ₀ mm along it is not free, with
ℓ₀² k_max / 2 = 0.1 mm (ℓ₀ = 3.8 mm at 0.014 mm⁻¹): every root arc stays within the
verification step (0.1 mm) of that lead, so a blocked lead leaves the tree almost no edge
and the run would be spent on a start no surgeon would choose (entry points on the built-in
brain lie on the cortex next to obstacles, often with surface clearance of a few tenths of
a millimetre: at one of L1's, 54 % of the cone's headings are blocked within 5 mm).
So the heading is uniform on the cone's headings whose lead is free. ``root_lead_mm = 0``
turns this off (the plain draw).

Other choices the thesis and the paper leave open:
- samples are uniform in the axis-aligned bounding box of the workspace and redrawn until
  one is free (in the workspace with surface clearance ≥ 0), like drawing from the thesis's
  grid of brain points; the budget counts those free samples and the goal samples
  (``max_samples`` = 1000, the thesis's "upper limit of 1000 samples ... for all
  algorithms"). A box with no free point in 100 000 draws ends the search;
- collisions use :class:`~needlenav.planning.validity.FreeSpace` (margin 0, the contract
  test) on the polyline the path will carry for the arc — its points at most 0.5 mm apart
  (equal angle steps) — sampled every 0.1 mm, which is the verification of CONTRACTS §2;
- the returned points carry Menger curvature exactly κ inside an arc; at a join the
  triangle (last point before the node, the node, first point after) mixes two arcs, so an
  edge is also accepted only when that triangle's Menger curvature is ≤ k_max (first-order
  it is a weighted mean of the two curvature vectors, so this rarely bites). Then the
  verification's Menger test passes by construction.

What it gives (built-in brain, the bench's 10 queries x 20 entry points, k_max 0.014 mm⁻¹):
the root is nearly always the node nearest TP that reaches it (other nodes' headings, set by
arcs to random samples, seldom point at TP within κ ≤ k_max), so 80 of 82 paths were the
single root arc: median k_max 0.0095 mm⁻¹, l̂ 1.9 %, FR 57.5 % (median over areas; thesis
0.01 mm⁻¹, 2.92 %, 33.7 %), no straight chord, ~0.9 s per entry point.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ...errors import NoFeasiblePathError
from ...geometry.polyline import densify, triangle_curvature
from ..pose_arcs import arc_point, arc_to
from ..problem import PathResult, PlanningProblem
from ..reachability import reachable_cone_half_angle, sample_cone_heading
from ..validity import FreeSpace
from ..verify import VERIFY_STEP_MM

OUTPUT_SPACING_MM = 0.5
MAX_FREE_DRAWS = 100_000  # draws of the box without a free point before the search gives up
MAX_ROOT_DRAWS = 100  # root headings drawn before the last one is kept (blocked lead or not)
ROOT_LEAD_DEVIATION_MM = 0.1  # the verification step: how far a root arc may stray from its lead


def root_lead_length(kmax: float) -> float:
    """ℓ₀ (mm): the length over which every arc of curvature ≤ k_max stays within 0.1 mm (the
    verification step) of its tangent line, ℓ₀²·k_max / 2 = 0.1 mm (3.8 mm at 0.014 mm⁻¹)."""
    return float(np.sqrt(2.0 * ROOT_LEAD_DEVIATION_MM / kmax))


def reachable_arcs(p: np.ndarray, t: np.ndarray, q: np.ndarray, kmax: float):
    """Arcs from poses (p ndarray(N,3), unit t ndarray(N,3)) to one point q ndarray(3)
    (:func:`..pose_arcs.arc_to`).

    Returns (reachable bool ndarray(N), curvature ndarray(N) mm^-1, length ndarray(N) mm):
    reachable = d·t > 0 and κ ≤ kmax (and q ≠ p), κ and L as in the module docstring.
    """
    kappa, _, length, along = arc_to(p, t, q)
    dist = np.linalg.norm(q - p, axis=1)
    return (along > 0) & (kappa <= kmax) & (dist > 1e-9), kappa, length


def sample_arc(p: np.ndarray, t: np.ndarray, q: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points ndarray(M,3) along the arc p(tangent t) -> q, p excluded, q included (exactly);
    and the unit heading ndarray(3) at q.

    M = ceil(L / spacing) equal arc-length steps, so consecutive points (chords) are at most
    ``spacing`` apart (:func:`..pose_arcs.arc_point`).
    """
    k, n, L, _ = arc_to(p, t, q)
    m = max(int(np.ceil(float(L) / spacing)), 1)
    pts, tangents = arc_point(p, t, n, k, float(L) * np.arange(1, m + 1) / m)
    pts[-1] = q
    return pts, tangents[-1] / np.linalg.norm(tangents[-1])


@dataclass(frozen=True)
class RGRRTPlanner:
    """Reachability-guided RRT with circular-arc edges (see the module docstring).

    ``goal_bias``: probability that TP is the sample; ``max_samples``: the budget of
    samples (free workspace samples and goal samples, reachable or not); ``root_lead_mm``:
    the lead ℓ₀ that a root heading must have free (None: :func:`root_lead_length`; 0: none).
    """

    goal_bias: float = 0.10
    max_samples: int = 1000
    root_lead_mm: float | None = None
    name: str = "rg-rrt"
    curvature_bounded: bool = True

    def plan(self, problem: PlanningProblem, rng) -> PathResult:
        rng = np.random.default_rng(rng)
        t0 = time.perf_counter()
        kmax = problem.needle.kmax_per_mm
        ep = np.asarray(problem.entry, float)
        tp = np.asarray(problem.target, float)
        if ep.shape != (3,) or tp.shape != (3,) or not (np.all(np.isfinite(ep)) and np.all(np.isfinite(tp))):
            raise NoFeasiblePathError("rg-rrt: entry and target must be finite 3-vectors")
        if np.linalg.norm(tp - ep) < 1e-9:
            raise NoFeasiblePathError("rg-rrt: the entry point coincides with the target")
        free = FreeSpace(problem)
        if not free.points_free(tp[None])[0]:
            raise NoFeasiblePathError("rg-rrt: the target is not free (surface clearance < 0 or outside the workspace)")
        if not free.points_free(ep[None])[0]:
            raise NoFeasiblePathError("rg-rrt: the entry point is not free")
        lo, hi = (np.asarray(v, float) for v in problem.scene.workspace_box)

        cap = self.max_samples + 1
        pos = np.empty((cap, 3))
        head = np.empty((cap, 3))
        before = np.full((cap, 3), np.nan)  # the output point before each node (none at the root)
        parent = np.full(cap, -1, dtype=np.int64)
        edges: list[np.ndarray | None] = [None]  # each node's arc points (parent excluded)
        lead = root_lead_length(kmax) if self.root_lead_mm is None else float(self.root_lead_mm)
        heading0, draws = sample_cone_heading(ep, tp, kmax, rng), 1
        while lead > 0 and draws < MAX_ROOT_DRAWS and not free.points_free(
                densify(np.vstack([ep, ep + lead * heading0]), VERIFY_STEP_MM)).all():
            heading0, draws = sample_cone_heading(ep, tp, kmax, rng), draws + 1
        pos[0], head[0] = ep, heading0
        n = 1
        goal_node = -1
        samples = unreachable = collided = kinked = 0
        while samples < self.max_samples:
            is_goal = rng.random() < self.goal_bias
            q = tp if is_goal else self._free_sample(free, lo, hi, rng)
            samples += 1
            reach, _, length = reachable_arcs(pos[:n], head[:n], q, kmax)
            if not reach.any():
                unreachable += 1
                continue
            dist = np.where(reach, length, np.inf)
            j = int(np.argmin(dist))
            pts, hq = sample_arc(pos[j], head[j], q, OUTPUT_SPACING_MM)
            if j > 0 and triangle_curvature(before[j], pos[j], pts[0]) > kmax:
                kinked += 1
                continue
            if not free.points_free(densify(np.vstack([pos[j][None], pts]), VERIFY_STEP_MM)).all():
                collided += 1
                continue
            pos[n], head[n], parent[n] = q, hq, j
            before[n] = pts[-2] if len(pts) > 1 else pos[j]
            edges.append(pts)
            n += 1
            if is_goal:
                goal_node = n - 1
                break
        t_search = time.perf_counter() - t0
        info = {"samples": samples, "vertices": n, "rejected_unreachable": unreachable,
                "rejected_collision": collided, "rejected_join": kinked,
                "root_heading": heading0.tolist(), "root_draws": draws,
                "root_angle_deg": float(np.degrees(np.arccos(np.clip(heading0 @ (tp - ep) / np.linalg.norm(tp - ep),
                                                                     -1.0, 1.0)))),
                "root_cone_deg": float(np.degrees(reachable_cone_half_angle(ep, tp, kmax)))}
        if goal_node < 0:
            raise NoFeasiblePathError(f"rg-rrt: no free arc reached the target within {self.max_samples} samples "
                                      f"({n - 1} vertices, {unreachable} samples unreachable, "
                                      f"{collided} arcs in collision)")
        chain = []
        v = goal_node
        while v > 0:
            chain.append(v)
            v = int(parent[v])
        chain.reverse()
        path = np.concatenate([ep[None]] + [edges[v] for v in chain])
        info["arcs"] = len(chain)
        return PathResult(points=path, curve=None, timing_s={"search": t_search}, info=info)

    @staticmethod
    def _free_sample(free: FreeSpace, lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """A point uniform in the box [lo, hi] that is free (redrawn until it is)."""
        for _ in range(MAX_FREE_DRAWS):
            q = rng.uniform(lo, hi)
            if free.points_free(q[None])[0]:
                return q
        raise NoFeasiblePathError(f"rg-rrt: no free point in {MAX_FREE_DRAWS} draws of the workspace box")
