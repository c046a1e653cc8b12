"""Generic Extended Kalman Filter core (model passed in), in two layers.

Names follow the maths and filterpy (``filterpy/kalman/EKF.py``): state ``x`` ndarray(n),
covariance ``P`` ndarray(n,n), state-transition Jacobian ``F`` ndarray(n,n), process noise
``Q`` ndarray(n,n), measurement noise ``R`` ndarray(m,m), gain ``K`` ndarray(n,m), residual
``y = z - h(x)`` and innovation covariance ``S = H P H^T + R``.

Layer 1 — compiled building blocks (numba ``@njit``, cacheable), used by the fast filter
loops of each needle model (``needles/spbn/ekf.py``, ``needles/pbn4/ekf.py``):

* :func:`predict_step` — ``x <- f(x, u)`` (already evaluated by the model), ``P <- F P F^T + Q``.
* :func:`update_step` — Joseph-form update on the rows of the measurement that are present
  (``valid`` mask: a missing sample drops its rows of ``H``, ``z`` and ``R``), residual rows
  listed in ``angle_rows`` wrapped to (-pi, pi], Mahalanobis distance ``d2 = y^T S^-1 y``
  returned and, when ``gate > 0`` and ``d2 > gate``, the update skipped (outlier gating).

Layer 2 — :class:`ExtendedKalmanFilter`, a small readable class on top, for tests, new
models and any caller who prefers plain Python: ``predict(u, fx, F_jacobian)`` and
``update(z, hx, H_jacobian, residual=...)`` with the model's functions passed in, prior
(``x_prior, P_prior``) and posterior (``x_post, P_post``) kept, shape checks on every input.

Why Joseph form: ``P = (I - K H) P (I - K H)^T + K R K^T`` is algebraically equal to the
short form ``(I - K H) P`` for the optimal gain, but it stays symmetric and positive
semi-definite under rounding and under any gain (a gated or otherwise sub-optimal one),
whereas the short form can lose positive definiteness after many steps with small R.
After each predict and update ``P`` is symmetrised as ``(P + P^T) / 2``.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from numba import njit

from ...errors import NeedlenavError

TWO_PI = 2.0 * np.pi


@njit(cache=True)
def wrap_angle(a):
    """Wrap an angle (radians) to (-pi, pi]."""
    w = (a + np.pi) % TWO_PI - np.pi
    if w == -np.pi:
        w = np.pi
    return w


@njit(cache=True)
def present_rows(valid):
    """int ndarray(k): indices of the measurement rows present in ``valid`` (bool ndarray(m))."""
    idx = np.empty(valid.shape[0], dtype=np.int64)
    k = 0
    for i in range(valid.shape[0]):
        if valid[i]:
            idx[k] = i
            k += 1
    return idx[:k]


@njit(cache=True)
def predict_step(x, P, x_new, F, Q):
    """Covariance prediction ``P <- F P F^T + Q`` and ``x <- x_new``, in place.

    ``x_new`` ndarray(n) is ``f(x, u)`` evaluated by the model, ``F`` ndarray(n,n) its
    Jacobian at the prior state, ``Q`` ndarray(n,n).
    """
    n = x.shape[0]
    FP = F @ P
    Pn = FP @ F.T + Q
    for i in range(n):
        x[i] = x_new[i]
        for j in range(n):
            P[i, j] = 0.5 * (Pn[i, j] + Pn[j, i])


@njit(cache=True)
def update_step(x, P, z, hx, H, R, valid, angle_rows, gate):
    """Joseph-form measurement update on the present rows, in place.

    Parameters (m = full measurement size, n = state size):
      x ndarray(n), P ndarray(n,n) — updated in place;
      z ndarray(m) measurement, hx ndarray(m) = h(x), H ndarray(m,n) Jacobian of h,
      R ndarray(m,m) measurement noise, valid ndarray(m) bool (False = missing row),
      angle_rows ndarray(m) bool (True = residual is an angle, wrapped to (-pi, pi]),
      gate float — skip the update when the Mahalanobis distance squared exceeds it
      (``gate <= 0`` disables gating).

    Returns ``d2 = y^T S^-1 y`` over the present rows (0.0 when no row is present,
    the value that caused the skip when gated out). Rows absent from ``valid`` are
    removed from ``H``, ``z`` and ``R`` (not given infinite variance), so a missing sample
    leaves the state exactly as predicted in the directions it would have observed.
    """
    n = x.shape[0]
    idx = present_rows(valid)
    k = idx.shape[0]
    if k == 0:
        return 0.0
    y = np.empty(k)
    Hs = np.empty((k, n))
    Rs = np.empty((k, k))
    for a in range(k):
        ia = idx[a]
        r = z[ia] - hx[ia]
        if angle_rows[ia]:
            r = wrap_angle(r)
        y[a] = r
        for j in range(n):
            Hs[a, j] = H[ia, j]
        for b in range(k):
            Rs[a, b] = R[ia, idx[b]]
    PHt = P @ Hs.T
    S = Hs @ PHt + Rs
    Sinv = np.linalg.inv(S)
    Siy = Sinv @ y
    d2 = 0.0
    for a in range(k):
        d2 += y[a] * Siy[a]
    if gate > 0.0 and d2 > gate:
        return d2
    K = PHt @ Sinv
    dx = K @ y
    for i in range(n):
        x[i] += dx[i]
    IKH = np.eye(n) - K @ Hs
    # Joseph form: symmetric and PSD for any gain and under rounding (see module docstring).
    Pn = IKH @ P @ IKH.T + K @ Rs @ K.T
    for i in range(n):
        for j in range(n):
            P[i, j] = 0.5 * (Pn[i, j] + Pn[j, i])
    return d2


def as_vector(a, n: int, name: str) -> np.ndarray:
    """``a`` as ndarray(n) of floats, or NeedlenavError naming ``name`` (the classes' shape checks)."""
    a = np.asarray(a, dtype=float)
    if a.shape != (n,):
        raise NeedlenavError(f"{name} must have shape ({n},), got {a.shape}")
    return a


def as_matrix(a, shape: tuple[int, int], name: str) -> np.ndarray:
    """``a`` as ndarray(shape); a scalar or a diagonal vector of a square matrix is expanded."""
    a = np.asarray(a, dtype=float)
    if a.ndim == 0:
        if shape[0] != shape[1]:
            raise NeedlenavError(f"{name}: a scalar is only allowed for a square matrix")
        return float(a) * np.eye(shape[0])
    if a.ndim == 1 and shape[0] == shape[1] and a.shape == (shape[0],):
        return np.diag(a)
    if a.shape != shape:
        raise NeedlenavError(f"{name} must have shape {shape}, got {a.shape}")
    return a


def mahalanobis(y: np.ndarray, S: np.ndarray) -> float:
    """Mahalanobis distance ``sqrt(y^T S^-1 y)`` of a residual ``y`` ndarray(m) under ``S``."""
    y = np.asarray(y, dtype=float)
    return float(np.sqrt(y @ np.linalg.solve(S, y)))


class ExtendedKalmanFilter:
    """An EKF whose model is passed to :meth:`predict` and :meth:`update`.

    ``x`` ndarray(dim_x), ``P``, ``Q`` ndarray(dim_x, dim_x); ``R`` ndarray(dim_z, dim_z)
    (a scalar or a diagonal vector is expanded). After ``predict``: ``x_prior, P_prior``;
    after ``update``: ``x_post, P_post``, the residual ``y``, ``S``, ``K`` and the
    squared Mahalanobis distance ``d2`` (``gate``: skip updates with ``d2 > gate``).
    """

    def __init__(self, dim_x: int, dim_z: int, x0, P0, Q, R, gate: float = 0.0):
        self.dim_x, self.dim_z = int(dim_x), int(dim_z)
        self.x = as_vector(x0, dim_x, "x0").copy()
        self.P = as_matrix(P0, (dim_x, dim_x), "P0").copy()
        self.Q = as_matrix(Q, (dim_x, dim_x), "Q").copy()
        self.R = as_matrix(R, (dim_z, dim_z), "R").copy()
        self.gate = float(gate)
        self.x_prior, self.P_prior = self.x.copy(), self.P.copy()
        self.x_post, self.P_post = self.x.copy(), self.P.copy()
        self.y = np.zeros(dim_z)
        self.S = np.zeros((dim_z, dim_z))
        self.K = np.zeros((dim_x, dim_z))
        self.d2 = 0.0

    def predict(self, u, fx: Callable, F_jacobian: Callable) -> None:
        """``x <- fx(x, u)``, ``P <- F P F^T + Q`` with ``F = F_jacobian(x, u)`` at the prior x."""
        F = as_matrix(F_jacobian(self.x, u), (self.dim_x, self.dim_x), "F")
        x_new = as_vector(fx(self.x, u), self.dim_x, "fx(x, u)")
        self.x = x_new.copy()
        P = F @ self.P @ F.T + self.Q
        self.P = 0.5 * (P + P.T)
        self.x_prior, self.P_prior = self.x.copy(), self.P.copy()

    def update(self, z, hx: Callable, H_jacobian: Callable, residual: Callable | None = None,
               valid=None) -> bool:
        """Correct with measurement ``z`` ndarray(dim_z); returns False if gated out.

        ``valid`` ndarray(dim_z) bool drops missing rows (NaN entries of ``z`` are
        treated as missing too). ``residual(z, hz)`` defaults to ``z - hz`` — pass one
        that wraps angles for angular measurements.
        """
        z = as_vector(z, self.dim_z, "z")
        ok = ~np.isnan(z) if valid is None else (np.asarray(valid, dtype=bool) & ~np.isnan(z))
        hz = as_vector(hx(self.x), self.dim_z, "hx(x)")
        H = as_matrix(H_jacobian(self.x), (self.dim_z, self.dim_x), "H")
        if not ok.any():
            self.x_post, self.P_post = self.x.copy(), self.P.copy()
            self.d2 = 0.0
            return True
        zf = np.where(ok, z, hz)
        y = (residual(zf, hz) if residual is not None else zf - hz)[ok]
        Hs, Rs = H[ok], self.R[np.ix_(ok, ok)]
        PHt = self.P @ Hs.T
        S = Hs @ PHt + Rs
        self.d2 = float(y @ np.linalg.solve(S, y))
        self.S, self.y = S, y
        if self.gate > 0 and self.d2 > self.gate:
            return False
        K = np.linalg.solve(S.T, PHt.T).T  # K = P H^T S^-1
        self.K = K
        self.x = self.x + K @ y
        IKH = np.eye(self.dim_x) - K @ Hs
        # Joseph form: keeps P symmetric PSD for any gain and under rounding.
        P = IKH @ self.P @ IKH.T + K @ Rs @ K.T
        self.P = 0.5 * (P + P.T)
        self.x_post, self.P_post = self.x.copy(), self.P.copy()
        return True

    def mahalanobis(self) -> float:
        """Mahalanobis distance of the last update's residual."""
        return float(np.sqrt(self.d2))
