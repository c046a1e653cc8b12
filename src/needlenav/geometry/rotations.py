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


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (w, x, y, z), w >= 0."""
    R = np.asarray(R, dtype=float)
    shape = R.shape[:-2]
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()  # (x, y, z, w)
    q = np.concatenate([q[:, 3:], q[:, :3]], axis=1)
    q[q[:, 0] < 0] *= -1.0
    return q.reshape(shape + (4,))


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
