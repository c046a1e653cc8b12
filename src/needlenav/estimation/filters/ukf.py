"""Generic Unscented Kalman Filter core (model passed in), in two layers like :mod:`kalman`.

The thesis names the UKF as a next step (§4.6). Names follow the maths and filterpy
(``filterpy/kalman/UKF.py``): state ``x`` ndarray(n), covariance ``P`` ndarray(n,n),
sigma points ``X`` ndarray(2n+1, n), weights ``Wm``, ``Wc`` ndarray(2n+1), process and
measurement noise ``Q``, ``R``.

Scaled sigma points (Julier 2002; Wan & van der Merwe 2000)::

    lambda = alpha^2 (n + kappa) - n,     L = chol((n + lambda) P)   (lower, P = L L^T / (n+lambda))
    X_0 = x,  X_i = x + L[:, i],  X_{n+i} = x - L[:, i]              (i = 1..n)
    Wm_0 = lambda / (n + lambda),  Wc_0 = Wm_0 + 1 - alpha^2 + beta,  Wm_i = Wc_i = 1 / (2 (n + lambda))

Defaults alpha = 1, beta = 2, kappa = 0 (lambda = 0): every covariance weight is >= 0, so
the predicted covariance ``sum Wc d d^T + Q`` is positive semi-definite by construction —
the smaller alpha often quoted (1e-3) makes Wc_0 hugely negative and P indefinite under
rounding. The price is a spread of sqrt(n) sigma; the thesis does not pick one.

Predict: propagate every sigma point through ``f``; ``x = mean(X', Wm)``,
``P = sum_i Wc_i r_i r_i^T + Q`` with ``r_i = residual(X'_i, x)``.

Update on the *present* rows (the same masked-measurement convention as
:func:`kalman.update_step`: a missing row is removed from ``Z``, ``z`` and ``R``, never
given an infinite variance)::

    Z_i = h(X_i),  z_hat = mean(Z, Wm),  S = sum Wc dz dz^T + R,  Pxz = sum Wc dx dz^T,
    K = Pxz S^-1,  x <- x + K y,  P <- P - K S K^T,  y = residual(z, z_hat)

with the Mahalanobis distance ``d2 = y^T S^-1 y`` returned and the update skipped when
``gate > 0 and d2 > gate`` (outlier gating, as the EKF core). The update reuses the
*predicted* sigma points (no redraw), the usual additive-noise UKF.

Angles: state components flagged in ``angle_states`` are averaged as circular means
``atan2(sum W sin, sum W cos)`` and their residuals wrapped to (-pi, pi]; measurement
rows flagged in ``angle_rows`` likewise. The Python class takes general hooks
(``residual_x``, ``residual_z``, ``mean_x``, ``mean_z``) for anything else.

Covariance safety: after each step P is symmetrised; ``P - K S K^T`` is PD in exact
arithmetic but can lose it under rounding when R is tiny, so the Cholesky of the next
sigma-point draw is checked and, on failure, P is repaired by clipping its eigenvalues to
``PD_FLOOR`` times its largest (counted in ``repairs``; never silent).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from numba import njit

from ...errors import NeedlenavError
from .kalman import as_matrix, as_vector, present_rows, wrap_angle

PD_FLOOR = 1e-12


@dataclass(frozen=True)
class SigmaWeights:
    """Scaled sigma-point weights for dimension ``n``: ``Wm``, ``Wc`` ndarray(2n+1) and the
    spread factor ``c = n + lambda`` (sigma points at x +- columns of chol(c P))."""

    n: int
    alpha: float
    beta: float
    kappa: float
    Wm: np.ndarray
    Wc: np.ndarray
    c: float


def sigma_weights(n: int, alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0) -> SigmaWeights:
    """Weights of the scaled unscented transform (module docstring)."""
    if n < 1 or not alpha > 0:
        raise NeedlenavError(f"sigma_weights: need n >= 1 and alpha > 0, got n={n}, alpha={alpha}")
    lam = alpha * alpha * (n + kappa) - n
    c = n + lam
    if not c > 0:
        raise NeedlenavError(f"sigma_weights: n + lambda must be > 0, got {c}")
    Wm = np.full(2 * n + 1, 0.5 / c)
    Wc = Wm.copy()
    Wm[0] = lam / c
    Wc[0] = lam / c + 1.0 - alpha * alpha + beta
    return SigmaWeights(n=n, alpha=alpha, beta=beta, kappa=kappa, Wm=Wm, Wc=Wc, c=c)


@njit(cache=True)
def cholesky_lower(A):
    """(L, ok): lower Cholesky factor of the symmetric ndarray(n,n) ``A``; ok False when a
    pivot is not positive (no exception, so compiled loops can repair and go on)."""
    n = A.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return L, False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
    return L, True


@njit(cache=True)
def repair_pd(P, floor):
    """Symmetric ``P`` with eigenvalues clipped to ``floor * max(eig, 1e-300)`` (a copy)."""
    S = 0.5 * (P + P.T)
    w, V = np.linalg.eigh(S)
    top = max(w.max(), 1e-300)
    for i in range(w.shape[0]):
        if w[i] < floor * top:
            w[i] = floor * top
    out = (V * w) @ V.T
    return 0.5 * (out + out.T)


@njit(cache=True)
def sigma_points(x, P, c, angle_states):
    """(X ndarray(2n+1, n), repaired): sigma points of N(x, P) at spread c = n + lambda.

    Angle components are wrapped to (-pi, pi]. ``repaired`` is True when P was not PD and
    had to be repaired first (module docstring)."""
    n = x.shape[0]
    L, ok = cholesky_lower(c * P)
    repaired = False
    if not ok:
        L, ok = cholesky_lower(c * repair_pd(P, 1e-12))
        repaired = True
    X = np.empty((2 * n + 1, n))
    for j in range(n):
        X[0, j] = x[j]
    for i in range(n):
        for j in range(n):
            X[1 + i, j] = x[j] + L[j, i]
            X[1 + n + i, j] = x[j] - L[j, i]
    for j in range(n):
        if angle_states[j]:
            for i in range(2 * n + 1):
                X[i, j] = wrap_angle(X[i, j])
    return X, repaired


@njit(cache=True)
def weighted_mean(X, W, angle_cols):
    """Weighted mean of the rows of ``X`` ndarray(s, n); circular mean on ``angle_cols``."""
    s, n = X.shape
    m = np.zeros(n)
    for j in range(n):
        if angle_cols[j]:
            sn = 0.0
            cs = 0.0
            for i in range(s):
                sn += W[i] * math.sin(X[i, j])
                cs += W[i] * math.cos(X[i, j])
            m[j] = math.atan2(sn, cs)
        else:
            acc = 0.0
            for i in range(s):
                acc += W[i] * X[i, j]
            m[j] = acc
    return m


@njit(cache=True)
def deviations(X, m, angle_cols):
    """Rows ``X_i - m`` ndarray(s, n), angle columns wrapped."""
    s, n = X.shape
    D = np.empty((s, n))
    for i in range(s):
        for j in range(n):
            d = X[i, j] - m[j]
            if angle_cols[j]:
                d = wrap_angle(d)
            D[i, j] = d
    return D


@njit(cache=True)
def predict_from_sigma(Xf, Wm, Wc, Q, angle_states):
    """(x, P) from propagated sigma points ``Xf`` ndarray(2n+1, n): unscented mean and
    ``P = sum Wc r r^T + Q`` (symmetrised)."""
    x = weighted_mean(Xf, Wm, angle_states)
    D = deviations(Xf, x, angle_states)
    P = (D.T * Wc) @ D + Q
    return x, 0.5 * (P + P.T)


@njit(cache=True)
def update_from_sigma(x, P, X, Z, z, R, valid, Wm, Wc, angle_states, angle_rows, gate):
    """Masked UKF update in place (module docstring); returns ``d2`` (0.0 without rows).

    x ndarray(n), P ndarray(n,n) (prior, updated in place); X ndarray(s, n) the sigma
    points Z was computed from; Z ndarray(s, m) = h(X_i); z ndarray(m); R ndarray(m,m);
    valid ndarray(m) bool; gate: skip when d2 > gate (<= 0: off).
    """
    n = x.shape[0]
    s = X.shape[0]
    idx = present_rows(valid)
    k = idx.shape[0]
    if k == 0:
        return 0.0
    Zs = np.empty((s, k))
    zs = np.empty(k)
    ang = np.zeros(k, dtype=np.bool_)
    Rs = np.empty((k, k))
    for a in range(k):
        ia = idx[a]
        zs[a] = z[ia]
        ang[a] = angle_rows[ia]
        for i in range(s):
            Zs[i, a] = Z[i, ia]
        for b in range(k):
            Rs[a, b] = R[ia, idx[b]]
    zhat = weighted_mean(Zs, Wm, ang)
    DZ = deviations(Zs, zhat, ang)
    DX = deviations(X, x, angle_states)
    S = (DZ.T * Wc) @ DZ + Rs
    Pxz = (DX.T * Wc) @ DZ
    y = np.empty(k)
    for a in range(k):
        r = zs[a] - zhat[a]
        if ang[a]:
            r = wrap_angle(r)
        y[a] = r
    Sinv = np.linalg.inv(S)
    Siy = Sinv @ y
    d2 = 0.0
    for a in range(k):
        d2 += y[a] * Siy[a]
    if gate > 0.0 and d2 > gate:
        return d2
    K = Pxz @ Sinv
    dx = K @ y
    for i in range(n):
        v = x[i] + dx[i]
        if angle_states[i]:
            v = wrap_angle(v)
        x[i] = v
    Pn = P - K @ S @ K.T
    for i in range(n):
        for j in range(n):
            P[i, j] = 0.5 * (Pn[i, j] + Pn[j, i])
    return d2


# --- Layer 2: a readable class with hooks ------------------------------------------------

def angle_residual(mask) -> Callable:
    """A residual hook ``r(a, b) = a - b`` with the components in ``mask`` wrapped."""
    mask = np.asarray(mask, dtype=bool)

    def residual(a, b):
        d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
        d[..., mask] = (d[..., mask] + np.pi) % (2 * np.pi) - np.pi
        return d

    return residual


def angle_mean(mask) -> Callable:
    """A mean hook ``mean(X ndarray(s, n), W ndarray(s))`` circular on the components in ``mask``."""
    mask = np.asarray(mask, dtype=bool)

    def mean(X, W):
        X = np.asarray(X, dtype=float)
        m = W @ X
        if mask.any():
            m[mask] = np.arctan2(W @ np.sin(X[:, mask]), W @ np.cos(X[:, mask]))
        return m

    return mean


class UnscentedKalmanFilter:
    """A UKF whose model is passed to :meth:`predict` and :meth:`update`.

    ``x`` ndarray(dim_x); ``P``, ``Q`` ndarray(dim_x, dim_x); ``R`` ndarray(dim_z, dim_z)
    (a scalar or a diagonal vector is expanded). Hooks: ``residual_x(a, b)``,
    ``mean_x(X, W)`` for the state; ``residual_z``, ``mean_z`` for measurements (default
    plain subtraction and weighted average; see :func:`angle_residual`, :func:`angle_mean`).
    After ``predict``: ``x_prior, P_prior, sigmas_f``; after ``update``: ``x_post, P_post``,
    ``y``, ``S``, ``K``, ``d2`` (``gate``: skip updates with ``d2 > gate``).
    """

    def __init__(self, dim_x: int, dim_z: int, x0, P0, Q, R, *, alpha: float = 1.0,
                 beta: float = 2.0, kappa: float = 0.0, gate: float = 0.0,
                 residual_x: Callable | None = None, mean_x: Callable | None = None,
                 residual_z: Callable | None = None, mean_z: Callable | None = None):
        self.dim_x, self.dim_z = int(dim_x), int(dim_z)
        self.x = as_vector(x0, dim_x, "x0").copy()
        self.P = as_matrix(P0, (dim_x, dim_x), "P0").copy()
        self.Q = as_matrix(Q, (dim_x, dim_x), "Q").copy()
        self.R = as_matrix(R, (dim_z, dim_z), "R").copy()
        self.w = sigma_weights(self.dim_x, alpha, beta, kappa)
        self.gate = float(gate)
        self.residual_x = residual_x or (lambda a, b: np.asarray(a) - np.asarray(b))
        self.residual_z = residual_z or (lambda a, b: np.asarray(a) - np.asarray(b))
        self.mean_x = mean_x or (lambda X, W: W @ X)
        self.mean_z = mean_z or (lambda Z, W: W @ Z)
        self.repairs = 0
        self.sigmas_f = self.sigma_points()
        self.x_prior, self.P_prior = self.x.copy(), self.P.copy()
        self.x_post, self.P_post = self.x.copy(), self.P.copy()
        self.y = np.zeros(0)
        self.S = np.zeros((0, 0))
        self.K = np.zeros((dim_x, 0))
        self.d2 = 0.0

    def sigma_points(self) -> np.ndarray:
        """Sigma points ndarray(2n+1, n) of the current (x, P)."""
        n = self.dim_x
        L, ok = cholesky_lower(self.w.c * self.P)
        if not ok:
            self.P = repair_pd(self.P, PD_FLOOR)
            self.repairs += 1
            L, ok = cholesky_lower(self.w.c * self.P)
        X = np.empty((2 * n + 1, n))
        X[0] = self.x
        X[1:n + 1] = self.x + L.T
        X[n + 1:] = self.x - L.T
        return X

    def predict(self, u, fx: Callable) -> None:
        """Propagate the sigma points of (x, P) through ``fx(x, u)``; unscented mean and covariance."""
        X = self.sigma_points()
        Xf = np.array([fx(X[i], u) for i in range(X.shape[0])], dtype=float)
        if Xf.shape != X.shape:
            raise NeedlenavError(f"fx(x, u) must return shape ({self.dim_x},), got {Xf.shape[1:]}")
        self.x = np.asarray(self.mean_x(Xf, self.w.Wm), dtype=float)
        D = np.array([self.residual_x(Xf[i], self.x) for i in range(Xf.shape[0])])
        P = (D.T * self.w.Wc) @ D + self.Q
        self.P = 0.5 * (P + P.T)
        self.sigmas_f = Xf
        self.x_prior, self.P_prior = self.x.copy(), self.P.copy()

    def update(self, z, hx: Callable, valid=None) -> bool:
        """Correct with ``z`` ndarray(dim_z) (NaN or ``valid`` False = missing row); False if gated out.

        The sigma points are redrawn from the current (x, P) so that an update right after
        another update (or without a predict) is still correct.
        """
        z = as_vector(z, self.dim_z, "z")
        ok = ~np.isnan(z) if valid is None else (np.asarray(valid, dtype=bool) & ~np.isnan(z))
        self.d2 = 0.0
        if not ok.any():
            self.x_post, self.P_post = self.x.copy(), self.P.copy()
            return True
        X = self.sigma_points()
        Z = np.array([hx(X[i]) for i in range(X.shape[0])], dtype=float)
        if Z.shape != (X.shape[0], self.dim_z):
            raise NeedlenavError(f"hx(x) must return shape ({self.dim_z},), got {Z.shape[1:]}")
        Wm, Wc = self.w.Wm, self.w.Wc
        zfull = np.where(ok, z, 0.0)
        zhat_full = np.asarray(self.mean_z(Z, Wm), dtype=float)
        DZ = np.array([self.residual_z(Z[i], zhat_full) for i in range(Z.shape[0])])[:, ok]
        DX = np.array([self.residual_x(X[i], self.x) for i in range(X.shape[0])])
        S = (DZ.T * Wc) @ DZ + self.R[np.ix_(ok, ok)]
        Pxz = (DX.T * Wc) @ DZ
        y = np.asarray(self.residual_z(zfull, zhat_full), dtype=float)[ok]
        self.d2 = float(y @ np.linalg.solve(S, y))
        self.S, self.y = S, y
        if self.gate > 0 and self.d2 > self.gate:
            return False
        K = np.linalg.solve(S.T, Pxz.T).T  # K = Pxz S^-1
        self.K = K
        self.x = self.x + K @ y
        P = self.P - K @ S @ K.T
        self.P = 0.5 * (P + P.T)
        self.x_post, self.P_post = self.x.copy(), self.P.copy()
        return True
