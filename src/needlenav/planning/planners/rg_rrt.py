"""RG-RRT: reachability-guided RRT with circular-arc edges (Patil & Alterovitz 2010).

The baseline of thesis §2.3.3 / §3.2.2 / §3.4.2. The tree grows from the entry point EP; a
node is a pose (position p, unit heading t). An edge from a node to a sample q is the
circular arc that leaves p tangent to t and passes through q. With d = q - p, its
curvature and length are

    κ(q) = 2 ‖d − (d·t) t‖ / ‖d‖²,        L(q) = 2 φ / κ  with φ = ∠(t, d)   (L = ‖d‖ if κ = 0)

(the chord d subtends the angle 2φ at the centre), and the heading at q is t reflected in
the chord: t_q = 2 (t·d̂) d̂ − t.

Reachability guidance: the reachable set of a node is R(p, t) = {q : d·t > 0, κ(q) ≤ k_max}
(forward arcs of curvature within the needle's). A sample is connected to the node that
reaches it with the shortest arc (L); a sample outside every node's reachable set is not
connected to any (it is dropped, which is the reachability-guided rejection). There is no
maximum edge length (thesis §3.4.2). The TP is offered as the sample with probability
10 %; at most 1000 samples are drawn; the first arc that reaches TP with clearance ends the
search (RG-RRT is an RRT, not an RRT*).

Choices the thesis leaves open:
- the root has no fixed heading: the needle may be inserted in any direction within
  θ ∈ [−π/2, π/2] of EP→TP (thesis §3.3.2), so EP connects to a sample in that half-space by
  a straight segment, which fixes the child's heading along it. (A root heading fixed along
  EP→TP was tried: it rules out the single tilted arc that avoids an obstacle on the axis,
  and failed on every seed of a sphere-on-axis test.);
- when TP is the sample, every node that reaches it is tried in order of path length until
  one arc is free (for other samples the best 8), since reaching TP exactly is the rare
  event that ends the search.
- samples are uniform in the axis-aligned bounding box of the workspace mask, kept when they
  lie in the workspace with surface clearance ≥ 0 (Patil & Alterovitz sample the workspace);
- an arc is accepted when the polyline the path will carry for it (its points every 0.5 mm)
  has surface clearance ≥ 0 and stays in the workspace at samples every 0.1 mm — the
  verification of CONTRACTS §2 itself. (Checking the arc every 0.25 mm let a chord graze a
  mask voxel's corner unseen: a returned path then failed the verification.)

The returned path is tangent-continuous with piece-wise constant curvature ≤ k_max.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ...errors import NoFeasiblePathError
from ...geometry.frames import chord_axis
from ...geometry.polyline import densify
from ..problem import PathResult, PlanningProblem
from ..verify import VERIFY_STEP_MM

OUTPUT_SPACING_MM = 0.5


def arc_to(p: np.ndarray, t: np.ndarray, q: np.ndarray, kmax: float):
    """Arcs from poses (p ndarray(N,3), t ndarray(N,3)) to one point q ndarray(3).

    Returns (reachable bool ndarray(N), curvature ndarray(N), length ndarray(N)).
    """
    d = q - p
    dist = np.linalg.norm(d, axis=1)
    along = np.einsum("ij,ij->i", d, t)
    perp = np.linalg.norm(d - along[:, None] * t, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        kappa = np.where(dist > 0, 2.0 * perp / np.maximum(dist, 1e-12) ** 2, np.inf)
        phi = np.arctan2(perp, along)
        length = np.where(kappa > 1e-12, 2.0 * phi / np.maximum(kappa, 1e-300), dist)
    reachable = (along > 0) & (kappa <= kmax) & (dist > 1e-9)
    return reachable, kappa, length


def sample_arc(p: np.ndarray, t: np.ndarray, q: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points ndarray(M,3) along the arc p(tangent t) -> q, p excluded, q included; heading at q."""
    d = q - p
    dist = np.linalg.norm(d)
    along = float(d @ t)
    perp_vec = d - along * t
    perp = np.linalg.norm(perp_vec)
    kappa = 2.0 * perp / dist**2
    if kappa < 1e-9:
        n = max(int(np.ceil(dist / spacing)), 1)
        s = np.arange(1, n + 1) / n
        return p + s[:, None] * d, d / dist
    normal = perp_vec / perp
    r = 1.0 / kappa
    phi = np.arctan2(perp, along)
    length = 2.0 * phi * r
    n = max(int(np.ceil(length / spacing)), 1)
    theta = (np.arange(1, n + 1) / n) * 2.0 * phi
    pts = p + r * np.sin(theta)[:, None] * t + r * (1.0 - np.cos(theta))[:, None] * normal
    pts[-1] = q
    dhat = d / dist
    heading = 2.0 * (t @ dhat) * dhat - t
    return pts, heading / np.linalg.norm(heading)


@dataclass(frozen=True)
class RGRRTPlanner:
    """Reachability-guided RRT with circular-arc edges (see the module docstring)."""

    goal_bias: float = 0.10
    max_samples: int = 1000
    name: str = "rg-rrt"
    curvature_bounded: bool = True

    def plan(self, problem: PlanningProblem, rng) -> PathResult:
        rng = np.random.default_rng(rng)
        t0 = time.perf_counter()
        kmax = problem.needle.kmax_per_mm
        ep = np.asarray(problem.entry, float)
        tp = np.asarray(problem.target, float)
        lo, hi = problem.scene.workspace_box
        cap = self.max_samples + 1
        pos = np.empty((cap, 3))
        head = np.empty((cap, 3))
        cost = np.empty(cap)
        parent = np.full(cap, -1, dtype=np.int64)
        axis, _ = chord_axis(ep, tp)
        pos[0], head[0], cost[0] = ep, axis, 0.0
        n = 1
        goal_node = -1
        samples = 0
        while samples < self.max_samples:
            samples += 1
            is_goal = rng.random() < self.goal_bias
            q = tp if is_goal else rng.uniform(lo, hi)
            if not is_goal and not problem.scene.is_free(q[None], problem.needle.radius_mm)[0]:
                continue
            # root: a straight segment into the forward half-space; other nodes: forward arcs <= kmax
            reach, _, length = arc_to(pos[1:n], head[1:n], q, kmax)
            d_root = q - ep
            root_len = float(np.linalg.norm(d_root))
            root_ok = root_len > 1e-9 and float(d_root @ axis) > 0
            total = np.concatenate([[root_len if root_ok else np.inf], np.where(reach, cost[1:n] + length, np.inf)])
            order = np.argsort(total, kind="stable")
            best = -1
            for cand in (order if is_goal else order[:8]):
                if not np.isfinite(total[cand]):
                    break
                start = ep if cand == 0 else pos[cand]
                pts, hq = sample_arc(start, d_root / root_len if cand == 0 else head[cand], q, OUTPUT_SPACING_MM)
                if problem.scene.is_free(densify(np.vstack([start[None], pts]), VERIFY_STEP_MM),
                                         problem.needle.radius_mm).all():
                    best = cand
                    break
            if best < 0:
                continue
            pos[n], head[n], cost[n], parent[n] = q, hq, total[best], best
            n += 1
            if is_goal:
                goal_node = n - 1
                break
        t_search = time.perf_counter() - t0
        if goal_node < 0:
            raise NoFeasiblePathError(f"rg-rrt: no arc reached the target within {self.max_samples} samples "
                                      f"({n - 1} vertices)")
        chain = []
        v = goal_node
        while v >= 0:
            chain.append(v)
            v = parent[v]
        chain.reverse()
        points = [ep[None]]
        for a, b in zip(chain[:-1], chain[1:]):
            start_heading = (pos[b] - ep) / np.linalg.norm(pos[b] - ep) if a == 0 else head[a]
            points.append(sample_arc(pos[a], start_heading, pos[b], OUTPUT_SPACING_MM)[0])
        path = np.concatenate(points)
        return PathResult(points=path, curve=None,
                          timing_s={"search": t_search, "total": time.perf_counter() - t0},
                          info={"samples": samples, "vertices": n, "arcs": len(chain) - 1})
