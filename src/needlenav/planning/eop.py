"""Evolutionary optimisation of NURBS weights (EOP; thesis §3.3.3, appendix 6.2).

Each raw path sol_j (vertices P_0 = EP ... P_n = TP) becomes a population of clamped
NURBS of degree p = 3 (C^2) with the vertices as control points, differing only in their
weights. A raw path of 2 or 3 vertices has fewer than p + 1 = 4 control points; we insert
points on its edges rather than lower the degree: 2 vertices -> the points at 1/3 and 2/3
of the edge (the curve stays the straight segment), 3 vertices -> the midpoints of both
edges (5 control points; the curve still turns only near the middle vertex).

Objective (thesis eq. of F_obj, after Jalel et al. 2015):

    F_obj = alpha * l + beta * #P_o + gamma * #P_c + delta * SD(kappa)

- l: arc length, integral |C'(u)| du (trapezoidal rule on the samples);
- P_o: samples "in an obstacle": surface clearance below the safety margin d_safe(q) of
  :class:`~needlenav.planning.validity.FreeSpace` (0 gives the contract test), or outside
  the workspace;
- P_c: samples whose *true* curvature |C'xC''|/|C'|^3 exceeds k_lim = curvature_margin
  * k_max (the thesis writes "second derivative"; that is not curvature);
- SD: population standard deviation (1/N) of the curvature over the samples.

Samples: the u values that put points ``sample_spacing_mm`` (0.25 mm) apart along the
unit-weight curve (arc-length sampling, not the appendix's delta = 0.001 alone, which on
a 100 mm path is 0.1 mm but on a 2-point path 10 mm). The basis functions at these u are
computed once per raw path; the whole population is evaluated by array products (with
``use_numba``, by one compiled pass per batch, :mod:`.kernels`, the same arithmetic). With the
compiled kernel each individual is evaluated on its own, so an individual's F_obj and its
controlled mutation depend on its weights alone: weights seen before in a run (most children
copy a parent) are looked up rather than evaluated or mutated again, with the same result.

Generation (Fig. 3.3): linear rank-based roulette wheel (Razali & Geraghty 2011):
rank = 2 - SP + 2 (SP - 1)(pos - 1)/(N_t - 1), pos = 1 for the worst, N_t for the best,
p = rank / sum(rank); single-point crossover of weight vectors with probability
p_cross; controlled mutation (below) of each offspring with probability p_mut. The
thesis says only that "the population is updated": we keep the best N_t of parents and
offspring together (elitist (mu + lambda) replacement), so the best feasible individual
is never lost. After N_iter generations (or earlier, once the best individual is feasible
and F_obj has not improved by 1e-4 for ``patience`` = 8 generations, or infeasible and
stale for 16: most raw paths in a KSV are nearly straight and converge in a few
generations; with ``first_feasible``, as soon as any individual is feasible — a first
path for an anytime caller, not the optimum) the feasible individuals (no P_o, no P_c) are
returned best first; none -> no solution for this raw path.

Controlled mutation (Algorithm 1, appendix 6.2). Changing w_k moves the curve only where
N_{k,p}(u) > 0 (local support, spans k..k+p). Hence weights whose indices differ by p + 1
or more act on disjoint parts of the curve, and the control points of one residue class
k = c (mod p+1) can be tried *at the same time* without interfering: we evaluate, for
each class, one batch of candidate weights (a "ladder") and decide for every control
point of the class from the samples in its own support — an exact, vectorised form of
the algorithm's per-control-point loop:

1. obstacle repair (lines 2-19): for every control point whose support holds P_o
   samples, *increase* w_k (the curve is pulled towards P_k, a free vertex of the raw
   path) along the ladder w_k * g^j; take the smallest step that clears the support,
   else the one that most reduces #P_o^k; a step that increases #P_c^k or #P_o^k is
   never taken (line 11). The divide-and-conquer refinement (lines 12-15) is one batch
   of bisection points between the chosen step and the previous one.
   (Fig. 3.4's caption says "decreased"; the algorithm and the NURBS property —
   a larger weight pulls the curve to its control point — say increased.)
2. curvature repair (the text of §3.3.3: "if {P_c} != 0, the weights are decreased"):
   the same with w_k / g^j for supports holding P_c samples, never increasing #P_o^k.
3. relaxation (lines 21-37): if the individual is feasible, every interior weight is
   decreased along the ladder (shorter, flatter curve) as far as the support stays
   feasible and the local objective (alpha*l + delta*SD with the other samples fixed)
   improves; the flatness limit k_thr is that improvement test.
4. if the mutated individual's F_obj is higher than the original's, the original is
   restored (§3.3.3, "Mutation").
The end weights (EP, TP) stay 1: a clamped curve passes through its end points whatever
their weights, and one global scale of the weights is redundant.

Heading constraint (planning from a pose, ``heading=h``). A clamped NURBS leaves P_0
along P_1 - P_0 whatever the weights (C'(0) = p w_1 / (w_0 u_{p+1}) (P_1 - P_0)), so the
control polygon is the raw path with its first control point moved onto the heading
line, P_1 = P_0 + alpha h (alpha > 0), followed by the raw path's other vertices
(:func:`heading_polygon`). alpha is optimised over the ladder alpha = f |V_1 - V_0|,
f in ``HEADING_ALPHA_FRACTIONS``, by the F_obj of the starting individual (one
evaluation per alpha; the one with the lowest F_obj is evolved). Points inserted on the
first edge stay on the heading line, so every individual leaves exactly along h.
``deadline`` (a ``time.perf_counter()`` value) stops the generations early. With neither
option the EOP is unchanged.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..geometry.nurbs import NurbsCurve, basis_functions, curvature, knot_vector, rational_derivatives
from . import kernels
from .problem import PlanningProblem
from .validity import FreeSpace


@dataclass(frozen=True)
class EOPParams:
    """EOP settings. Table 3.1 gives N_iter = 50, SP = 1.8, beta = gamma = 100; the rest are ours.

    population (N_t = 16): enough diversity for n <= ~12 weights, small enough that a
    generation is one array product; p_cross = 0.8 (Jalel et al. 2015 use a high
    crossover rate); p_mut = 0.1 (Table 3.1's legible value, per offspring);
    alpha = 1 per mm of length; delta = 1000 mm (an SD of curvature of 1e-3 mm^-1, i.e.
    a visibly uneven path, weighs like 1 mm of length). beta = gamma = 100 per sample
    make any infeasible individual rank below every feasible one.
    """

    degree: int = 3
    population: int = 16
    iterations: int = 50
    p_cross: float = 0.8
    p_mut: float = 0.1
    selective_pressure: float = 1.8
    alpha: float = 1.0
    beta: float = 100.0
    gamma: float = 100.0
    delta: float = 1000.0
    sample_spacing_mm: float = 0.25
    curvature_margin: float = 0.98
    weight_min: float = 0.02
    weight_max: float = 50.0
    init_spread: float = 3.0  # interior weights start log-uniform in [1/spread, spread]
    ladder_ratio: float = 1.6  # g: step of the mutation ladder
    ladder_steps: int = 7
    keep: int = 3  # feasible individuals returned per raw path
    patience: int = 8  # generations without improvement (best feasible) before stopping; 0 = never
    first_feasible: bool = False  # stop as soon as one individual is feasible (a first path, not the best)
    tolerance: float = 1e-4  # an improvement of F_obj smaller than this is none
    control_spacing_mm: float | None = None  # subdivide raw-path edges longer than this (None: never)
    use_numba: bool = True  # the compiled evaluation kernel; False: the NumPy reference (same arithmetic)


def control_polygon(vertices: np.ndarray, degree: int = 3, max_spacing_mm: float | None = None) -> np.ndarray:
    """The raw path's vertices, with points inserted on its edges when fewer than p + 1.

    With ``max_spacing_mm``, every edge longer than that is also divided evenly into
    pieces no longer than it: more control points let the curve follow the raw path's
    straight edges closely (less corner cutting into obstacles) at no cost per sample,
    since only p + 1 basis functions are non-zero at any u.
    """
    v = np.asarray(vertices, dtype=float)
    if max_spacing_mm:
        pieces = [v[:1]]
        for a, b in zip(v[:-1], v[1:]):
            k = max(1, int(np.ceil(np.linalg.norm(b - a) / max_spacing_mm)))
            t = np.arange(1, k + 1)[:, None] / k
            pieces.append(a + t * (b - a))
        v = np.concatenate(pieces)
    if len(v) >= degree + 1:
        return v
    if len(v) == 2:
        t = np.linspace(0.0, 1.0, degree + 1)[:, None]
        return v[0] + t * (v[1] - v[0])
    # subdivide every edge at its midpoint until there are enough points
    while len(v) < degree + 1:
        mids = (v[1:] + v[:-1]) / 2.0
        out = np.empty((len(v) + len(mids), 3))
        out[0::2] = v
        out[1::2] = mids
        v = out
    return v


class Evaluator:
    """F_obj and the feasibility sets of many weight vectors for one control polygon."""

    def __init__(self, problem: PlanningProblem, control_points: np.ndarray, params: EOPParams, free: FreeSpace):
        self.problem = problem
        self.params = params
        self.free = free
        self.P = np.asarray(control_points, dtype=float)
        self.n = len(self.P)
        self.knots = knot_vector(self.P, params.degree)
        unit = NurbsCurve(params.degree, self.P, np.ones(self.n), self.knots)
        self.u = unit.arc_length_parameters(params.sample_spacing_mm)
        self.du = np.diff(self.u)
        self.basis = basis_functions(self.knots, params.degree, self.u, nderiv=2)
        self.support = (self.basis[0] > 0).T  # (n, S): samples each weight moves
        # the support of N_k is one knot interval [u_k, u_{k+p+1}), so a contiguous sample range
        # (N_k > 0 inside it): the samples [lo[k], hi[k]) (the compiled counts rely on it)
        self.lo = np.argmax(self.support, axis=1).astype(np.int64)
        self.hi = (self.lo + self.support.sum(1)).astype(np.int64)
        if any(not self.support[k, self.lo[k]:self.hi[k]].all() for k in range(self.n)):
            raise RuntimeError("the samples of a basis function's support are not contiguous")
        self.classes = _classes(self.n, params.degree)
        self.k_lim = params.curvature_margin * problem.needle.kmax_per_mm
        # d_safe per sample, from the unit-weight curve (the margin is a profile along the
        # insertion, so its value at sample s barely moves when the weights do)
        self.required = free.required(rational_derivatives(self.basis, unit.weights, self.P)[0, 0])  # C(u)
        self.use_kernel = params.use_numba
        if self.use_kernel:
            self.first, self.compact = kernels.compact_basis(self.basis, params.degree)
            self.P_c = np.ascontiguousarray(self.P)
            self.required = np.ascontiguousarray(self.required, dtype=np.float64)
            self.lookup = free.lookup
        else:
            self.support_i = self.support.T.astype(np.int32)  # (S, n)
        steps = np.arange(1, params.ladder_steps + 1)
        g = params.ladder_ratio
        self.factors_up = g ** (+1.0 * steps)  # obstacle repair ladder, w_k * g^j
        self.factors_down = g ** (-1.0 * steps)  # curvature repair ladder, w_k / g^j
        self.factors_relax = g ** (-steps / 2.0)  # relaxation ladder, w_k / g^(j/2)

    def samples(self, W: np.ndarray):
        """(points (T,S,3), kappa (T,S), speed (T,S), obstacle flags (T,S)) of weights (T,n)."""
        if self.use_kernel:
            pts, kappa, speed, free = kernels.evaluate(self.free.lookup, W, self.P_c, self.first, self.compact,
                                                       self.required)
            return pts, kappa, speed, ~free
        d = rational_derivatives(self.basis, W, self.P)
        pts, d1, d2 = d[0], d[1], d[2]
        kappa = curvature(d1, d2)
        speed = np.linalg.norm(d1, axis=-1)
        return pts, kappa, speed, ~self.free.points_free_reference(pts, self.required)

    def _evaluate(self, W: np.ndarray) -> dict:
        """:meth:`evaluate` plus, per weight k, the obstacle and curvature flags within its support
        ("cnt_obst", "cnt_curv" (T,n)) and their totals ("n_obst", "n_curv" (T,))."""
        W = np.atleast_2d(W)
        p = self.params
        if self.use_kernel:
            (kappa, seg, obst, curv, length, sd, F, cnt_obst, cnt_curv, n_obst,
             n_curv) = kernels.evaluate_objective(self.lookup, W, self.P_c, self.first, self.compact, self.required,
                                                  self.du, self.lo, self.hi, self.k_lim, p.alpha, p.beta, p.gamma,
                                                  p.delta)
            return {"W": W, "kappa": kappa, "seg": seg, "obst": obst, "curv": curv, "length": length, "sd": sd,
                    "F": F, "cnt_obst": cnt_obst, "cnt_curv": cnt_curv, "n_obst": n_obst, "n_curv": n_curv}
        # the NumPy reference (the kernel does the same operations in the same order)
        _, kappa, speed, obst = self.samples(W)
        curv = kappa > self.k_lim
        seg = 0.5 * (speed[..., 1:] + speed[..., :-1]) * self.du
        length = seg.sum(-1)
        length = np.where(np.isfinite(length), length, 1e9)
        sd = np.std(kappa, axis=-1)
        sd = np.where(np.isfinite(sd), sd, 1e6)
        n_obst, n_curv = obst.sum(-1), curv.sum(-1)
        F = p.alpha * length + p.beta * n_obst + p.gamma * n_curv + p.delta * sd
        return {"W": W, "kappa": kappa, "seg": seg, "obst": obst, "curv": curv, "length": length, "sd": sd,
                "F": F, "cnt_obst": obst.astype(np.int32) @ self.support_i,
                "cnt_curv": curv.astype(np.int32) @ self.support_i, "n_obst": n_obst, "n_curv": n_curv}

    def evaluate(self, W: np.ndarray) -> dict:
        """Per-sample state and objective for weights ndarray(T, n)."""
        st = self._evaluate(W)
        return {key: st[key] for key in _STATE_KEYS}

    def curve(self, w: np.ndarray) -> NurbsCurve:
        return NurbsCurve(self.params.degree, self.P.copy(), np.asarray(w, dtype=float).copy(), self.knots.copy())


_STATE_KEYS = ("W", "kappa", "seg", "obst", "curv", "length", "sd", "F")


def _rank_probabilities(F: np.ndarray, sp: float) -> np.ndarray:
    """Linear rank-based roulette wheel: best (lowest F) gets pos = N_t."""
    T = len(F)
    order = np.argsort(-F, kind="stable")  # worst first
    pos = np.empty(T)
    pos[order] = np.arange(1, T + 1)
    rank = 2.0 - sp + 2.0 * (sp - 1.0) * (pos - 1.0) / max(T - 1, 1)
    return rank / rank.sum()


def _classes(n: int, degree: int) -> list[np.ndarray]:
    """Interior weight indices grouped so that supports within a group are disjoint."""
    interior = np.arange(1, n - 1)
    return [interior[interior % (degree + 1) == c] for c in range(degree + 1) if np.any(interior % (degree + 1) == c)]


def _support_counts(flags: np.ndarray, support: np.ndarray, ks: np.ndarray) -> np.ndarray:
    """flags (T,S) bool -> (T, len(ks)) counts within each k's support."""
    return flags.astype(np.int32) @ support[ks].T.astype(np.int32)


def _with_counts(ev: Evaluator, state: dict) -> dict:
    """A state from :meth:`Evaluator.evaluate` with the per-support counts of :meth:`Evaluator._evaluate`."""
    if "cnt_obst" in state:
        return state
    all_k = np.arange(ev.n)
    return {**state, "cnt_obst": _support_counts(state["obst"], ev.support, all_k),
            "cnt_curv": _support_counts(state["curv"], ev.support, all_k),
            "n_obst": state["obst"].sum(-1), "n_curv": state["curv"].sum(-1)}


def _ladder(ev: Evaluator, w: np.ndarray, ks: np.ndarray, factors: np.ndarray) -> np.ndarray:
    """Rows w with w[ks] * factors[j], clipped to the weight bounds (ndarray(J, n))."""
    p = ev.params
    if ev.use_kernel:
        return kernels.ladder(w, ks, factors, p.weight_min, p.weight_max)
    W = np.repeat(w[None], len(factors), axis=0)
    W[:, ks] = np.clip(w[ks][None] * factors[:, None], p.weight_min, p.weight_max)
    return W


def _row_state(ev: Evaluator, st: dict, W: np.ndarray, w: np.ndarray) -> dict | None:
    """The state of w if it is a row of the batch W evaluated as st, else None. Exact with the kernel only
    (every row is computed alone); the NumPy path's batched products may round differently."""
    if not ev.use_kernel:
        return None
    rows = np.flatnonzero((W == w).all(1))
    if not len(rows):
        return None
    j = rows[0]
    return {key: value[j:j + 1] for key, value in st.items()}


def controlled_mutation(ev: Evaluator, w: np.ndarray, state: dict | None = None) -> np.ndarray:
    """Algorithm 1 (appendix 6.2), vectorised over non-interfering control points; returns new weights."""
    p = ev.params
    w0 = np.asarray(w, dtype=float).copy()
    base = _with_counts(ev, state) if state is not None else ev._evaluate(w0[None])
    F0 = float(base["F"][0])
    w = w0.copy()
    g = p.ladder_ratio
    cur = base
    # cur is always the state of w; `fresh`: computed here (a caller's state is re-evaluated where the
    # algorithm evaluates w, as before)
    fresh = state is None

    def repair(flag_key: str, other_key: str, direction: float):
        nonlocal w, cur, fresh
        own_key, oth_key = "cnt_" + flag_key, "cnt_" + other_key
        factors = ev.factors_up if direction > 0 else ev.factors_down
        for ks in ev.classes:
            own = cur[own_key][0, ks]
            bad = own > 0
            if not bad.any():
                continue
            other = cur[oth_key][0, ks]
            ks_bad = ks[bad]
            own_b, other_b = own[bad], other[bad]
            before = w[ks_bad].copy()
            W = _ladder(ev, w, ks_bad, factors)
            st = ev._evaluate(W)
            c_own = st[own_key][:, ks_bad]  # (J, K)
            allowed = (st[oth_key][:, ks_bad] <= other_b) & (c_own <= own_b)
            choice = kernels.repair_choice(allowed, c_own, own_b)
            for col, k in enumerate(ks_bad):
                if choice[col] >= 0:
                    w[k] = W[choice[col], k]
            if fresh and np.array_equal(w[ks_bad], before):
                # no step taken: the bisection below would evaluate w itself three times and keep it
                continue
            # divide and conquer: bisect between the previous ladder step and the chosen one
            prev = np.where(w[ks_bad] != before, w[ks_bad] / g ** direction, w[ks_bad])
            fr = np.array([0.25, 0.5, 0.75])
            Wb = np.repeat(w[None], len(fr), axis=0)
            Wb[:, ks_bad] = prev[None] * (w[ks_bad] / prev)[None] ** fr[:, None]
            stb = ev._evaluate(Wb)
            cur_try = _row_state(ev, st, W, w) or ev._evaluate(w[None])
            target_own = cur_try[own_key][0, ks_bad]
            target_other = cur_try[oth_key][0, ks_bad]
            good = (stb[own_key][:, ks_bad] <= target_own) & (stb[oth_key][:, ks_bad] <= target_other)
            w_try = w.copy()
            for col, k in enumerate(ks_bad):
                ok = np.flatnonzero(good[:, col])
                if len(ok):
                    w[k] = Wb[ok[0], k]  # the smallest change that does as well
            if np.array_equal(w, w_try):
                cur = cur_try  # the same weights, evaluated alone
            else:
                cur = _row_state(ev, stb, Wb, w) or ev._evaluate(w[None])
            fresh = True

    if cur["n_obst"][0]:
        repair("obst", "curv", +1.0)
    if cur["n_curv"][0]:
        repair("curv", "obst", -1.0)
    if not cur["n_obst"][0] and not cur["n_curv"][0]:
        w_try = w.copy()
        last = _relax(ev, w, cur)
        if not (fresh and np.array_equal(w, w_try)):
            cur = (_row_state(ev, *last, w) if last is not None else None) or ev._evaluate(w[None])
    if float(cur["F"][0]) > F0:
        return w0
    return w


def _relax(ev: Evaluator, w: np.ndarray, cur: dict):
    """Lines 21-37: decrease interior weights while feasible and the local objective improves (in place).

    Returns (state, ladder) of the last class's ladder (to reuse a row), or None. With the kernel the
    local objective is :func:`kernels.relax_choice` (the same operations as :func:`_relax_reference`)."""
    if not ev.use_kernel:
        _relax_reference(ev, w, cur)
        return None
    p = ev.params
    k0, seg0, sd0 = cur["kappa"][0], cur["seg"][0], float(cur["sd"][0])
    last = None
    for ks in ev.classes:
        W = kernels.ladder(w, ks, ev.factors_relax, p.weight_min, p.weight_max)
        st = ev._evaluate(W)
        choice = kernels.relax_choice(st["seg"], st["kappa"], st["cnt_obst"], st["cnt_curv"], k0, seg0, sd0, ks,
                                      ev.lo, ev.hi, p.alpha, p.delta)
        for col, k in enumerate(ks):
            if choice[col] >= 0:
                w[k] = W[choice[col], k]
        last = (st, W)
    return last


def _relax_reference(ev: Evaluator, w: np.ndarray, cur: dict) -> None:
    """:func:`_relax` in NumPy (the reference; the local objective with the other samples held)."""
    p = ev.params
    factors = ev.factors_relax
    for ks in ev.classes:
        W = np.repeat(w[None], len(factors), axis=0)
        W[:, ks] = np.clip(w[ks][None] * factors[:, None], p.weight_min, p.weight_max)
        st = ev.evaluate(W)
        infeasible = _support_counts(st["obst"] | st["curv"], ev.support, ks) > 0  # (J, K)
        S = len(ev.u)
        k0 = cur["kappa"][0]
        s1, s2 = k0.sum(), (k0**2).sum()
        for col, k in enumerate(ks):
            sup = ev.support[k]
            # local objective: length change inside the support plus the SD with the
            # other samples held at their current curvature
            sup_int = sup[1:] | sup[:-1]
            dl = (st["seg"][:, sup_int] - cur["seg"][0, sup_int]).sum(1)
            kk = st["kappa"][:, sup]
            t1 = s1 - k0[sup].sum() + kk.sum(1)
            t2 = s2 - (k0[sup] ** 2).sum() + (kk**2).sum(1)
            sd = np.sqrt(np.maximum(t2 / S - (t1 / S) ** 2, 0.0))
            local = p.alpha * dl + p.delta * (sd - cur["sd"][0])
            local = np.where(infeasible[:, col], np.inf, local)
            j = int(np.argmin(local))
            if local[j] < 0:
                w[k] = W[j, k]


def _crossover(W: np.ndarray, rng: np.random.Generator, p_cross: float) -> np.ndarray:
    """Single-point crossover of consecutive parent pairs (interior weights only)."""
    out = W.copy()
    n = W.shape[1]
    for i in range(0, len(W) - 1, 2):
        if rng.random() < p_cross and n > 3:
            cut = int(rng.integers(1, n - 1))
            out[i, cut:], out[i + 1, cut:] = W[i + 1, cut:].copy(), W[i, cut:].copy()
    return out


def _objectives(ev: Evaluator, W: np.ndarray, memo: dict | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(W, F_obj (T,), infeasible (T,) bool) of weights W (T,n); ``memo`` (weights bytes -> (F, infeasible))
    skips the rows evaluated before (None: evaluate all)."""
    W = np.atleast_2d(W)
    if memo is None:
        st = ev._evaluate(W)
        return W, st["F"], (st["n_obst"] > 0) | (st["n_curv"] > 0)
    keys = [row.tobytes() for row in W]
    todo = [i for i, key in enumerate(keys) if key not in memo]
    if todo:
        st = ev._evaluate(W[todo])
        bad = (st["n_obst"] > 0) | (st["n_curv"] > 0)
        for j, i in enumerate(todo):
            memo[keys[i]] = (st["F"][j], bad[j])
    F = np.array([memo[key][0] for key in keys])
    bad = np.array([memo[key][1] for key in keys], dtype=bool)
    return W, F, bad


@dataclass(frozen=True, eq=False)
class EOPResult:
    """Feasible individuals of one raw path, best first (``curves``), and their F_obj."""

    curves: tuple
    objective: tuple
    generations: int


#: alpha = f |V_1 - V_0| tried for P_1 = P_0 + alpha h under a heading constraint
HEADING_ALPHA_FRACTIONS = (0.25, 0.5, 1.0)


def heading_polygon(vertices: np.ndarray, heading: np.ndarray, fraction: float) -> np.ndarray:
    """The raw path (V_0 first) with P_1 = V_0 + f |V_1 - V_0| h inserted (V_1 dropped when it is P_1)."""
    v = np.asarray(vertices, dtype=float)
    h = np.asarray(heading, dtype=float)
    h = h / np.linalg.norm(h)
    p1 = v[0] + fraction * float(np.linalg.norm(v[1] - v[0])) * h
    rest = v[1:]
    if len(rest) > 1 and np.linalg.norm(rest[0] - p1) < 1e-9:
        rest = rest[1:]
    return np.concatenate([v[:1], p1[None], rest])


def optimise_raw_path_all(problem: PlanningProblem, vertices: np.ndarray, rng, params: EOPParams = EOPParams(),
                          free: FreeSpace | None = None, initial_weights: np.ndarray | None = None,
                          heading: np.ndarray | None = None, deadline: float | None = None) -> EOPResult:
    """Run the EOP on one raw path; every distinct feasible individual of the last population, best first.

    ``initial_weights`` (ndarray(K), only with no points inserted): the first individual,
    the others spread about it (default: unit weights). ``heading`` (ndarray(3)): every
    curve leaves V_0 along it (see the module docstring); ``deadline``: a
    ``time.perf_counter()`` value after which no further generation starts.
    """
    rng = np.random.default_rng(rng)
    free = free or FreeSpace(problem)
    if heading is None:
        P = control_polygon(vertices, params.degree, params.control_spacing_mm)
        ev = Evaluator(problem, P, params, free)
    else:
        best_ev, best_f = None, np.inf
        for fraction in HEADING_ALPHA_FRACTIONS:
            P = control_polygon(heading_polygon(vertices, heading, fraction), params.degree,
                                params.control_spacing_mm)
            cand = Evaluator(problem, P, params, free)
            f = float(cand.evaluate(np.ones((1, cand.n)))["F"][0])
            if f < best_f:
                best_ev, best_f = cand, f
        ev = best_ev
        initial_weights = None
    n, T = ev.n, params.population
    base = np.ones(n)
    if initial_weights is not None and len(initial_weights) == n:
        base = np.asarray(initial_weights, dtype=float)
    W = np.repeat(base[None], T, axis=0)
    spread = np.log(params.init_spread)
    W[1:, 1:-1] = base[1:-1] * np.exp(rng.uniform(-spread, spread, size=(T - 1, n - 2)))
    # the population is (weights, F_obj, infeasible). With the kernel, F_obj and the controlled mutation
    # are functions of the weights alone (module docstring): most children copy a parent, and about half
    # the mutated ones were mutated before, so both are looked up by the weights' bytes.
    memo = {} if ev.use_kernel else None
    mutated = {} if ev.use_kernel else None
    pop_W, pop_F, pop_bad = _objectives(ev, W, memo)
    best_F, stale, generations = np.inf, 0, 0
    for _ in range(params.iterations):
        if deadline is not None and time.perf_counter() >= deadline:
            break
        if params.first_feasible and not pop_bad.all():
            break  # a first path is wanted, not the best: stop at the first feasible individual
        generations += 1
        prob = _rank_probabilities(pop_F, params.selective_pressure)
        parents = pop_W[rng.choice(T, size=T, p=prob)]
        child = _crossover(parents, rng, params.p_cross)
        mutate = rng.random(T) < params.p_mut
        if mutate.any():
            for i in np.flatnonzero(mutate):
                if mutated is None:
                    child[i] = controlled_mutation(ev, child[i])
                    continue
                key = child[i].tobytes()
                if key not in mutated:
                    mutated[key] = controlled_mutation(ev, child[i])
                child[i] = mutated[key]
        kid_W, kid_F, kid_bad = _objectives(ev, child, memo)
        merged_F = np.concatenate([pop_F, kid_F])
        best = np.argsort(merged_F, kind="stable")[:T]
        pop_W, pop_F = np.concatenate([pop_W, kid_W])[best], merged_F[best]
        pop_bad = np.concatenate([pop_bad, kid_bad])[best]
        # stop early once the best individual is feasible and has not improved for
        # `patience` generations (N_iter is the maximum)
        top_feasible = not pop_bad[0]
        if pop_F[0] < best_F - params.tolerance:
            best_F, stale = pop_F[0], 0
        else:
            stale += 1
        if params.patience and stale >= (params.patience if top_feasible else 2 * params.patience):
            break  # an infeasible population that has not improved for 2 x patience rarely recovers
    feasible = ~pop_bad
    order = [i for i in np.argsort(pop_F, kind="stable") if feasible[i]]
    curves, objs, seen = [], [], []
    seen_bytes = set()
    for i in order:
        w = pop_W[i]
        if w.tobytes() in seen_bytes or any(np.allclose(w, s) for s in seen):
            continue  # (identical weights are close: the set only saves the comparisons)
        seen.append(w)
        seen_bytes.add(w.tobytes())
        curves.append(ev.curve(w))
        objs.append(float(pop_F[i]))
        if len(curves) >= params.keep:
            break
    return EOPResult(curves=tuple(curves), objective=tuple(objs), generations=generations)


def optimise_raw_path(problem: PlanningProblem, vertices: np.ndarray, rng, params: EOPParams = EOPParams(),
                      free: FreeSpace | None = None) -> NurbsCurve | None:
    """The best feasible NURBS for one raw path (vertices ndarray(K,3), EP first, TP last), or None.

    Feasible means: no sample in an obstacle (surface clearance below ``free``'s margin,
    default 0) or outside the workspace, and no sample with curvature above
    ``curvature_margin * k_max``. The caller still verifies the curve densely
    (:func:`needlenav.planning.verify.verify_path`).
    """
    result = optimise_raw_path_all(problem, vertices, rng, params, free)
    return result.curves[0] if result.curves else None
