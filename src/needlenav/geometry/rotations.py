"""Rotations: elementary rotations and 3x3 products (compiled), quaternions and matrices,
the geodesic angle between two orientations, and angle wrapping.

Quaternions are scalar-first ``(w, x, y, z)`` (CONTRACTS §4) and unit; the ones made here
have ``w >= 0``. Conversions use :class:`scipy.spatial.transform.Rotation`.

The ``@njit`` functions run inside the needle models' compiled kernels; each is also
callable from Python (``.py_func`` is the plain NumPy version).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.spatial.transform import Rotation


@njit(cache=True)
def rot_x(a):
    """R_x(a) ndarray(3, 3), a in radians."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@njit(cache=True)
def rot_y(a):
    """R_y(a) ndarray(3, 3), a in radians."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@njit(cache=True)
def rot_z(a):
    """R_z(a) ndarray(3, 3), a in radians."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@njit(cache=True)
def skew(v):
    """[v]x ndarray(3, 3): skew(v) @ a = v x a."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@njit(cache=True)
def mm3(A, B):
    """3x3 product by loops: numba's ``@`` calls BLAS, whose call overhead dominates at 3x3."""
    C = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            C[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return C


@njit(cache=True)
def mv3(A, v):
    """3x3 matrix times 3-vector by loops (see :func:`mm3`)."""
    out = np.empty(3)
    for i in range(3):
        out[i] = A[i, 0] * v[0] + A[i, 1] * v[1] + A[i, 2] * v[2]
    return out


@njit(cache=True)
def _quaternions_of(R, out):
    """Markley's method (the one scipy's ``Rotation.from_matrix`` uses on a rotation matrix):
    from the largest of R00, R11, R22 and the trace, then normalised, w >= 0 (w, x, y, z).
    R ndarray(n, 3, 3) -> out ndarray(n, 4); a non-finite matrix gives NaN."""
    q = np.empty(4)      # x, y, z, w
    for n in range(R.shape[0]):
        m = R[n]
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        c, best = 0, m[0, 0]
        if m[1, 1] > best:
            c, best = 1, m[1, 1]
        if m[2, 2] > best:
            c, best = 2, m[2, 2]
        if tr > best:
            c = 3
        if c != 3:
            i = c
            j = (i + 1) % 3
            k = (j + 1) % 3
            q[i] = 1.0 - tr + 2.0 * m[i, i]
            q[j] = m[j, i] + m[i, j]
            q[k] = m[k, i] + m[i, k]
            q[3] = m[k, j] - m[j, k]
        else:
            q[0] = m[2, 1] - m[1, 2]
            q[1] = m[0, 2] - m[2, 0]
            q[2] = m[1, 0] - m[0, 1]
            q[3] = 1.0 + tr
        s = 1.0 / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        if q[3] < 0.0:
            s = -s
        out[n, 0], out[n, 1], out[n, 2], out[n, 3] = q[3] * s, q[0] * s, q[1] * s, q[2] * s
    return out


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (w, x, y, z), w >= 0.

    Compiled (:func:`_quaternions_of`): equal to scipy's ``Rotation.from_matrix`` to 1e-15 on
    rotation matrices, without its ~0.1 ms of overhead per call (the on-line filters convert
    every row). Unlike scipy it does not orthogonalise a matrix that is not a rotation first."""
    R = np.asarray(R, dtype=float)
    shape = R.shape[:-2]
    flat = np.ascontiguousarray(R.reshape(-1, 3, 3))
    return _quaternions_of(flat, np.empty((flat.shape[0], 4))).reshape(shape + (4,))


def quaternion_to_matrix(quaternion_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z; normalised here) -> (..., 3, 3) rotation matrices,
    NaN for a quaternion that is not finite or is zero (an undefined pose)."""
    q = np.asarray(quaternion_wxyz, dtype=float)
    flat = q.reshape(-1, 4)
    out = np.full((flat.shape[0], 3, 3), np.nan)
    ok = np.isfinite(flat).all(axis=1) & np.any(flat != 0.0, axis=1)
    if ok.any():
        out[ok] = Rotation.from_quat(flat[ok], scalar_first=True).as_matrix()
    return out.reshape(q.shape[:-1] + (3, 3))


def wrap_deg(a):
    """Wrap degrees to (-180, 180]."""
    w = (np.asarray(a, dtype=float) + 180.0) % 360.0 - 180.0
    return np.where(w == -180.0, 180.0, w)


def orientation_error_deg(est_quat: np.ndarray, true_quat: np.ndarray) -> np.ndarray:
    """Geodesic angle (deg) between two orientations, ``2 acos |<q1, q2>| / (|q1| |q2|)``:
    quaternions ndarray(..., 4) (w first; any norm) -> ndarray(...)."""
    e = np.asarray(est_quat, dtype=float)
    t = np.asarray(true_quat, dtype=float)
    dot = np.abs(np.sum(e * t, axis=-1) / (np.linalg.norm(e, axis=-1) * np.linalg.norm(t, axis=-1)))
    return np.rad2deg(2.0 * np.arccos(np.clip(dot, 0.0, 1.0)))
