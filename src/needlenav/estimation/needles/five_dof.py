"""Measurement model for 5-DoF EM sensors: the sensor's axis direction (thesis §4.6).

A 5-DoF EM coil reports its position and the direction of its axis (pitch and yaw, not
roll about itself). The coil lies along its segment, so its axis is the tip frame's x axis
(CONTRACTS §4: "the x axis of a tip frame is the segment's direction of travel") — the
sensor frame has no rotation relative to the tip frame (thesis, after 4.18). In the
insertion frame::

    u_i = R'_i e_x,      R'_i = R_x(phi_i) R_i                      (4.11)-(4.12), (4.32)

and the log's ``s{i}_ux..uz`` are u in the tracker frame, so z_dir = R_m u_tracker with
R_m the rotation of ``insertion_frame`` (directions do not translate).

Where the roll information comes from: u_i = R_x(phi_i) d_i with d_i the untwisted
direction, so d u / d phi = e_x x u — of size |sin(angle between u and the insertion
axis)|. The direction therefore carries roll information in proportion to how far the
segment has turned away from +x: nothing on a straight needle, a lot after steering.
Positions carry it through the sensor's distance from the axis (lumen offset plus the
needle's lateral excursion) — the two are complementary.

Two-segment model (:mod:`.spbn.model`): R'_i = R_x(phi_i) R_z(psi_i), psi_i = psi (rear)
or psi + xi (leading, xi = k1 delta_t |delta_t|, delta_t = delta - eps psi, 4.6)::

    u = (cos psi_i, cos phi sin psi_i, sin phi sin psi_i)
    du/dpsi_i = (-sin psi_i, cos phi cos psi_i, sin phi cos psi_i),
    du/dphi   = (0, -sin phi sin psi_i, cos phi sin psi_i)
    leading: dpsi_i/dpsi = 1 - 2 eps k1 |delta_t|, dpsi_i/ddelta = 2 k1 |delta_t|,
             dpsi_i/dk1 = delta_t |delta_t|                       (analytic)

Four-segment model (:mod:`.pbn4.model`): u_i = the first column of the tip rotation of
``segment_point``; its Jacobian by central differences (step 1e-6 in every state, 30
evaluations of a closed form — the arc rotation's own derivative is not exposed by the
model module, and this is accurate to ~1e-10, far below the sensor noise).

Noise: an angular noise of std sigma_u (rad) per axis perpendicular to u makes the
components of u noisy by ~sigma_u (and the component along u by O(sigma_u^2)); we use
R_u = sigma_u^2 I_3 — slightly pessimistic along u where the residual is ~0 anyway, and
never singular. :data:`DEFAULT_DIRECTION_STD_DEG` = 0.5 deg, a little above the 0.3 deg
RMS an NDI Aurora 5-DoF sensor is specified for (the thesis gives no value).

The models' adapters append these rows after the positions with
:func:`append_direction_rows`.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from numba import njit

from ...geometry.frames import rotate_vectors
from ...geometry.rotations import quaternion_to_matrix
from ..data import InsertionLog, PoseTrack
from .pbn4 import model as pm
from .spbn import model as sm

DEFAULT_DIRECTION_STD_DEG = 0.5


@njit(cache=True)
def spbn_directions_and_jacobian(x, eps):
    """Sensor axes of the two segments, insertion frame: (u ndarray(6), J ndarray(6, 11))."""
    psi, delta, k1 = x[sm.IPSI], x[sm.IDELTA], x[sm.IK1]
    dtip = delta - eps * psi
    s = abs(dtip)
    xi = k1 * dtip * s
    lead = 0 if dtip >= 0.0 else 1
    u = np.empty(6)
    J = np.zeros((6, sm.N_STATES))
    for i in range(2):
        iphi = sm.IPHI_A if i == 0 else sm.IPHI_B
        phi = x[iphi]
        cf, sf = math.cos(phi), math.sin(phi)
        pi_ = psi + xi if i == lead else psi
        cp, sp = math.cos(pi_), math.sin(pi_)
        r = 3 * i
        u[r], u[r + 1], u[r + 2] = cp, cf * sp, sf * sp
        dux, duy, duz = -sp, cf * cp, sf * cp
        if i == lead:
            gp = 1.0 - 2.0 * eps * k1 * s
            gd = 2.0 * k1 * s
            gk = dtip * s
        else:
            gp, gd, gk = 1.0, 0.0, 0.0
        J[r, sm.IPSI], J[r + 1, sm.IPSI], J[r + 2, sm.IPSI] = dux * gp, duy * gp, duz * gp
        J[r, sm.IDELTA], J[r + 1, sm.IDELTA], J[r + 2, sm.IDELTA] = dux * gd, duy * gd, duz * gd
        J[r, sm.IK1], J[r + 1, sm.IK1], J[r + 2, sm.IK1] = dux * gk, duy * gk, duz * gk
        J[r + 1, iphi] = -sf * sp
        J[r + 2, iphi] = cf * sp
    return u, J


@njit(cache=True)
def spbn_directions(x, eps):
    """Sensor axes ndarray(6) of the two segments (insertion frame)."""
    u, _ = spbn_directions_and_jacobian(x, eps)
    return u


@njit(cache=True)
def pbn4_directions(x, k, eps):
    """Sensor axes ndarray(12) of the four segments (insertion frame)."""
    zero = np.zeros(3)
    out = np.empty(3 * pm.N_SEG)
    for i in range(pm.N_SEG):
        _, R = pm.segment_point(x, i, k, eps, zero)
        out[3 * i], out[3 * i + 1], out[3 * i + 2] = R[0, 0], R[1, 0], R[2, 0]
    return out


@njit(cache=True)
def pbn4_directions_and_jacobian(x, k, eps):
    """(u ndarray(12), J ndarray(12, 15)), J by central differences (module docstring)."""
    u = pbn4_directions(x, k, eps)
    n = x.shape[0]
    J = np.zeros((3 * pm.N_SEG, n))
    h = 1e-6
    xp = x.copy()
    for j in range(n):
        xp[j] = x[j] + h
        up = pbn4_directions(xp, k, eps)
        xp[j] = x[j] - h
        um = pbn4_directions(xp, k, eps)
        xp[j] = x[j]
        for a in range(3 * pm.N_SEG):
            J[a, j] = (up[a] - um[a]) / (2.0 * h)
    return u, J


def directions_from_track(quaternion_wxyz: np.ndarray) -> np.ndarray:
    """Tip-frame x axes ndarray(T, N, 3) of orientations ndarray(T, N, 4) (w, x, y, z)."""
    return quaternion_to_matrix(quaternion_wxyz)[..., :, 0]


def add_directions(log: InsertionLog, truth: PoseTrack, sigma_deg: float = DEFAULT_DIRECTION_STD_DEG,
                   rng=None) -> InsertionLog:
    """A copy of ``log`` with 5-DoF columns simulated from ``truth`` (same frame as the log):
    the true sensor axis turned by a random small rotation about an axis perpendicular to
    it, angle ~ N(0, sigma) per perpendicular axis; missing where the position is missing."""
    rng = np.random.default_rng(rng)
    u = directions_from_track(truth.quaternion)
    T, N, _ = u.shape
    # two unit vectors perpendicular to each u
    a = np.where(np.abs(u[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    e1 = np.cross(u, a)
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    e2 = np.cross(u, e1)
    g = rng.normal(0.0, math.radians(sigma_deg), size=(T, N, 2))
    v = u + g[..., :1] * e1 + g[..., 1:] * e2
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    v[~log.valid] = np.nan
    return replace(log, directions=v)


def sensor_rows(j: int, n_seg: int, with_dir: bool) -> np.ndarray:
    """The measurement rows of sensor j (0-based) in the layout :func:`append_direction_rows`
    makes: its position rows 3j..3j+2, then (``with_dir``) its axis rows 3N+3j..3N+3j+2."""
    rows = [3 * j, 3 * j + 1, 3 * j + 2]
    if with_dir:
        rows += [3 * n_seg + 3 * j, 3 * n_seg + 3 * j + 1, 3 * n_seg + 3 * j + 2]
    return np.array(rows)


def append_direction_rows(log: InsertionLog, insertion_frame: np.ndarray, z: np.ndarray, valid: np.ndarray,
                          R_pos: np.ndarray, var_u: float):
    """The position measurements z ndarray(T, 3N), valid ndarray(T, 3N) with the log's 5-DoF
    axes (when it has them) appended, rotated into the insertion frame.

    Returns (z, valid, R, with_dir): R block diagonal, ``R_pos`` for the positions and
    ``var_u`` for each axis component; with_dir False (and z, valid unchanged) without axes.
    """
    n_pos = z.shape[1]
    with_dir = log.directions is not None
    if with_dir:
        d = log.directions
        dv = ~np.isnan(d).any(axis=2) & log.valid
        u = rotate_vectors(insertion_frame, np.where(dv[..., None], d, 0.0))
        z = np.concatenate([z, u.reshape(len(log), -1)], axis=1)
        valid = np.concatenate([valid, np.repeat(dv, 3, axis=1)], axis=1)
    m = z.shape[1]
    R = np.zeros((m, m))
    R[:n_pos, :n_pos] = R_pos
    R[n_pos:, n_pos:] = var_u * np.eye(m - n_pos)
    return np.ascontiguousarray(z), np.ascontiguousarray(valid), R, with_dir
