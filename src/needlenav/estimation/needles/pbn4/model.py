"""Kinematic model of the four-segment PBN, thesis eqs. (4.21)-(4.32), and its Jacobians.

Frames and state
----------------
Insertion frame (CONTRACTS §4): origin at the insertion point, +x the insertion axis.
The needle is two orthogonal two-segment systems (4.21): S_V (segments 1 and 3) steers in
the vertical xz plane, S_H (segments 2 and 4) in the horizontal xy plane. The reference
("rear") frame X_r is the centre-line pose at arc length ``l_r = min_i l_i`` (4.35):

    T_r = P(x, y, z) R_z(psi) R_y(theta)                                         (4.26)

so its x axis (direction of travel) is ``(cos th cos ps, cos th sin ps, -sin th)`` — the
velocity column of (4.24). The 15-state vector of the filter (4.33) is::

    0..4  x, y, z [mm], theta, psi [rad]
    5..8  phi_1..phi_4 [rad]        torsion of each segment tip (4.32)
    9,10  delta_V = l1 - l3, delta_H = l2 - l4 [mm]   base offsets (4.25)
    11..14 delta_t1..delta_t4 [mm]  arc length from X_r to the tip of segment i (4.27)

Kinematics (4.24), per mm of cruise (v1 dt = d l_r):

    d(x, y, z)/dl_r = (cos th cos ps, cos th sin ps, -sin th)
    d theta/dl_r = k (delta_V - eps theta) = kappa_V,   d psi/dl_r = k (delta_H - eps psi) = kappa_H
    eps = 8 r_n sqrt(2) / (3 pi)                                                 (4.24)

Choices where the thesis is ambiguous, with the geometry that decides them
--------------------------------------------------------------------------
1. *Zero input column of S_V in (4.21).* With that column zero delta_V could never change,
   although (4.25) defines its rate d(l1 - l3)/dt; the column is [0, 0, 0, 1] as in S_H.

2. *Sign of k in (4.24) and k_1 in (4.37).* They are the same positive constant. What
   fixes the signs is the ``-eps theta`` feedback of Ko et al. (the sPBN's 4.2): a bent
   needle's inner segment is shorter than its outer one, so the tip offset *decreases* as
   the needle turns only if the leading segment sits on the *outside* of the bend — the
   needle steers away from its leading segment. With delta_H > 0 (segment 2 ahead)
   turning toward +y (psi grows) and delta_V > 0 (segment 1 ahead) turning toward -z
   (theta grows, z' = -sin theta), the segments lie at: 1 on +z, 3 on -z, 2 on -y,
   4 on +y of the tip frame (the Secoli 2013 layout twisted by pi/4, §4.2.2). The
   default sensor offsets (in each segment's lumen) follow that layout.

3. *Tip offsets (4.27).* Segment i's fibre at lateral position c_i (|c_i| = eps/2, the
   quadrant's centroid 4 sqrt(2) r_n / (3 pi)) is longer by ``c_i . (bend)``; its tip's
   arc position along the centre line is therefore ``s_i = l_i - (eps/2) s_i theta`` for
   the vertical pair and ``l_i - (eps/2) s_i psi`` for the horizontal one, with
   sign s = +1 for segments 1 and 2 and -1 for 3 and 4. Hence

       delta_t,i = l_i - l_r - (eps/2) sign_i angle_i,   angle_i = theta (i = 1, 3), psi (2, 4)

   whose pairwise differences are exactly the sPBN relation delta_t = delta - eps psi
   (s_1 - s_3 = delta_V - eps theta, s_2 - s_4 = delta_H - eps psi). The thesis's
   ``l_i - l_r - eps theta`` relative to the rear segment gives s_1 - s_3 = l1 - l3 when
   neither is the rear (the correction cancels), contradicting (4.22); we do not use it.
   ``delta_t,i`` may be slightly negative (a tip a fraction of a millimetre behind X_r):
   the arc below is then followed backwards, which is the same circle.

4. *Merging the two planar arcs (4.28)-(4.30).* The tip of segment i is the end of the
   constant-curvature arc of length ``s = delta_t,i`` leaving X_r with body curvature
   kappa_H in the horizontal plane and kappa_V in the vertical one: angular rate
   ``(0, kappa_V, kappa_H)`` per mm. With xi_H = kappa_H s = delta_t / R_H and
   xi_V = kappa_V s = delta_t / R_V (4.28), w = xi_H^2 + xi_V^2::

       p_i = s [ S(w), xi_H C(w), -xi_V C(w) ],   S(w) = sin(sqrt w)/sqrt w,
                                                  C(w) = (1 - cos(sqrt w))/w
       R_i = exp([ (0, xi_V, xi_H) ]x)            (Rodrigues)

   With xi_V = 0 this is exactly (4.23)'s S_H: R_z(xi_H), x = R_H sin xi_H,
   y = R_H (1 - cos xi_H); with xi_H = 0 it is S_V: R_y(xi_V), z = -R_V (1 - cos xi_V).
   The thesis's ``x = max(R_H sin xi_H, R_V sin xi_V)`` (4.30) is the chord of the flatter
   of the two projections — not differentiable, and wrong for delta_t < 0; the chord of the
   merged arc, ``s sin(xi)/xi``, agrees with it to O(xi^2) and is smooth. Likewise
   ``R_z(xi_H) R_y(xi_V)`` (4.29) equals the arc's rotation to first order. Everything is
   written with S, C and the Jacobian series in w, so the straight needle (w = 0) is not
   a special case.

5. *Torsion (4.32).* ``T'_i = R_x(phi_i) T_i`` — a rotation of the world about the
   insertion axis (CONTRACTS §4), so it moves a tip by ``rho phi`` where rho is its distance
   from that axis. The sensor of segment i sits at offset d_i in the tip frame:
   ``q_i = R_x(phi_i) (p_r + R_r (p_i + R_i d_i))`` (4.39).

Jacobians are analytic (checked against finite differences in tests/test_pbn4_model.py).
For a rotation vector omega, d(exp([omega]) a)/d omega = -exp([omega]) [a]x J_r(omega), with
the right Jacobian J_r = I - C [omega]x + D [omega]x^2, D(w) = (1 - S(w)) / w.

Functions here are numba-compiled (they run inside the filter loop); each is also usable
from plain Python, and ``.py_func`` gives the uncompiled NumPy version.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ....geometry.rotations import mm3, mv3, rot_x, rot_y, rot_z, skew

N_SEG = 4
N_STATE = 15
N_MEAS = 12
IX, IY, IZ, ITH, IPS = 0, 1, 2, 3, 4
IPHI = 5          # 5..8
IDV, IDH = 9, 10
IDT = 11          # 11..14

#: which steering angle corrects segment i's offset: 0 = theta (vertical pair 1, 3), 1 = psi (2, 4)
SEG_PAIR = np.array([0, 1, 0, 1], dtype=np.int64)
#: +1 for the segment whose lead makes delta_V / delta_H positive (1, 2), -1 for 3, 4
SEG_SIGN = np.array([1.0, 1.0, -1.0, -1.0])

#: sensor offsets in each tip frame (mm): ~1 mm behind the tip, in the segment's lumen,
#: 0.6 mm off-axis on the segment's side (layout: 1 +z, 2 -y, 3 -z, 4 +y; see choice 2).
DEFAULT_SENSOR_OFFSETS = np.array([[-1.0, 0.0, 0.6],
                                   [-1.0, -0.6, 0.0],
                                   [-1.0, 0.0, -0.6],
                                   [-1.0, 0.6, 0.0]])


def epsilon_pbn4(radius_mm: float) -> float:
    """eps = 8 r_n sqrt(2) / (3 pi) (4.24): distance between opposite quadrants' centroids."""
    return 8.0 * radius_mm * math.sqrt(2.0) / (3.0 * math.pi)


@dataclass(frozen=True)
class Pbn4Needle:
    """Four-segment needle: radius r_n (mm), steering coefficient k (mm^-2), sensor offsets
    ndarray(4, 3) (mm, each in its segment's tip frame)."""

    radius_mm: float = 1.25
    k: float = 1.85e-4
    sensor_offsets_mm: np.ndarray = field(default_factory=lambda: DEFAULT_SENSOR_OFFSETS.copy())

    @property
    def eps(self) -> float:
        return epsilon_pbn4(self.radius_mm)

    def offsets(self) -> np.ndarray:
        return np.ascontiguousarray(np.asarray(self.sensor_offsets_mm, dtype=float).reshape(N_SEG, 3))


# --------------------------------------------------------------------------------------
# scalar series and the rear frame's rotation (elementary rotations: geometry.rotations)
# --------------------------------------------------------------------------------------

@njit(cache=True)
def arc_series(w):
    """S, C, D and dS/dw, dC/dw at w = angle^2 (see module docstring, choice 4).

    S = sin u / u, C = (1 - cos u) / u^2, D = (u - sin u) / u^3 with u = sqrt(w); Taylor
    series below w = 1e-2 (truncation < 1e-16), closed forms above.
    """
    if w < 1e-2:
        S = 1.0 - w / 6.0 + w * w / 120.0 - w * w * w / 5040.0
        C = 0.5 - w / 24.0 + w * w / 720.0 - w * w * w / 40320.0
        D = 1.0 / 6.0 - w / 120.0 + w * w / 5040.0 - w * w * w / 362880.0
        dS = -1.0 / 6.0 + w / 60.0 - w * w / 1680.0 + w * w * w / 90720.0
        dC = -1.0 / 24.0 + w / 360.0 - w * w / 13440.0 + w * w * w / 907200.0
    else:
        u = math.sqrt(w)
        su, cu = math.sin(u), math.cos(u)
        S = su / u
        C = (1.0 - cu) / w
        D = (1.0 - S) / w
        dS = (u * cu - su) / (2.0 * u * w)
        dC = (u * su - 2.0 * (1.0 - cu)) / (2.0 * w * w)
    return S, C, D, dS, dC


@njit(cache=True)
def rear_rotation(theta, psi):
    """R_r = R_z(psi) R_y(theta) (4.26), ndarray(3,3)."""
    return mm3(rot_z(psi), rot_y(theta))


# --------------------------------------------------------------------------------------
# model pieces
# --------------------------------------------------------------------------------------

@njit(cache=True)
def curvatures(delta_v, delta_h, theta, psi, k, eps):
    """(kappa_V, kappa_H) = k (delta_V - eps theta), k (delta_H - eps psi), mm^-1 (4.22)."""
    return k * (delta_v - eps * theta), k * (delta_h - eps * psi)


@njit(cache=True)
def tip_offsets(lengths, theta, psi, eps):
    """delta_t,i = l_i - l_r - (eps/2) sign_i angle_i (choice 3 of the module docstring).

    lengths ndarray(4) mm -> ndarray(4) mm.
    """
    lr = lengths.min()
    out = np.empty(N_SEG)
    for i in range(N_SEG):
        ang = theta if SEG_PAIR[i] == 0 else psi
        out[i] = lengths[i] - lr - 0.5 * eps * SEG_SIGN[i] * ang
    return out


@njit(cache=True)
def arc_pose(s, kappa_v, kappa_h):
    """Tip of the constant-curvature arc of length ``s`` from X_r (4.28)-(4.30, choice 4).

    Returns (p ndarray(3) mm, R ndarray(3,3)) in the X_r frame.
    """
    xv, xh = kappa_v * s, kappa_h * s
    w = xv * xv + xh * xh
    S, C, D, dS, dC = arc_series(w)
    p = np.array([s * S, s * xh * C, -s * xv * C])
    om = np.array([0.0, xv, xh])
    K = skew(om)
    R = np.eye(3) + S * K + C * mm3(K, K)
    return p, R


@njit(cache=True)
def arc_point_derivatives(s, kappa_v, kappa_h, d):
    """v = p + R d for the arc of :func:`arc_pose` and a point d ndarray(3) fixed in the tip frame.

    Returns (v, R, dv/ds, dv/dkappa_v, dv/dkappa_h), each ndarray(3) except R ndarray(3,3).
    """
    xv, xh = kappa_v * s, kappa_h * s
    w = xv * xv + xh * xh
    S, C, D, dS, dC = arc_series(w)
    om = np.array([0.0, xv, xh])
    K = skew(om)
    K2 = mm3(K, K)
    R = np.eye(3) + S * K + C * K2
    Jr = np.eye(3) - C * K + D * K2
    g = np.array([S, xh * C, -xv * C])
    v = s * g + mv3(R, d)
    M = -mm3(mm3(R, skew(d)), Jr)     # d(R d)/d omega
    dv_dxh = s * np.array([2.0 * xh * dS, C + 2.0 * xh * xh * dC, -2.0 * xv * xh * dC]) + M[:, 2]
    dv_dxv = s * np.array([2.0 * xv * dS, 2.0 * xh * xv * dC, -C - 2.0 * xv * xv * dC]) + M[:, 1]
    dv_ds = g + kappa_h * dv_dxh + kappa_v * dv_dxv
    return v, R, dv_ds, s * dv_dxv, s * dv_dxh


@njit(cache=True)
def segment_point(x, i, k, eps, d):
    """World (insertion-frame) position of the point ``d`` (tip frame of segment i) and the
    tip orientation R'_i, from the 15-state ``x`` (4.31)-(4.32). ``d = 0`` gives the tip."""
    kv, kh = curvatures(x[IDV], x[IDH], x[ITH], x[IPS], k, eps)
    p, Ra = arc_pose(x[IDT + i], kv, kh)
    Rr = rear_rotation(x[ITH], x[IPS])
    Rx = rot_x(x[IPHI + i])
    pr = np.array([x[IX], x[IY], x[IZ]])
    R = mm3(mm3(Rx, Rr), Ra)
    q = mv3(Rx, pr + mv3(Rr, p)) + mv3(R, d)
    return q, R


@njit(cache=True)
def point_jacobian(x, i, k, eps, d, H, row0):
    """Write d q / d x (3 x 15) of :func:`segment_point` into rows row0..row0+2 of ``H``;
    returns q ndarray(3)."""
    G = np.empty((3, N_STATE))
    return _point_and_tip_jacobian(x, i, k, eps, d, H, row0, G, 0, False)


@njit(cache=True)
def _point_and_tip_jacobian(x, i, k, eps, d, H, row0, G, grow0, with_tip):
    """:func:`point_jacobian` for the point d and, if ``with_tip``, for the tip itself
    (d = 0) into rows grow0..grow0+2 of ``G`` — one pass, the shared parts computed once."""
    th, ps, phi = x[ITH], x[IPS], x[IPHI + i]
    kv, kh = curvatures(x[IDV], x[IDH], th, ps, k, eps)
    v, Ra, dv_ds, dv_dkv, dv_dkh = arc_point_derivatives(x[IDT + i], kv, kh, d)
    Rz, Ry, Rx = rot_z(ps), rot_y(th), rot_x(phi)
    Rr = mm3(Rz, Ry)
    pr = np.array([x[IX], x[IY], x[IZ]])
    ey = np.array([0.0, 1.0, 0.0])
    ez = np.array([0.0, 0.0, 1.0])
    ex = np.array([1.0, 0.0, 0.0])
    dRr_dth = mm3(Rr, skew(ey))
    dRr_dps = mm3(skew(ez), Rr)
    RxRr = mm3(Rx, Rr)
    Sx = skew(ex)
    q = _write_point_rows(x, i, k, eps, pr, v, dv_ds, dv_dkv, dv_dkh, Rx, Rr, RxRr, dRr_dth, dRr_dps,
                          Sx, H, row0)
    if with_tip:
        v0, _, d0_ds, d0_dkv, d0_dkh = arc_point_derivatives(x[IDT + i], kv, kh, np.zeros(3))
        _write_point_rows(x, i, k, eps, pr, v0, d0_ds, d0_dkv, d0_dkh, Rx, Rr, RxRr, dRr_dth, dRr_dps,
                          Sx, G, grow0)
    return q


@njit(cache=True)
def _write_point_rows(x, i, k, eps, pr, v, dv_ds, dv_dkv, dv_dkh, Rx, Rr, RxRr, dRr_dth, dRr_dps, Sx,
                      H, row0):
    inner = pr + mv3(Rr, v)
    q = mv3(Rx, inner)
    c_th = mv3(Rx, mv3(dRr_dth, v)) + mv3(RxRr, dv_dkv * (-k * eps))
    c_ps = mv3(Rx, mv3(dRr_dps, v)) + mv3(RxRr, dv_dkh * (-k * eps))
    c_phi = mv3(Sx, q)
    c_dv = mv3(RxRr, dv_dkv * k)
    c_dh = mv3(RxRr, dv_dkh * k)
    c_dt = mv3(RxRr, dv_ds)
    for a in range(3):
        r = row0 + a
        for j in range(N_STATE):
            H[r, j] = 0.0
        H[r, IX] = Rx[a, 0]
        H[r, IY] = Rx[a, 1]
        H[r, IZ] = Rx[a, 2]
        H[r, ITH] = c_th[a]
        H[r, IPS] = c_ps[a]
        H[r, IPHI + i] = c_phi[a]
        H[r, IDV] = c_dv[a]
        H[r, IDH] = c_dh[a]
        H[r, IDT + i] = c_dt[a]
    return q


@njit(cache=True)
def measurement_and_tip_jacobians(x, k, eps, offsets, H, G):
    """h(x) ndarray(12); H ndarray(12, >=15) (sensor rows) and G ndarray(12, >=15) (the
    tips' position Jacobians, rows 3i..3i+2 for segment i) filled in place."""
    out = np.empty(N_MEAS)
    for i in range(N_SEG):
        q = _point_and_tip_jacobian(x, i, k, eps, offsets[i], H, 3 * i, G, 3 * i, True)
        for a in range(3):
            out[3 * i + a] = q[a]
    return out


@njit(cache=True)
def measurement(x, k, eps, offsets):
    """h(x) (4.39): the four sensor positions, ndarray(12) = [q_1, q_2, q_3, q_4]."""
    out = np.empty(N_MEAS)
    for i in range(N_SEG):
        q, R = segment_point(x, i, k, eps, offsets[i])
        for a in range(3):
            out[3 * i + a] = q[a]
    return out


@njit(cache=True)
def measurement_jacobian(x, k, eps, offsets):
    """(h(x) ndarray(12), H ndarray(12, 15)) — analytic."""
    H = np.zeros((N_MEAS, N_STATE))
    out = np.empty(N_MEAS)
    for i in range(N_SEG):
        q = point_jacobian(x, i, k, eps, offsets[i], H, 3 * i)
        for a in range(3):
            out[3 * i + a] = q[a]
    return out, H


@njit(cache=True)
def transition(x, lengths_new, dl_r, k, eps):
    """f(x) + b(u) (4.36)-(4.37) for one sample, returns ndarray(15).

    ``dl_r`` = v1(k+1) dt = l_r(k+1) - l_r(k) (mm); ``lengths_new`` ndarray(4) = l_i(k+1).
    Positions and angles advance by Euler steps of (4.24) with the prior heading and offsets
    (as the thesis's b(u)); torsion is a random walk (f's identity rows); delta_V, delta_H and
    delta_t,i are set from the new encoder lengths (their f rows are 0 / -eps angle).
    """
    th, ps = x[ITH], x[IPS]
    kv, kh = curvatures(x[IDV], x[IDH], th, ps, k, eps)
    xn = x.copy()
    cth = math.cos(th)
    xn[IX] = x[IX] + cth * math.cos(ps) * dl_r
    xn[IY] = x[IY] + cth * math.sin(ps) * dl_r
    xn[IZ] = x[IZ] - math.sin(th) * dl_r
    xn[ITH] = th + kv * dl_r
    xn[IPS] = ps + kh * dl_r
    xn[IDV] = lengths_new[0] - lengths_new[2]
    xn[IDH] = lengths_new[1] - lengths_new[3]
    dt = tip_offsets(lengths_new, th, ps, eps)
    for i in range(N_SEG):
        xn[IDT + i] = dt[i]
    return xn


@njit(cache=True)
def transition_jacobian(x, dl_r, k, eps):
    """F = d(f + b)/dx ndarray(15, 15) of :func:`transition`, analytic."""
    F = np.zeros((N_STATE, N_STATE))
    th, ps = x[ITH], x[IPS]
    cth, sth, cps, sps = math.cos(th), math.sin(th), math.cos(ps), math.sin(ps)
    F[IX, IX] = 1.0
    F[IY, IY] = 1.0
    F[IZ, IZ] = 1.0
    F[IX, ITH] = -sth * cps * dl_r
    F[IX, IPS] = -cth * sps * dl_r
    F[IY, ITH] = -sth * sps * dl_r
    F[IY, IPS] = cth * cps * dl_r
    F[IZ, ITH] = -cth * dl_r
    F[ITH, ITH] = 1.0 - k * eps * dl_r
    F[ITH, IDV] = k * dl_r
    F[IPS, IPS] = 1.0 - k * eps * dl_r
    F[IPS, IDH] = k * dl_r
    for i in range(N_SEG):
        F[IPHI + i, IPHI + i] = 1.0
        col = ITH if SEG_PAIR[i] == 0 else IPS
        F[IDT + i, col] = -0.5 * eps * SEG_SIGN[i]
    return F


# --------------------------------------------------------------------------------------
# convenience (plain NumPy) for the simulator, baseline and outputs
# --------------------------------------------------------------------------------------

def state_from_pose(pose5: np.ndarray, lengths: np.ndarray, phi: np.ndarray, eps: float) -> np.ndarray:
    """Assemble the 15-state from (x, y, z, theta, psi), lengths ndarray(4) and phi ndarray(4)."""
    x = np.zeros(N_STATE)
    x[:5] = pose5
    x[IPHI:IPHI + 4] = phi
    x[IDV] = lengths[0] - lengths[2]
    x[IDH] = lengths[1] - lengths[3]
    x[IDT:IDT + 4] = tip_offsets(np.asarray(lengths, dtype=float), float(pose5[3]), float(pose5[4]), eps)
    return x


def tip_poses(x: np.ndarray, needle: Pbn4Needle) -> tuple[np.ndarray, np.ndarray]:
    """Tip positions ndarray(4, 3) and orientations ndarray(4, 3, 3) of the 15-state ``x``."""
    pos = np.empty((N_SEG, 3))
    rot = np.empty((N_SEG, 3, 3))
    zero = np.zeros(3)
    for i in range(N_SEG):
        q, R = segment_point(x, i, needle.k, needle.eps, zero)
        pos[i], rot[i] = q, R
    return pos, rot
