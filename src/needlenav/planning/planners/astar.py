"""A*: the resolution-optimal reference of thesis §3.4.2 (Table 3.2).

Search graph: the world-axis lattice of spacing h = 1.3 mm (the grid the KSV raw-path search
samples, thesis §3.3.2) over the bounding box of the workspace, 26-connected. A lattice node
is usable when it lies in the workspace and its surface clearance is at least ``margin_mm``;
by default the margin is the needle radius again — the thesis's "nominal catheter thickness"
as minimum distance (its A* kept d_min = 1.04 mm). Edge cost = Euclidean length
(h, √2 h, √3 h); heuristic = Euclidean distance to the goal node (admissible and consistent,
so the first expansion of the goal is optimal on the lattice).

EP and TP are not lattice nodes: the search runs from the usable node nearest EP whose
straight link to EP keeps surface clearance ≥ 0, to the usable node nearest TP with the same
property, and the path is EP → nodes → TP. If no path exists with the margin, the search is
repeated with margin 0 and ``info["margin_mm"]`` says so.

The lattice path is then string-pulled (:func:`shortcut`): a 26-connected lattice path is up to
~8 % longer than the straight segments it approximates (metrication error), which would
make A* useless as the length reference; each shortcut keeps surface clearance ≥ the margin
(or ≥ the lattice stretch's own minimum where that is lower, near EP and TP), so the result
is the lattice's homotopy class pulled taut. ``info["lattice_length_mm"]`` keeps the raw
lattice length. (The thesis's A* reported l/l_min = 1.017, which suggests the same.)

The result is piece-wise linear: its curvature is not judged (``curvature_bounded = False``)
and A* takes no part in the failure-rate comparison; it is the reference for length and
clearance only.

Kernel: a numba-compiled A* with a binary heap over the flat lattice (``engine="numba"``,
the default). The reference is the same search as Dijkstra through ``scipy.sparse.csgraph``
on the usable nodes (``engine="scipy"``, also taken when the kernel's heap overflows): same
optimum, slower, and a memory cost of 13 edges per node.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import numba
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from ...errors import NoFeasiblePathError
from ...geometry.polyline import densify
from ..problem import PathResult, PlanningProblem
from ..verify import VERIFY_STEP_MM

GRID_MM = 1.3
OUTPUT_SPACING_MM = 0.5

_OFFSETS = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                     if (a, b, c) != (0, 0, 0)], dtype=np.int64)


@numba.njit(cache=True)
def _astar(free, shape, start, goal, offsets, steps, goal_xyz, h):
    n = free.size
    nx, ny, nz = shape[0], shape[1], shape[2]
    g = np.full(n, np.inf)
    parent = np.full(n, -1, np.int64)
    closed = np.zeros(n, np.bool_)
    cap = 4 * n + 1  # lazy deletion: a node is re-pushed when its g improves
    heap_f = np.empty(cap)
    heap_v = np.empty(cap, np.int64)
    size = 0
    g[start] = 0.0
    # push start
    heap_f[0] = 0.0
    heap_v[0] = start
    size = 1
    while size > 0:
        # pop min
        v = heap_v[0]
        size -= 1
        lf, lv = heap_f[size], heap_v[size]
        i = 0
        while True:
            c = 2 * i + 1
            if c >= size:
                break
            if c + 1 < size and heap_f[c + 1] < heap_f[c]:
                c += 1
            if heap_f[c] < lf:
                heap_f[i], heap_v[i] = heap_f[c], heap_v[c]
                i = c
            else:
                break
        heap_f[i], heap_v[i] = lf, lv
        if closed[v]:
            continue
        closed[v] = True
        if v == goal:
            return parent, g[goal], False
        vx = v // (ny * nz)
        vy = (v // nz) % ny
        vz = v % nz
        for k in range(offsets.shape[0]):
            x = vx + offsets[k, 0]
            y = vy + offsets[k, 1]
            z = vz + offsets[k, 2]
            if x < 0 or y < 0 or z < 0 or x >= nx or y >= ny or z >= nz:
                continue
            u = (x * ny + y) * nz + z
            if not free[u] or closed[u]:
                continue
            cand = g[v] + steps[k]
            if cand < g[u]:
                g[u] = cand
                parent[u] = v
                dx = (x - goal_xyz[0]) * h
                dy = (y - goal_xyz[1]) * h
                dz = (z - goal_xyz[2]) * h
                f = cand + np.sqrt(dx * dx + dy * dy + dz * dz)
                if size >= cap:
                    return parent, np.inf, True  # heap full: the caller falls back to Dijkstra
                # push
                i = size
                size += 1
                while i > 0:
                    p = (i - 1) // 2
                    if heap_f[p] > f:
                        heap_f[i], heap_v[i] = heap_f[p], heap_v[p]
                        i = p
                    else:
                        break
                heap_f[i], heap_v[i] = f, u
    return parent, np.inf, False


@dataclass(frozen=True)
class AStarPlanner:
    """Optimal A* on the 1.3 mm lattice (see the module docstring)."""

    margin_mm: float | None = None  # None: the needle radius
    grid_mm: float = GRID_MM
    engine: str = "numba"  # "numba" | "scipy" (the Dijkstra reference)
    shortcut: bool = True  # string-pull the lattice path (see module docstring)
    name: str = "astar"
    curvature_bounded: bool = False

    def __post_init__(self):
        if self.engine not in ("numba", "scipy"):
            raise ValueError(f"astar: engine must be 'numba' or 'scipy', got {self.engine!r}")

    def plan(self, problem: PlanningProblem, rng=None) -> PathResult:
        t0 = time.perf_counter()
        scene, r = problem.scene, problem.needle.radius_mm
        h = self.grid_mm
        lo, shape, grid, sc = _lattice(scene, h, r)
        t_grid = time.perf_counter() - t0
        margin = r if self.margin_mm is None else float(self.margin_mm)
        engine = self.engine
        for m in dict.fromkeys([margin, 0.0]):
            free = sc >= m
            try:
                path, cost = self._search(problem, grid, free, shape, h, lo, engine)
            except NoFeasiblePathError:
                if m == 0.0:
                    raise
                continue
            t_search = time.perf_counter() - t0 - t_grid
            if self.shortcut:
                pulled = shortcut(scene, r, path, m)
                if not _polyline_free(scene, r, pulled):  # a jump checked every 0.25 mm grazed a voxel corner
                    pulled = shortcut(scene, r, path, m, step=VERIFY_STEP_MM)
                path = pulled
            points = densify(path, OUTPUT_SPACING_MM)
            if not _polyline_free(scene, r, points):  # a lattice edge (nodes free, the edge not) left the free space
                if m == 0.0:
                    raise NoFeasiblePathError("astar: the lattice path leaves the workspace or the clearance "
                                              "between lattice nodes")
                continue
            return PathResult(points=points, curve=None,
                              timing_s={"grid": t_grid, "search": t_search,
                                        "shortcut": time.perf_counter() - t0 - t_grid - t_search,
                                        "total": time.perf_counter() - t0},
                              info={"margin_mm": m, "engine": engine, "lattice_nodes": int(free.sum()),
                                    "lattice_length_mm": float(cost), "vertices": len(path)})
        raise NoFeasiblePathError("astar: no lattice path")  # pragma: no cover - loop always returns or raises

    def _search(self, problem, grid, free, shape, h, lo, engine):
        scene, r = problem.scene, problem.needle.radius_mm
        ep, tp = np.asarray(problem.entry, float), np.asarray(problem.target, float)
        start = _attach(scene, r, grid, free, ep)
        goal = _attach(scene, r, grid, free, tp)
        if start is None or goal is None:
            which = "entry" if start is None else "target"
            raise NoFeasiblePathError(f"astar: no usable lattice node can be linked straight to the {which}")
        if engine == "numba":
            steps = np.linalg.norm(_OFFSETS, axis=1) * h
            goal_xyz = np.array(np.unravel_index(goal, tuple(shape)), dtype=np.int64)
            parent, cost, overflow = _astar(free, shape, start, goal, _OFFSETS, steps, goal_xyz, h)
            if overflow:
                chain, cost = _dijkstra(free, shape, start, goal, h)
                chain.reverse()
                return np.vstack([ep, grid[np.asarray(chain)], tp]), cost
            if not np.isfinite(cost):
                raise NoFeasiblePathError("astar: the usable lattice does not connect entry and target")
            chain = [goal]
            while chain[-1] != start:
                chain.append(int(parent[chain[-1]]))
        else:
            chain, cost = _dijkstra(free, shape, start, goal, h)
        chain.reverse()
        nodes = grid[np.asarray(chain)]
        return np.vstack([ep, nodes, tp]), cost


@functools.lru_cache(maxsize=4)
def _lattice(scene, h: float, r: float):
    """(lo, shape, grid ndarray(M,3), surface clearance ndarray(M), -inf outside) of a scene.

    Cached per process (the scene is immutable): every entry point of a benchmark reuses it.
    """
    lo, hi = scene.workspace_box
    shape = np.floor((hi - lo) / h).astype(np.int64) + 1
    axes = [lo[i] + h * np.arange(shape[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    inside = scene.inside_workspace(grid)
    sc = np.full(len(grid), -np.inf)
    sc[inside] = scene.interpolated_surface_clearance(grid[inside], r)  # search lattice; nodes are checked exactly
    for arr in (grid, sc):
        arr.setflags(write=False)
    return lo, shape, grid, sc


def shortcut(scene, r: float, path: np.ndarray, margin: float, step: float = 0.25) -> np.ndarray:
    """Greedy string pulling of a lattice path ndarray(N,3): from each kept vertex, jump to the
    farthest later vertex whose straight segment keeps surface clearance >= min(margin, the
    smallest surface clearance of the lattice stretch it replaces) and stays in the workspace.
    Never lowers d_min below the lattice path's and removes the 26-connectivity detour."""
    sc_nodes = scene.surface_clearance(path, r)
    kept, i, n = [0], 0, len(path)
    while i < n - 1:
        j = n - 1
        while j > i + 1:
            need = min(margin, float(sc_nodes[i:j + 1].min()))
            seg = densify(path[[i, j]], step)
            if scene.is_free(seg, r, need).all():
                break
            j -= 1
        kept.append(j)
        i = j
    return path[kept]


def _polyline_free(scene, r: float, path: np.ndarray) -> bool:
    """The hard constraints of CONTRACTS §2 on the polyline ``path``, sampled every 0.1 mm."""
    return bool(scene.is_free(densify(path, VERIFY_STEP_MM), r).all())


def _attach(scene, r, grid, free, point):
    """Index of the usable lattice node nearest ``point`` with a free straight link, or None."""
    idx = np.flatnonzero(free)
    d = np.linalg.norm(grid[idx] - point, axis=1)
    for j in idx[np.argsort(d)[:64]]:
        if scene.is_free(densify(np.vstack([point, grid[j]]), VERIFY_STEP_MM), r).all():
            return int(j)
    return None


def _dijkstra(free, shape, start, goal, h):
    """The reference search (and the kernel's overflow fallback): Dijkstra on the usable nodes."""
    flat = np.flatnonzero(free)
    local = np.full(free.size, -1, dtype=np.int64)
    local[flat] = np.arange(len(flat))
    xyz = np.stack(np.unravel_index(flat, tuple(shape)), axis=1)
    rows, cols, w = [], [], []
    for off in _OFFSETS[:13]:  # half of the 26 offsets; the graph is undirected
        nb = xyz + off
        ok = np.all((nb >= 0) & (nb < shape), axis=1)
        u = np.ravel_multi_index(nb[ok].T, tuple(shape))
        keep = free[u]
        rows.append(np.flatnonzero(ok)[keep])
        cols.append(local[u[keep]])
        w.append(np.full(int(keep.sum()), np.linalg.norm(off) * h))
    g = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))),
                   shape=(len(flat), len(flat))).tocsr()
    dist, pred = dijkstra(g, directed=False, indices=local[start], return_predecessors=True)
    target = local[goal]
    if not np.isfinite(dist[target]):
        raise NoFeasiblePathError("astar: the usable lattice does not connect entry and target")
    chain = [target]
    while chain[-1] != local[start]:
        chain.append(int(pred[chain[-1]]))
    return [int(flat[c]) for c in chain], float(dist[target])
