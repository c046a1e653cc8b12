"""Raw paths that leave a pose along its heading: one arc, and two arcs (C and S curves), in closed form.

Everything is vectorised over candidates (arrays with a leading axis C). An arc starts at
a point p with unit tangent t, bends towards a unit normal n perpendicular to t with
curvature k >= 0, and has length L; at arc length s in [0, L]

    p(s) = p + (sin(ks)/k) t + ((1 - cos(ks))/k) n,      t(s) = cos(ks) t + sin(ks) n,

written with sinc so that k = 0 is the straight segment: sin(ks)/k = s sinc(ks/pi) and
(1 - cos ks)/k = (k s^2/2) sinc(ks/(2 pi))^2 (numpy's sinc(x) = sin(pi x)/(pi x)).

The arc tangent to t at p through q (:func:`arc_to`): d = q - p, x = d.t,
d_perp = d - x t; k = 2|d_perp|/|d|^2, n = d_perp/|d_perp|, half-turn psi = atan2(|d_perp|, x)
and L = |d| psi / sin psi (L = |d| on the tangent ray). It turns by 2 psi < pi when x > 0.

Two-arc family (:func:`two_arc_candidates`): a first arc from the tip along the heading h,
in the plane of h and n(phi) = cos(phi) a + sin(phi) b (a, b perpendicular to h,
a along the target's offset from the heading), with curvature k1 and length s1 from a
grid, then the single arc from its end (p1, t1) to the target. k1 = 0 is a straight lead
(line-arc). The grid thus holds C-curves (second arc bending the same way), S-curves
(the other way) and everything in between, in any plane.

Each arc becomes an exact rational cubic Bezier: the rational quadratic (p, P1 = p +
tan(theta/2)/k t, q; weights 1, cos(theta/2), 1; NURBS Book eq. 7.33) elevated to degree 3
(Q1 = (p + 2c P1)/(1 + 2c), weight (1 + 2c)/3, Q2 symmetric; eq. 5.36 on homogeneous
points), and the arcs of a path join into one clamped cubic NURBS with a knot of
multiplicity 3 at each join, at the join's share of the length (:func:`arcs_nurbs`). The
curve's first control edge is along the heading, so it leaves exactly along h; its
curvature is exactly k on each arc (tangent continuous at the joins, G1).
"""

from __future__ import annotations

import numpy as np

from ..geometry.nurbs import NurbsCurve


def _perpendicular_frame(h: np.ndarray, prefer: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(a, b): unit vectors with (h, a, b) right-handed; a along ``prefer``'s part across h when it has one."""
    a = None
    if prefer is not None:
        v = prefer - (prefer @ h) * h
        if np.linalg.norm(v) > 1e-9:
            a = v / np.linalg.norm(v)
    if a is None:
        a = np.cross(h, np.eye(3)[int(np.argmin(np.abs(h)))])
        a /= np.linalg.norm(a)
    return a, np.cross(h, a)


def arc_point(p, t, n, k, s):
    """(points, tangents) ndarray(..., 3) at arc length s along arcs (broadcast over every argument;
    p, t, n ndarray(..., 3), k and s ndarray(...))."""
    k = np.asarray(k, dtype=float)[..., None]
    s = np.asarray(s, dtype=float)[..., None]
    along = s * np.sinc(k * s / np.pi)
    across = 0.5 * k * s * s * np.sinc(k * s / (2 * np.pi)) ** 2
    return p + along * t + across * n, np.cos(k * s) * t + np.sin(k * s) * n


def arc_to(p, t, q):
    """(k, n, L, x): the arc tangent to unit t at p through q, for arrays p, t, q ndarray(..., 3).

    ``x`` = (q - p).t: the arc turns less than 180 degrees exactly when x > 0. Where q
    lies on the tangent line, n is any unit vector across t and k = 0.
    """
    d = np.asarray(q, dtype=float) - p
    x = np.einsum("...i,...i->...", d, t)
    perp = d - x[..., None] * t
    rho = np.linalg.norm(perp, axis=-1)
    dist = np.linalg.norm(d, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.where(dist > 0, 2.0 * rho / dist**2, 0.0)
        n = np.where(rho[..., None] > 1e-12, perp / rho[..., None], 0.0)
    if np.any(rho <= 1e-12):  # straight: any normal across t
        tt = np.broadcast_to(t, perp.shape)
        helper = np.where(np.abs(tt[..., :1]) < 0.9, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
        alt = np.cross(tt, helper)
        alt /= np.linalg.norm(alt, axis=-1, keepdims=True)
        n = np.where(rho[..., None] > 1e-12, n, alt)
    psi = np.arctan2(rho, x)
    with np.errstate(divide="ignore", invalid="ignore"):
        L = np.where(psi > 1e-12, dist * psi / np.sin(psi), dist)
    return k, n, L, x


def arc_bezier(p, t, n, k, L) -> tuple[np.ndarray, np.ndarray]:
    """(control points ndarray(4,3), weights ndarray(4)): the exact rational cubic of one arc (< 180 deg)."""
    theta = k * L
    if theta < 1e-9:
        q = p + L * t
        return np.stack([p, p + L / 3 * t, p + 2 * L / 3 * t, q]), np.ones(4)
    q, _ = arc_point(p, t, n, k, L)
    c = np.cos(theta / 2)
    apex = p + np.tan(theta / 2) / k * t
    q1 = (p + 2 * c * apex) / (1 + 2 * c)
    q2 = (q + 2 * c * apex) / (1 + 2 * c)
    w = (1 + 2 * c) / 3
    return np.stack([p, q1, q2, q]), np.array([1.0, w, w, 1.0])


def arcs_nurbs(arcs: list[tuple]) -> NurbsCurve:
    """One clamped cubic NURBS through consecutive arcs [(p, t, n, k, L), ...] (G1 joins)."""
    ctrl, weights, lengths = [], [], []
    for i, (p, t, n, k, L) in enumerate(arcs):
        P, w = arc_bezier(np.asarray(p, float), np.asarray(t, float), np.asarray(n, float), float(k), float(L))
        ctrl.append(P if i == 0 else P[1:])
        weights.append(w if i == 0 else w[1:])
        lengths.append(float(L))
    cum = np.cumsum(lengths)[:-1] / sum(lengths)
    knots = np.concatenate([np.zeros(4), np.repeat(cum, 3), np.ones(4)])
    return NurbsCurve(3, np.concatenate(ctrl), np.concatenate(weights), knots)


def sample_arc(p, t, n, k, L, count: int) -> tuple[np.ndarray, np.ndarray]:
    """(points ndarray(C, count, 3), tangents) at ``count`` even steps along arcs of lengths L (C,)."""
    f = np.linspace(0.0, 1.0, count)
    s = np.asarray(L, float)[:, None] * f[None, :]
    return arc_point(np.asarray(p)[:, None, :], np.asarray(t)[:, None, :], np.asarray(n)[:, None, :],
                     np.asarray(k, float)[:, None], s)


def two_arc_candidates(tip, heading, target, k_lim: float, azimuths: int, curvatures, lengths) -> dict:
    """The two-arc family from the pose (see the module docstring) as arrays of C candidates.

    ``curvatures``: first-arc curvatures as fractions of ``k_lim`` (0 = straight lead);
    ``lengths``: first-arc lengths as fractions of |target - tip|. Kept: second arc turning
    < 180 degrees with curvature <= k_lim and the first arc turning <= 90 degrees.
    Returns {"p1", "t1", "n1", "k1", "s1", "n2", "k2", "L2", "length"} (arrays over C).
    """
    tip, h, target = (np.asarray(v, dtype=float) for v in (tip, heading, target))
    D = float(np.linalg.norm(target - tip))
    a, b = _perpendicular_frame(h, target - tip)
    phi = np.arange(azimuths) * 2 * np.pi / azimuths
    fk = np.asarray(curvatures, dtype=float)
    fs = np.asarray(lengths, dtype=float)
    P, K, S = np.meshgrid(phi, fk, fs, indexing="ij")
    P, K, S = P.ravel(), K.ravel(), S.ravel()
    keep = (K > 0) | (P == 0)  # a straight lead has one plane only
    P, K, S = P[keep], K[keep] * k_lim, S[keep] * D
    keep = K * S <= np.pi / 2  # first arc turns at most 90 degrees
    P, K, S = P[keep], K[keep], S[keep]
    n1 = np.cos(P)[:, None] * a + np.sin(P)[:, None] * b
    p1, t1 = arc_point(tip, h, n1, K, S)
    k2, n2, L2, x2 = arc_to(p1, t1, target)
    ok = (x2 > 1e-6) & (k2 <= k_lim)
    out = {"p1": p1, "t1": t1, "n1": n1, "k1": K, "s1": S, "n2": n2, "k2": k2, "L2": L2}
    out = {key: v[ok] for key, v in out.items()}
    out["length"] = out["s1"] + out["L2"]
    return out


def sample_two_arcs(tip, heading, cand: dict, step_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """(points ndarray(C, M, 3), tangents) of every candidate, at most about ``step_mm`` apart."""
    C = len(cand["k1"])
    tip = np.asarray(tip, float)
    h = np.asarray(heading, float)
    m1 = max(2, int(np.ceil(float(np.max(cand["s1"], initial=0.0)) / step_mm)) + 1)
    m2 = max(2, int(np.ceil(float(np.max(cand["L2"], initial=0.0)) / step_mm)) + 1)
    p0 = np.broadcast_to(tip, (C, 3))
    t0 = np.broadcast_to(h, (C, 3))
    a_pts, a_tan = sample_arc(p0, t0, cand["n1"], cand["k1"], cand["s1"], m1)
    b_pts, b_tan = sample_arc(cand["p1"], cand["t1"], cand["n2"], cand["k2"], cand["L2"], m2)
    return np.concatenate([a_pts, b_pts[:, 1:]], axis=1), np.concatenate([a_tan, b_tan[:, 1:]], axis=1)


def sample_arcs(arcs: list[tuple], spacing_mm: float) -> np.ndarray:
    """ndarray(N,3): points along consecutive arcs [(p, t, n, k, L), ...], each divided into
    ceil(L / spacing) equal steps, every join a point (so the discrete curvature of any three
    consecutive points is that of one arc, or of a triangle across a join)."""
    parts = []
    for i, (p, t, n, k, L) in enumerate(arcs):
        count = max(1, int(np.ceil(float(L) / spacing_mm)))
        s = np.linspace(0.0, float(L), count + 1)
        pts, _ = arc_point(np.asarray(p, float), np.asarray(t, float), np.asarray(n, float), np.full(len(s), k), s)
        parts.append(pts if i == 0 else pts[1:])
    return np.concatenate(parts)
