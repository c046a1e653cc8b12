"""Kinematic model of the two-segment programmable bevel-tip needle (sPBN), thesis §4.2.1.

Frame: the insertion frame of CONTRACTS §4 (origin at the insertion point, +x the
insertion axis; the planar model lives in z = 0 before torsion).

State (4.13), ndarray(11), filter units mm, rad, s, mm^-2::

    x = [x, y, psi, delta, k1, phi_A, dphi_A, ddphi_A, phi_B, dphi_B, ddphi_B]

(x, y, psi): planar pose of the *rear* segment's tip; delta = l1 - l2 (segment 1 = A);
k1 the steering coefficient; phi the torsion of each segment and its first two
derivatives — with respect to the rear's insertion length (rad/mm, rad/mm^2), not time.

Choice (thesis ambiguity): (4.17) writes the second-order torsion dynamics with the
sampling time dt. We use the cruise step ds = v1 dt in its place: the thesis's torsion
(4.40)-(4.41) is generated per insertion step and its follow-the-leader rule is by depth,
so torsion is a function of insertion length; in time it would change with the speed of
insertion and go on twisting while the needle stands still. At the protocol's
v1 = 1 mm/s, rad/mm and rad/s coincide numerically, so the two forms are the same there.

Planar kinematics (4.1)-(4.4), Euler-discretised as (4.14)-(4.18) with the encoder
increments ds = v1 dt (rear advance) and dd = v2 dt::

    x' = x + cos(psi) ds,  y' = y + sin(psi) ds,  psi' = psi + k1 (delta - eps psi) ds,
    delta' = delta + dd,   k1' = k1,   [phi, dphi, ddphi]' = A(ds) [phi, dphi, ddphi]  (4.17)
    A(ds) = [[1, ds, ds^2/2], [0, 1, ds], [0, 0, 1]]
    eps = 8 R_n / (3 pi)                                                          (4.2)

Tip offset and leading segment (4.2), (4.5): delta_t = delta - eps psi; A leads when
delta_t >= 0 (at 0 the frames coincide, so the tie is immaterial), otherwise B.

Rear -> leading transform (4.6)-(4.9): xi = k1 delta_t^2 sgn(delta_t) = k1 delta_t |delta_t|,
R_c = (delta_t / xi) sgn(delta_t) = 1 / (k1 delta_t) (signed), and
rP_l = [R_c sin xi, R_c (1 - cos xi), 0], rR_l = R_z(xi). The leading tip therefore lies
|delta_t| of arc ahead on the circle of curvature rho = k1 delta_t (4.4) — the same
curvature the rear follows. We evaluate rP_l as |delta_t| [S(xi), C(xi)] with
S = sin(xi)/xi, C = (1 - cos xi)/xi, which is the same expression without the 0/0 at
delta_t = 0 (R_c -> inf).

Torsion (4.11)-(4.12): a world rotation about x, T'_i = R_x(phi_i) T_i, applied to each
segment with its own phi (A or B, whichever is rear or leading at the time).

Sensors (4.19)-(4.20): sensor i sits at the fixed offset ``offsets[i]`` (mm, tip frame,
no rotation) of segment i's tip: m_i = R_x(phi_i) (p_i + R_z(psi_i) offsets[i]), and
h(x) = [m_A, m_B] ndarray(6).

All kernels are numba ``@njit`` (a compiled fast path used by the filter loop) and are
equally callable from Python; the Jacobians are analytic (derived in the code comments
and checked against finite differences in tests/test_spbn_model.py). :func:`states_to_track`
turns a state sequence into the tip poses of a :class:`PoseTrack` (the filters' output and
the simulator's truth).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ....geometry.frames import apply_inverse_transform, rotate_frames_inverse
from ....geometry.rotations import rotation_to_quaternion
from ...data import PoseTrack

N_STATES = 11
N_MEAS = 6
IX, IY, IPSI, IDELTA, IK1 = 0, 1, 2, 3, 4
IPHI_A, IPHI_B = 5, 8


def epsilon(radius_mm: float) -> float:
    """eps = 8 R_n / (3 pi) (4.2), the base-to-tip offset correction per radian, mm."""
    return 8.0 * radius_mm / (3.0 * math.pi)


@njit(cache=True)
def leads_a(x, eps):
    """True when segment A leads in state x ndarray(11): the sign of the tip offset
    delta_t = delta - eps psi (4.2), (4.5) — A when delta_t >= 0 (the tie is immaterial: at
    delta_t = 0 the two tip frames coincide), B when delta_t < 0. This is the model's own
    rule (``planar_poses``, ``measurement_and_jacobian``), so every user of "the leader"
    agrees with the measurement function."""
    return x[IDELTA] - eps * x[IPSI] >= 0.0


@njit(cache=True)
def _sc(xi):
    """S = sin(xi)/xi, C = (1-cos xi)/xi and their derivatives dS/dxi, dC/dxi."""
    if abs(xi) < 1e-4:
        x2 = xi * xi
        return 1.0 - x2 / 6.0, xi / 2.0 - xi * x2 / 24.0, -xi / 3.0 + xi * x2 / 30.0, 0.5 - x2 / 8.0
    s, c = math.sin(xi), math.cos(xi)
    S = s / xi
    C = (1.0 - c) / xi
    dS = (xi * c - s) / (xi * xi)
    dC = (xi * s - (1.0 - c)) / (xi * xi)
    return S, C, dS, dC


@njit(cache=True)
def transition(x, ds, dd, dt, eps):
    """f(x) + b(u) of (4.14)-(4.18): the state after one step; ndarray(11).

    ds = v1 dt (rear advance, mm), dd = v2 dt (offset change, mm), dt (s, unused by the
    kinematics: torsion is propagated over ds, see the module docstring).
    """
    xn = x.copy()
    psi, delta, k1 = x[IPSI], x[IDELTA], x[IK1]
    xn[IX] = x[IX] + math.cos(psi) * ds
    xn[IY] = x[IY] + math.sin(psi) * ds
    xn[IPSI] = psi + k1 * (delta - eps * psi) * ds
    xn[IDELTA] = delta + dd
    h = 0.5 * ds * ds
    for b in (IPHI_A, IPHI_B):
        xn[b] = x[b] + ds * x[b + 1] + h * x[b + 2]
        xn[b + 1] = x[b + 1] + ds * x[b + 2]
    return xn


@njit(cache=True)
def transition_jacobian(x, ds, dd, dt, eps):
    """F = d(f + b)/dx at x, ndarray(11, 11)."""
    F = np.eye(N_STATES)
    psi, delta, k1 = x[IPSI], x[IDELTA], x[IK1]
    F[IX, IPSI] = -math.sin(psi) * ds
    F[IY, IPSI] = math.cos(psi) * ds
    F[IPSI, IPSI] = 1.0 - k1 * eps * ds
    F[IPSI, IDELTA] = k1 * ds
    F[IPSI, IK1] = (delta - eps * psi) * ds
    for b in (IPHI_A, IPHI_B):
        F[b, b + 1] = ds
        F[b, b + 2] = 0.5 * ds * ds
        F[b + 1, b + 2] = ds
    return F


@njit(cache=True)
def planar_poses(x, eps):
    """Planar tip poses before torsion: ndarray(2, 3) rows (px, py, heading) for A and B."""
    px, py, psi, delta, k1 = x[IX], x[IY], x[IPSI], x[IDELTA], x[IK1]
    dtip = delta - eps * psi
    s = abs(dtip)
    xi = k1 * dtip * s
    S, C, _, _ = _sc(xi)
    ox, oy = s * S, s * C
    c, sn = math.cos(psi), math.sin(psi)
    lead = np.array([px + c * ox - sn * oy, py + sn * ox + c * oy, psi + xi])
    rear = np.array([px, py, psi])
    out = np.empty((2, 3))
    if dtip >= 0.0:
        out[0], out[1] = lead, rear
    else:
        out[0], out[1] = rear, lead
    return out


@njit(cache=True)
def tip_poses(x, eps):
    """3-D tip poses after torsion (4.11)-(4.12): positions ndarray(2, 3), rotations ndarray(2, 3, 3)."""
    pl = planar_poses(x, eps)
    pos = np.empty((2, 3))
    rot = np.empty((2, 3, 3))
    for i in range(2):
        phi = x[IPHI_A] if i == 0 else x[IPHI_B]
        cf, sf = math.cos(phi), math.sin(phi)
        cp, sp = math.cos(pl[i, 2]), math.sin(pl[i, 2])
        pos[i, 0] = pl[i, 0]
        pos[i, 1] = cf * pl[i, 1]
        pos[i, 2] = sf * pl[i, 1]
        # Rx(phi) @ Rz(psi_i)
        rot[i, 0, 0], rot[i, 0, 1], rot[i, 0, 2] = cp, -sp, 0.0
        rot[i, 1, 0], rot[i, 1, 1], rot[i, 1, 2] = cf * sp, cf * cp, -sf
        rot[i, 2, 0], rot[i, 2, 1], rot[i, 2, 2] = sf * sp, sf * cp, cf
    return pos, rot


@njit(cache=True)
def tip_poses_batch(xs, eps):
    """:func:`tip_poses` for every row of ``xs`` ndarray(T, 11): ndarray(T, 2, 3), ndarray(T, 2, 3, 3)."""
    T = xs.shape[0]
    pos = np.empty((T, 2, 3))
    rot = np.empty((T, 2, 3, 3))
    for k in range(T):
        pos[k], rot[k] = tip_poses(xs[k], eps)
    return pos, rot


@njit(cache=True)
def measurement_and_jacobian(x, eps, offsets):
    """h(x) ndarray(6) (4.20) and H = dh/dx ndarray(6, 11), sensors at ``offsets`` ndarray(2, 3).

    Derivation (planar sensor point q, then m = Rx(phi) q):
      rear:  q = [x, y] + Rz(psi) o_xy  (+ o_z);  dq/dpsi = Rz'(psi) o_xy
      lead:  q = [x, y] + Rz(psi) w + Rz(psi + xi) o_xy, w = s [S(xi), C(xi)], s = |dt|,
             dt = delta - eps psi, xi = k1 dt s, dxi/ddt = 2 k1 s, dxi/dk1 = dt s,
             dw/ddt = sgn(dt) [S, C] + s [S', C'] dxi/ddt, dw/dk1 = s [S', C'] dxi/dk1;
             dq/ddelta = Rz(psi) dw/ddt + Rz'(psi_l) o_xy dxi/ddt
             dq/dk1    = Rz(psi) dw/dk1 + Rz'(psi_l) o_xy dxi/dk1
             dq/dpsi   = Rz'(psi) w - eps dq/ddelta + Rz'(psi_l) o_xy
      dm/dj = Rx(phi) dq/dj for j in (x, y, psi, delta, k1); dm/dphi = Rx'(phi) q.
    """
    px, py, psi, delta, k1 = x[IX], x[IY], x[IPSI], x[IDELTA], x[IK1]
    dtip = delta - eps * psi
    s = abs(dtip)
    sg = 1.0 if dtip >= 0.0 else -1.0
    xi = k1 * dtip * s
    S, C, dS, dC = _sc(xi)
    wx, wy = s * S, s * C
    dxi_dd = 2.0 * k1 * s
    dxi_dk = dtip * s
    dwx_dd = sg * S + s * dS * dxi_dd
    dwy_dd = sg * C + s * dC * dxi_dd
    dwx_dk = s * dS * dxi_dk
    dwy_dk = s * dC * dxi_dk
    c, sn = math.cos(psi), math.sin(psi)
    cl, sl = math.cos(psi + xi), math.sin(psi + xi)
    lead_idx = 0 if dtip >= 0.0 else 1
    h = np.empty(N_MEAS)
    H = np.zeros((N_MEAS, N_STATES))
    dq = np.zeros((3, 5))
    for i in range(2):
        ox, oy, oz = offsets[i, 0], offsets[i, 1], offsets[i, 2]
        for a in range(3):
            for j in range(5):
                dq[a, j] = 0.0
        if i == lead_idx:
            # Rz(psi_l) o and its derivative Rz'(psi_l) o = Rz(psi_l) [-oy, ox]
            rox, roy = cl * ox - sl * oy, sl * ox + cl * oy
            drx, dry = -roy, rox
            qx = px + c * wx - sn * wy + rox
            qy = py + sn * wx + c * wy + roy
            dqd_x = c * dwx_dd - sn * dwy_dd + drx * dxi_dd
            dqd_y = sn * dwx_dd + c * dwy_dd + dry * dxi_dd
            dqk_x = c * dwx_dk - sn * dwy_dk + drx * dxi_dk
            dqk_y = sn * dwx_dk + c * dwy_dk + dry * dxi_dk
            dqp_x = -sn * wx - c * wy - eps * dqd_x + drx
            dqp_y = c * wx - sn * wy - eps * dqd_y + dry
            dq[0, 2], dq[1, 2] = dqp_x, dqp_y
            dq[0, 3], dq[1, 3] = dqd_x, dqd_y
            dq[0, 4], dq[1, 4] = dqk_x, dqk_y
        else:
            rox, roy = c * ox - sn * oy, sn * ox + c * oy
            qx = px + rox
            qy = py + roy
            dq[0, 2], dq[1, 2] = -roy, rox
        dq[0, 0] = 1.0
        dq[1, 1] = 1.0
        qz = oz
        phi_i = IPHI_A if i == 0 else IPHI_B
        phi = x[phi_i]
        cf, sf = math.cos(phi), math.sin(phi)
        r = 3 * i
        h[r] = qx
        h[r + 1] = cf * qy - sf * qz
        h[r + 2] = sf * qy + cf * qz
        for j in range(5):
            H[r, j] = dq[0, j]
            H[r + 1, j] = cf * dq[1, j] - sf * dq[2, j]
            H[r + 2, j] = sf * dq[1, j] + cf * dq[2, j]
        H[r + 1, phi_i] = -sf * qy - cf * qz
        H[r + 2, phi_i] = cf * qy - sf * qz
    return h, H


@njit(cache=True)
def measurement(x, eps, offsets):
    """h(x) ndarray(6): the two sensor positions in the insertion frame (4.19)-(4.20)."""
    h, _ = measurement_and_jacobian(x, eps, offsets)
    return h


@njit(cache=True)
def tip_position_jacobian(x, eps):
    """d(tip positions)/dx ndarray(6, 11): h with zero sensor offsets (for pos_std_mm)."""
    _, H = measurement_and_jacobian(x, eps, np.zeros((2, 3)))
    return H


def states_to_track(t, xs, eps, insertion_frame, stds=None, extras=None) -> PoseTrack:
    """Tip poses (tracker frame) of the state sequence ``xs`` ndarray(T, 11) (insertion frame)."""
    M = np.asarray(insertion_frame, dtype=float)
    pos, rot = tip_poses_batch(np.ascontiguousarray(xs, dtype=float), eps)
    pos_tr = apply_inverse_transform(M, pos)
    quat = rotation_to_quaternion(rotate_frames_inverse(M, rot))
    roll = np.rad2deg(xs[:, [IPHI_A, IPHI_B]])
    return PoseTrack(t=np.asarray(t, dtype=float), position=pos_tr, quaternion=quat, roll_deg=roll,
                     pos_std_mm=stds, extras=dict(extras or {}))
