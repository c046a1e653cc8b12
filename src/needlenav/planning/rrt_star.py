"""Raw paths by RRT* over a grid of free samples (thesis §3.3.2).

The search region is pluggable: the KSV planner feeds the RRT* with the free grid points
of its kinematic search volume; the ellipsoidal baseline feeds the same RRT* with an
ellipsoid that grows. Everything region-specific lives in a *sample stream* object.

Sample stream protocol (duck-typed, see :class:`SampleStream`)::

    stream.draw(rng) -> ndarray(3) | None    # next sample (world mm); None = exhausted
    stream.notify(event: TreeEvent) -> None  # after every RRT* iteration
    stream.block_size: int                   # optional (default 1): samples it may hand out
                                             # before it is notified of their iterations
    stream.draw_many(rng, count) -> ndarray(m, 3)  # optional: m <= count samples at once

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

Speed: the iterations run compiled (numba, :func:`_grow_block`) on a tree held in arrays
(children as linked lists), with brute-force nearest vertices (<= 1002 of them: a KD-tree
would not pay for itself) and edge checks that stop at the first blocked point
(:func:`~needlenav.planning.validity.edge_free_margin`). The random draws come in blocks:
per block, the goal-bias draws first, then the stream's samples for the non-goal
iterations; a stream that adapts to the tree (the growing ellipsoid) keeps
``block_size = 1`` and is notified after every iteration, the grid sampler hands out all
its samples at once. The compiled block returns after every iteration that shortens the
path to TP, so each sol_j is recorded before the tree changes again.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numba
import numpy as np

from .problem import PlanningProblem
from .validity import FreeSpace, edge_free_margin, point_free_margin

_PARENT_CANDIDATES = 48  # choose-parent checks the edges of at most this many best candidates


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

    block_size = 1 << 30  # the stream never adapts: the RRT* may draw all its samples at once

    def __init__(self, problem: PlanningProblem, region, free: FreeSpace, spacing_mm: float = 1.3):
        self.problem = problem
        self.free = free
        self.spacing_mm = float(spacing_mm)
        self._drawn: set[int] = set()  # grid keys handed out (see _keys)
        self._queue = np.zeros((0, 3))
        self._pos = 0
        self._origin = problem.scene.obstacles.voxel_to_world(np.zeros(3))
        self.region = None
        self.set_region(region)

    def _keys(self, pts: np.ndarray) -> np.ndarray:
        """One int64 per grid point (its integer grid coordinates, packed 21 bits each)."""
        ijk = np.rint((np.atleast_2d(pts) - self._origin) / self.spacing_mm).astype(np.int64) + (1 << 20)
        return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]

    def set_region(self, region) -> None:
        """Use ``region`` from now on; points already drawn are not offered again.

        The new points are put in a random order when first drawn (the order is fixed by
        the rng passed to :meth:`draw`, so the stream stays reproducible)."""
        self.region = region
        pts = grid_points_in(region, self.problem.scene, self.spacing_mm)
        if len(pts):
            pts = pts[self.free.points_free(pts)]
        if self._drawn and len(pts):
            pts = pts[~np.isin(self._keys(pts), np.fromiter(self._drawn, dtype=np.int64))]
        self._pending = pts
        self._queue = np.zeros((0, 3))
        self._pos = 0

    @property
    def size(self) -> int:
        """Points not yet handed out."""
        return len(self._pending) + len(self._queue) - self._pos

    def draw_many(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """The next ``count`` samples, ndarray(m, 3) with m < count when the stream runs dry."""
        if self._pending is not None and len(self._pending):
            self._queue = self._pending[rng.permutation(len(self._pending))]
            self._pending = np.zeros((0, 3))
            self._pos = 0
        out = self._queue[self._pos:self._pos + max(0, int(count))]
        self._pos += len(out)
        self._drawn.update(self._keys(out).tolist())
        return out

    def draw(self, rng: np.random.Generator) -> np.ndarray | None:
        out = self.draw_many(rng, 1)
        return out[0] if len(out) else None

    def notify(self, event: TreeEvent) -> None:
        pass


@numba.njit(cache=True)
def _add(pts, parent, cost, child, sib, n, point, p, c):
    """Vertex n at ``point`` with parent p and cost-to-come c (children as linked lists)."""
    pts[n, 0], pts[n, 1], pts[n, 2] = point[0], point[1], point[2]
    parent[n], cost[n], child[n] = p, c, -1
    sib[n] = child[p]
    child[p] = n


@numba.njit(cache=True)
def _reparent(parent, cost, child, sib, stack, v, p, c):
    """v gets parent p and cost c; the costs of v's whole subtree drop by the same amount."""
    old = parent[v]
    prev, w = -1, child[old]
    while w != v:  # unlink v from its old parent's children
        prev, w = w, sib[w]
    if prev < 0:
        child[old] = sib[v]
    else:
        sib[prev] = sib[v]
    parent[v] = p
    sib[v] = child[p]
    child[p] = v
    delta = c - cost[v]
    top = 0
    stack[0] = v
    while top >= 0:
        w = stack[top]
        top -= 1
        cost[w] += delta
        u = child[w]
        while u >= 0:
            top += 1
            stack[top] = u
            u = sib[u]


@numba.njit(cache=True)
def _grow_block(samples, is_goal, pts, parent, cost, child, sib, state, best, reach, step, limit, added, n_vertices,
                entry, target, margin, slope, grid, inv, has_mask, mask, radius, occ, fwd, reach_idx, band):
    """Run the RRT* iterations of ``samples`` (is_goal[i]: sample i is TP) on the tree; stop
    after the first iteration that shortens the path to TP (so the caller can record it).

    ``state`` = [n vertices, goal vertex or -1, 1 when the last iteration shortened the path];
    ``best`` = [cost of the shortest path so far]. Writes ``added[i]``/``n_vertices[i]`` per
    iteration; returns the iterations run."""
    stack = np.empty(pts.shape[0], dtype=np.int64)
    d = np.empty(pts.shape[0])
    through = np.empty(pts.shape[0])
    for it in range(samples.shape[0]):
        n, goal = state[0], state[1]
        q = samples[it].copy()
        goal_sample = is_goal[it]
        added[it] = False
        for i in range(n):
            d[i] = np.sqrt((pts[i, 0] - q[0]) ** 2 + (pts[i, 1] - q[1]) ** 2 + (pts[i, 2] - q[2]) ** 2)
        if goal >= 0:
            d[goal] = np.inf  # TP is never a parent
        nearest = np.argmin(d[:n])
        if goal_sample and goal >= 0:
            # TP again: try a shorter way into it (the best `through` first whose edge is free)
            for i in range(n):
                through[i] = cost[i] + d[i] if d[i] <= reach and cost[i] + d[i] < cost[goal] - 1e-9 else np.inf
            for _ in range(n):
                v = np.argmin(through[:n])  # the next best (lowest index on ties, as a stable sort)
                if through[v] == np.inf:
                    break
                if edge_free_margin(pts[v, 0], pts[v, 1], pts[v, 2], q[0], q[1], q[2], step, entry, target, margin,
                                    slope, grid, inv, has_mask, mask, radius, occ, fwd, reach_idx, band):
                    _reparent(parent, cost, child, sib, stack, goal, v, through[v])
                    break
                through[v] = np.inf
        elif d[nearest] > 1e-9:
            if d[nearest] > reach:  # steer towards the sample
                f = reach / d[nearest]
                for k in range(3):
                    q[k] = pts[nearest, k] + (q[k] - pts[nearest, k]) * f
                goal_sample = False
                for i in range(n):
                    d[i] = np.sqrt((pts[i, 0] - q[0]) ** 2 + (pts[i, 1] - q[1]) ** 2 + (pts[i, 2] - q[2]) ** 2)
                if goal >= 0:
                    d[goal] = np.inf
                if not point_free_margin(q[0], q[1], q[2], entry, target, margin, slope, grid, inv, has_mask, mask,
                                         radius, occ, fwd, reach_idx, band):
                    n_vertices[it] = n
                    continue
            # choose parent: the `limit` best through-costs within reach, first with a free edge
            # (selected one at a time: the first candidate's edge is usually free, so this is
            # O(n) where sorting every through-cost was O(n log n) per iteration)
            for i in range(n):
                through[i] = cost[i] + d[i] if d[i] <= reach else np.inf
            p = -1
            for _ in range(min(limit, n)):
                v = np.argmin(through[:n])
                if through[v] == np.inf:
                    break
                if edge_free_margin(pts[v, 0], pts[v, 1], pts[v, 2], q[0], q[1], q[2], step, entry, target, margin,
                                    slope, grid, inv, has_mask, mask, radius, occ, fwd, reach_idx, band):
                    p = v
                    break
                through[v] = np.inf
            if p >= 0:
                _add(pts, parent, cost, child, sib, n, q, p, cost[p] + d[p])
                added[it] = True
                state[0] = n + 1
                if goal_sample:
                    state[1] = n
                else:  # rewire: vertices (TP included, not EP) that get shorter through the new one
                    for w in range(1, n):
                        c = cost[n] + d[w]
                        if d[w] > reach or c >= cost[w] - 1e-9:
                            continue
                        if edge_free_margin(q[0], q[1], q[2], pts[w, 0], pts[w, 1], pts[w, 2], step, entry, target,
                                            margin, slope, grid, inv, has_mask, mask, radius, occ, fwd, reach_idx,
                                            band):
                            _reparent(parent, cost, child, sib, stack, w, n, c)
        n_vertices[it] = state[0]
        goal = state[1]
        if goal >= 0 and cost[goal] < best[0] - 1e-9:
            best[0] = cost[goal]
            state[2] = 1
            return it + 1
    return samples.shape[0]


class _Tree:
    """Vertices, parents, costs-to-come and children (linked lists) of the RRT*, as arrays
    for the compiled iterations (:func:`_grow_block`)."""

    def __init__(self, root: np.ndarray, capacity: int):
        self.points = np.zeros((capacity, 3))
        self.parent = np.full(capacity, -1, dtype=np.int64)
        self.cost = np.full(capacity, np.inf)
        self.child = np.full(capacity, -1, dtype=np.int64)
        self.sib = np.full(capacity, -1, dtype=np.int64)
        self.points[0] = root
        self.cost[0] = 0.0
        self.state = np.array([1, -1, 0], dtype=np.int64)  # vertices, goal vertex, path just shortened
        self.best = np.array([np.inf])

    @property
    def n(self) -> int:
        return int(self.state[0])

    @property
    def goal(self) -> int:
        return int(self.state[1])

    def path_to(self, v: int) -> np.ndarray:
        idx = []
        while v >= 0:
            idx.append(v)
            v = int(self.parent[v])
        return self.points[idx[::-1]].copy()


def _draw(sampler, rng, count: int) -> np.ndarray:
    """Up to ``count`` samples (fewer: the stream ran dry), by ``draw_many`` when the stream has it."""
    if hasattr(sampler, "draw_many"):
        return sampler.draw_many(rng, count)
    out = []
    for _ in range(count):
        point = sampler.draw(rng)
        if point is None:
            break
        out.append(np.asarray(point, dtype=float))
    return np.array(out, dtype=float).reshape(-1, 3)


def grow_raw_paths(problem: PlanningProblem, sampler: SampleStream, rng, params: RRTStarParams = RRTStarParams(),
                   free: FreeSpace | None = None, max_solutions: int | None = None) -> list[np.ndarray]:
    """Raw piece-wise linear paths EP -> TP, each shorter than the one before.

    ``problem``: entry, target, scene, needle. ``sampler``: a sample stream (protocol in
    the module docstring), e.g. ``GridSampler(problem, KinematicSearchVolume.build(...),
    free)``. ``rng``: seed or Generator. ``free``: the free-space test (default: surface
    clearance >= 0 and inside the workspace). ``max_solutions``: stop after that many paths
    (default ``params.max_solutions``; 1 = the first path, as fast as possible).

    Returns ``list[ndarray(K,3)]`` (K >= 2, entry first, target last), in the order found
    (so the last is the shortest); empty when TP was never connected.
    """
    rng = np.random.default_rng(rng)
    free = free or FreeSpace(problem)
    target = np.asarray(problem.target, dtype=float)
    tree = _Tree(np.asarray(problem.entry, dtype=float), params.max_samples + 2)
    args = free.kernel_args()
    wanted = params.max_solutions if max_solutions is None else int(max_solutions)
    block = max(1, int(getattr(sampler, "block_size", 1)))
    solutions: list[np.ndarray] = []
    it = 0
    while it < params.max_samples and len(solutions) < wanted:
        is_goal = rng.random(min(block, params.max_samples - it)) < params.goal_bias
        drawn = _draw(sampler, rng, int((~is_goal).sum()))
        dry = len(drawn) < int((~is_goal).sum())
        if dry:  # the iteration that finds the stream empty ends the search
            is_goal = is_goal[:np.flatnonzero(~is_goal)[len(drawn)]]
        samples = np.empty((len(is_goal), 3))
        samples[is_goal] = target
        samples[~is_goal] = drawn
        done = 0
        while done < len(samples) and len(solutions) < wanted:
            added = np.zeros(len(samples) - done, dtype=np.bool_)
            n_vertices = np.zeros(len(samples) - done, dtype=np.int64)
            ran = _grow_block(samples[done:], is_goal[done:], tree.points, tree.parent, tree.cost, tree.child,
                              tree.sib, tree.state, tree.best, params.max_edge_mm, params.edge_step_mm,
                              _PARENT_CANDIDATES, added, n_vertices, *args)
            for i in range(ran):
                sampler.notify(TreeEvent(it + done + i, int(n_vertices[i]), bool(added[i]), tree.goal >= 0))
            done += ran
            if tree.state[2]:
                tree.state[2] = 0
                solutions.append(tree.path_to(tree.goal))
        it += len(samples)
        if dry:
            break
    return solutions
