"""Raw paths by RRT* over a grid of free samples (thesis §3.3.2).

The search region is pluggable: the KSV planner feeds the RRT* with the free grid points
of its kinematic search volume; the ellipsoidal baseline feeds the same RRT* with an
ellipsoid that grows. Everything region-specific lives in a *sample stream* object.

Sample stream protocol (duck-typed, see :class:`SampleStream`)::

    stream.draw(rng) -> ndarray(3) | None    # next sample (world mm); None = exhausted
    stream.notify(event: TreeEvent) -> None  # after every RRT* iteration

:class:`GridSampler` is the stream of thesis §3.3.2: the points of an evenly spaced grid
(1.3 mm, anchored at the scene's first voxel centre, world axes) that lie inside a
*region* (anything with ``contains(points) -> bool`` and ``bounds() -> (lo, hi)``),
in free space (surface clearance >= the safety margin) and inside the workspace, handed
out in a random order. ``GridSampler.set_region(region)`` swaps the region mid-search
(points already handed out are not repeated), which is all a growing ellipsoid needs:
in ``notify`` count the vertices added without reaching TP and call ``set_region`` with
a bigger ellipsoid.

The RRT* (:func:`grow_raw_paths`), per iteration:

1. with probability ``goal_bias`` (10 %) the sample is TP, otherwise ``stream.draw``;
2. a sample farther than ``max_edge_mm`` (40 mm) from its nearest vertex is steered
   onto the segment towards it at 40 mm (the thesis's "maximum Euclidean distance
   between the sample and the closest vertex"); the steered point must be free;
3. choose parent: among the vertices within ``max_edge_mm``, the one giving the
   shortest path to EP whose straight edge is free (edges checked lazily, best first,
   at most the 48 best; a sample none of them sees is dropped);
4. rewire: every vertex within reach whose path to EP gets shorter through the new
   vertex, with a free edge, is re-parented (costs propagated to its subtree);
5. whenever the path EP -> TP gets shorter it is recorded as sol_j;
   stop at ``max_solutions`` (N_sol^max = 20) paths, ``max_samples`` (1000) samples, or
   when the stream runs dry.

TP is never a parent (no path passes through the target). An edge is free when every
point on it, sampled at most ``edge_step_mm`` apart, has surface clearance >= the
safety margin d_safe(q) and lies inside the workspace (see
:class:`~needlenav.planning.validity.FreeSpace`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .problem import PlanningProblem
from .validity import FreeSpace


@dataclass(frozen=True)
class RRTStarParams:
    """RRT* settings (thesis §3.3.2 / §3.4.2 values as defaults)."""

    max_samples: int = 1000
    max_edge_mm: float = 40.0
    goal_bias: float = 0.1
    max_solutions: int = 20
    edge_step_mm: float = 0.5
    grid_spacing_mm: float = 1.3


@dataclass(frozen=True)
class TreeEvent:
    """What the tree did in one iteration, for sample streams that adapt (growing ellipsoid)."""

    iteration: int
    n_vertices: int
    added: bool
    goal_reached: bool


class SampleStream(Protocol):
    def draw(self, rng: np.random.Generator) -> np.ndarray | None: ...

    def notify(self, event: TreeEvent) -> None: ...


def grid_points_in(region, scene, spacing_mm: float) -> np.ndarray:
    """ndarray(N,3): points of the world-axis grid (``spacing_mm``, anchored at the scene's
    first voxel centre) inside ``region``'s box and ``region``, in a fixed order."""
    origin = scene.obstacles.voxel_to_world(np.zeros(3))
    lo, hi = region.bounds()
    i0 = np.floor((lo - origin) / spacing_mm).astype(int)
    i1 = np.ceil((hi - origin) / spacing_mm).astype(int)
    axes = [origin[d] + spacing_mm * np.arange(i0[d], i1[d] + 1) for d in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return grid[region.contains(grid)]


class GridSampler:
    """The free grid points of a region, in random order (thesis §3.3.2)."""

    def __init__(self, problem: PlanningProblem, region, free: FreeSpace, spacing_mm: float = 1.3):
        self.problem = problem
        self.free = free
        self.spacing_mm = float(spacing_mm)
        self._drawn: set[tuple[int, int, int]] = set()
        self._queue = np.zeros((0, 3))
        self._pos = 0
        self._origin = problem.scene.obstacles.voxel_to_world(np.zeros(3))
        self.region = None
        self.set_region(region)

    def _keys(self, pts: np.ndarray) -> np.ndarray:
        return np.rint((pts - self._origin) / self.spacing_mm).astype(np.int64)

    def set_region(self, region) -> None:
        """Use ``region`` from now on; points already drawn are not offered again.

        The new points are put in a random order when first drawn (the order is fixed by
        the rng passed to :meth:`draw`, so the stream stays reproducible)."""
        self.region = region
        pts = grid_points_in(region, self.problem.scene, self.spacing_mm)
        if len(pts):
            pts = pts[self.free.points_free(pts)]
        if self._drawn and len(pts):
            keys = self._keys(pts)
            keep = np.array([tuple(k) not in self._drawn for k in keys], dtype=bool)
            pts = pts[keep]
        self._pending = pts
        self._queue = np.zeros((0, 3))
        self._pos = 0

    @property
    def size(self) -> int:
        """Points not yet handed out."""
        return len(self._pending) + len(self._queue) - self._pos

    def draw(self, rng: np.random.Generator) -> np.ndarray | None:
        if self._pending is not None and len(self._pending):
            self._queue = self._pending[rng.permutation(len(self._pending))]
            self._pending = np.zeros((0, 3))
            self._pos = 0
        if self._pos >= len(self._queue):
            return None
        point = self._queue[self._pos]
        self._pos += 1
        self._drawn.add(tuple(self._keys(point[None])[0]))
        return point

    def notify(self, event: TreeEvent) -> None:
        pass


class _Tree:
    """Vertices, parents, costs-to-come and children of the RRT*."""

    def __init__(self, root: np.ndarray, capacity: int):
        self.points = np.empty((capacity, 3))
        self.parent = np.full(capacity, -1, dtype=np.int64)
        self.cost = np.full(capacity, np.inf)
        self.children: list[list[int]] = []
        self.n = 0
        self.add(root, -1, 0.0)

    def add(self, point: np.ndarray, parent: int, cost: float) -> int:
        i = self.n
        self.points[i] = point
        self.parent[i] = parent
        self.cost[i] = cost
        self.children.append([])
        if parent >= 0:
            self.children[parent].append(i)
        self.n += 1
        return i

    def reparent(self, v: int, new_parent: int, new_cost: float) -> None:
        old = self.parent[v]
        if old >= 0:
            self.children[old].remove(v)
        self.parent[v] = new_parent
        self.children[new_parent].append(v)
        delta = new_cost - self.cost[v]
        stack = [v]
        while stack:  # costs of the whole subtree drop by the same amount
            w = stack.pop()
            self.cost[w] += delta
            stack.extend(self.children[w])

    def path_to(self, v: int) -> np.ndarray:
        idx = []
        while v >= 0:
            idx.append(v)
            v = self.parent[v]
        return self.points[idx[::-1]].copy()


def grow_raw_paths(problem: PlanningProblem, sampler: SampleStream, rng, params: RRTStarParams = RRTStarParams(),
                   free: FreeSpace | None = None) -> list[np.ndarray]:
    """Raw piece-wise linear paths EP -> TP, each shorter than the one before.

    ``problem``: entry, target, scene, needle. ``sampler``: a sample stream (protocol in
    the module docstring), e.g. ``GridSampler(problem, KinematicSearchVolume.build(...),
    free)``. ``rng``: seed or Generator. ``free``: the free-space test (default: surface
    clearance >= 0 and inside the workspace).

    Returns ``list[ndarray(K,3)]`` (K >= 2, entry first, target last), in the order found
    (so the last is the shortest); empty when TP was never connected.
    """
    rng = np.random.default_rng(rng)
    free = free or FreeSpace(problem)
    entry = np.asarray(problem.entry, dtype=float)
    target = np.asarray(problem.target, dtype=float)
    tree = _Tree(entry, params.max_samples + 2)
    goal = -1
    best = np.inf
    solutions: list[np.ndarray] = []
    reach = params.max_edge_mm
    step = params.edge_step_mm

    for it in range(params.max_samples):
        is_goal = rng.random() < params.goal_bias
        if is_goal:
            sample = target
        else:
            sample = sampler.draw(rng)
            if sample is None:
                break
        added = False
        pts = tree.points[: tree.n]
        d = np.linalg.norm(pts - sample, axis=1)
        if goal >= 0:
            d[goal] = np.inf  # TP is never a parent
        nearest = int(np.argmin(d))
        if is_goal and goal >= 0:
            _improve_goal(tree, goal, free, reach, step)
        elif d[nearest] > 1e-9:
            if d[nearest] > reach:  # steer towards the sample
                sample = pts[nearest] + (sample - pts[nearest]) * (reach / d[nearest])
                is_goal = False
                d = np.linalg.norm(pts - sample, axis=1)
                if goal >= 0:
                    d[goal] = np.inf
                if not free.points_free(sample[None])[0]:
                    sampler.notify(TreeEvent(it, tree.n, False, goal >= 0))
                    continue
            parent, cost = _choose_parent(tree, sample, d, free, reach, step)
            if parent >= 0:
                v = tree.add(sample, parent, cost)
                added = True
                if is_goal:
                    goal = v
                else:
                    _rewire(tree, v, free, reach, step)
        if goal >= 0 and tree.cost[goal] < best - 1e-9:
            best = tree.cost[goal]
            solutions.append(tree.path_to(goal))
            if len(solutions) >= params.max_solutions:
                break
        sampler.notify(TreeEvent(it, tree.n, added, goal >= 0))
    return solutions


def _choose_parent(tree, sample, d, free, reach, step, chunk: int = 16, limit: int = 48) -> tuple[int, float]:
    near = np.flatnonzero(d <= reach)
    if len(near) == 0:
        return -1, np.inf
    through = tree.cost[near] + d[near]
    # the best `limit` candidates only: a sample none of them can see is dropped (it lies
    # behind an obstacle; checking hundreds of hopeless edges made failed searches slow)
    order = near[np.argsort(through, kind="stable")][:limit]
    for start in range(0, len(order), chunk):
        cand = order[start:start + chunk]
        ok = free.edges_free(tree.points[cand], np.repeat(sample[None], len(cand), axis=0), step)
        if ok.any():
            p = int(cand[np.argmax(ok)])
            return p, float(tree.cost[p] + d[p])
    return -1, np.inf


def _rewire(tree, v, free, reach, step) -> None:
    n = tree.n - 1  # vertices before v (TP included: it may get a shorter way in)
    dv = np.linalg.norm(tree.points[:n] - tree.points[v], axis=1)
    new_cost = tree.cost[v] + dv
    cand = np.flatnonzero((dv <= reach) & (new_cost < tree.cost[:n] - 1e-9))
    cand = cand[cand != 0]
    if len(cand) == 0:
        return
    ok = free.edges_free(np.repeat(tree.points[v][None], len(cand), axis=0), tree.points[cand], step)
    for w in cand[ok]:
        c = tree.cost[v] + dv[w]
        if c < tree.cost[w] - 1e-9:  # still better (an earlier rewire may have improved w)
            tree.reparent(int(w), v, float(c))


def _improve_goal(tree, goal, free, reach, step) -> None:
    target = tree.points[goal]
    pts = tree.points[: tree.n]
    d = np.linalg.norm(pts - target, axis=1)
    d[goal] = np.inf
    through = tree.cost[: tree.n] + d
    near = np.flatnonzero((d <= reach) & (through < tree.cost[goal] - 1e-9))
    if len(near) == 0:
        return
    order = near[np.argsort(through[near], kind="stable")]
    ok = free.edges_free(tree.points[order], np.repeat(target[None], len(order), axis=0), step)
    if ok.any():
        p = int(order[np.argmax(ok)])
        tree.reparent(goal, p, float(through[p]))
