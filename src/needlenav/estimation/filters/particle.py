"""Generic particle filter core (model passed in): weights in logs, systematic resampling on
an effective-sample-size trigger, regularisation, angle-aware estimates, seeded.

The thesis names particle filters as a next step (§4.6). Sequential importance
resampling with the transition prior as proposal (the bootstrap filter, Gordon et al.
1993)::

    predict:  x_i <- f(x_i, u) + n_i,   n_i ~ N(0, Q)
    update:   log w_i <- log w_i + log N(z; h(x_i), R)   on the present rows of z
    ESS = 1 / sum w_i^2 (normalised w);  resample when ESS < ess_fraction * N

Systematic resampling (Kitagawa 1996; Douc & Cappé 2005): one uniform u0 ~ U[0, 1/N),
points u_j = u0 + j/N, index of each in the cumulative weights — O(N), lowest variance
of the usual schemes, one random number per resampling (so runs are reproducible from
the seed alone).

Regularisation (Musso, Oudjane & Le Gland 2001): after a resampling, copies of the same
particle are moved apart by a Gaussian kernel with the weighted covariance C of the
particles before resampling and the optimal bandwidth for a Gaussian kernel,
``h = (4 / (N (d + 2)))^(1 / (d + 4))``, jitter ``h chol(C) e``. Without it the states
with little process noise (the needle's position, its steering coefficient) collapse to
a few distinct values after a handful of resamplings and the filter can no longer move
them: sample impoverishment.

Gating: the predictive moments of the measurement, ``z_hat = sum w h(x_i)``,
``S = Cov_w(h(x)) + R``, give ``d2 = y^T S^-1 y``; with ``gate > 0`` and ``d2 > gate``
the weights are left unchanged (the sample is rejected), as in the EKF/UKF cores.

Angles: components flagged in ``angle_states`` are averaged circularly and wrapped.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
from numba import njit

from ...errors import NeedlenavError
from .kalman import present_rows, wrap_angle
from .ukf import cholesky_lower, deviations, repair_pd, weighted_mean


@njit(cache=True)
def systematic_resample(w, u0):
    """Indices ndarray(N) int64 drawn from normalised weights ``w`` ndarray(N) by systematic
    resampling with offset ``u0`` in [0, 1) (scaled by 1/N inside)."""
    N = w.shape[0]
    idx = np.empty(N, dtype=np.int64)
    c = w[0]
    i = 0
    step = 1.0 / N
    u = u0 * step
    for j in range(N):
        while u > c and i < N - 1:
            i += 1
            c += w[i]
        idx[j] = i
        u += step
    return idx


@njit(cache=True)
def normalise_log_weights(logw):
    """Normalised weights ndarray(N) from log weights (max-shifted, no underflow to all-zero)."""
    m = logw.max()
    w = np.exp(logw - m)
    return w / w.sum()


@njit(cache=True)
def effective_sample_size(w):
    """ESS = 1 / sum w_i^2 of normalised weights ``w``."""
    s = 0.0
    for i in range(w.shape[0]):
        s += w[i] * w[i]
    return 1.0 / s


@njit(cache=True)
def gaussian_loglik_update(logw, Z, z, R, valid, gate):
    """Add log N(z; Z_i, R) over the present rows to ``logw`` in place; returns d2 of the
    measurement against the particles' predictive distribution (0.0 without rows). With
    ``gate > 0`` and ``d2 > gate`` the weights are left unchanged.

    logw ndarray(N); Z ndarray(N, m) = h(x_i); z ndarray(m); R ndarray(m, m); valid ndarray(m).
    """
    N, m = Z.shape
    idx = present_rows(valid)
    k = idx.shape[0]
    if k == 0:
        return 0.0
    Rs = np.empty((k, k))
    for a in range(k):
        for b in range(k):
            Rs[a, b] = R[idx[a], idx[b]]
    w = normalise_log_weights(logw)
    zhat = np.zeros(k)
    for i in range(N):
        for a in range(k):
            zhat[a] += w[i] * Z[i, idx[a]]
    S = Rs.copy()
    for i in range(N):
        for a in range(k):
            da = Z[i, idx[a]] - zhat[a]
            for b in range(k):
                S[a, b] += w[i] * da * (Z[i, idx[b]] - zhat[b])
    y = np.empty(k)
    for a in range(k):
        y[a] = z[idx[a]] - zhat[a]
    d2 = y @ np.linalg.solve(S, y)
    if gate > 0.0 and d2 > gate:
        return d2
    L, ok = cholesky_lower(Rs)
    if not ok:
        L, ok = cholesky_lower(repair_pd(Rs, 1e-12))
    r = np.empty(k)
    for i in range(N):
        for a in range(k):
            r[a] = z[idx[a]] - Z[i, idx[a]]
        # forward substitution L v = r; -0.5 |v|^2 (constants cancel in the normalisation)
        q = 0.0
        for a in range(k):
            s = r[a]
            for b in range(a):
                s -= L[a, b] * r[b]
            r[a] = s / L[a, a]
            q += r[a] * r[a]
        logw[i] += -0.5 * q
    return d2


@njit(cache=True)
def weighted_moments(X, w, angle_states):
    """(mean ndarray(n), covariance ndarray(n, n)) of particles ``X`` with weights ``w``."""
    m = weighted_mean(X, w, angle_states)
    D = deviations(X, m, angle_states)
    C = (D.T * w) @ D
    return m, 0.5 * (C + C.T)


def kernel_bandwidth(N: int, d: int) -> float:
    """Optimal Gaussian-kernel bandwidth ``(4 / (N (d + 2)))^(1/(d + 4))`` (Musso et al. 2001)."""
    return (4.0 / (N * (d + 2.0))) ** (1.0 / (d + 4.0))


def matrix_sqrt(C: np.ndarray) -> np.ndarray:
    """A factor A with A A^T = C for a symmetric PSD ``C`` (eigen-decomposition, so a
    singular C — deterministic states — is fine)."""
    w, V = np.linalg.eigh(0.5 * (C + C.T))
    return V * np.sqrt(np.clip(w, 0.0, None))


class ParticleFilter:
    """Bootstrap particle filter on a model passed to :meth:`predict` and :meth:`update`.

    particles ndarray(N, n); ``rng`` a seed or Generator (``np.random.default_rng`` once);
    ``angle_states`` ndarray(n) bool; ``ess_fraction`` the resampling trigger;
    ``regularise`` the post-resampling kernel jitter; ``gate`` as in the Kalman cores.
    ``fx(X, u) -> X'`` and ``hx(X) -> Z`` act on all particles at once (rows).
    """

    def __init__(self, particles, rng=None, *, angle_states=None, ess_fraction: float = 0.5,
                 regularise: bool = True, gate: float = 0.0):
        X = np.array(particles, dtype=float)
        if X.ndim != 2 or X.shape[0] < 2:
            raise NeedlenavError(f"particles must have shape (N >= 2, n), got {X.shape}")
        if not 0.0 < ess_fraction <= 1.0:
            raise NeedlenavError(f"ess_fraction must lie in (0, 1], got {ess_fraction}")
        self.X = X
        self.N, self.n = X.shape
        self.logw = np.full(self.N, -math.log(self.N))
        self.rng = np.random.default_rng(rng)
        self.angle_states = (np.zeros(self.n, dtype=bool) if angle_states is None
                             else np.asarray(angle_states, dtype=bool))
        self.ess_fraction = float(ess_fraction)
        self.regularise = bool(regularise)
        self.gate = float(gate)
        self.h = kernel_bandwidth(self.N, self.n)
        self.resamples = 0
        self.d2 = 0.0

    @property
    def weights(self) -> np.ndarray:
        return normalise_log_weights(self.logw)

    def ess(self) -> float:
        return float(effective_sample_size(self.weights))

    def predict(self, u, fx: Callable, Q_sqrt: np.ndarray | None = None) -> None:
        """``X <- fx(X, u) + Q_sqrt e`` (``Q_sqrt`` ndarray(n, n) with Q = A A^T)."""
        X = np.asarray(fx(self.X, u), dtype=float)
        if X.shape != self.X.shape:
            raise NeedlenavError(f"fx(X, u) must return shape {self.X.shape}, got {X.shape}")
        if Q_sqrt is not None:
            X = X + self.rng.standard_normal((self.N, self.n)) @ np.asarray(Q_sqrt).T
        self._wrap(X)
        self.X = X

    def update(self, z, hx: Callable, R, valid=None) -> bool:
        """Reweight by the likelihood of ``z`` ndarray(m); False if gated out. Resamples
        when the ESS falls below the trigger."""
        z = np.asarray(z, dtype=float)
        ok = ~np.isnan(z) if valid is None else (np.asarray(valid, dtype=bool) & ~np.isnan(z))
        Z = np.ascontiguousarray(hx(self.X), dtype=float)
        R = np.asarray(R, dtype=float)
        self.d2 = float(gaussian_loglik_update(self.logw, Z, np.where(ok, z, 0.0), R, ok, self.gate))
        accepted = not (self.gate > 0 and self.d2 > self.gate)
        self.resample_if_needed()
        return accepted

    def resample_if_needed(self) -> bool:
        w = self.weights
        if effective_sample_size(w) >= self.ess_fraction * self.N:
            return False
        _, C = weighted_moments(self.X, w, self.angle_states)
        idx = systematic_resample(w, self.rng.random())
        X = self.X[idx]
        if self.regularise:
            X = X + self.h * (self.rng.standard_normal((self.N, self.n)) @ matrix_sqrt(C).T)
            self._wrap(X)
        self.X = X
        self.logw = np.full(self.N, -math.log(self.N))
        self.resamples += 1
        return True

    def estimate(self):
        """(mean ndarray(n), covariance ndarray(n, n)) of the weighted particles."""
        return weighted_moments(self.X, self.weights, self.angle_states)

    def _wrap(self, X: np.ndarray) -> None:
        if self.angle_states.any():
            a = self.angle_states
            X[:, a] = (X[:, a] + np.pi) % (2 * np.pi) - np.pi


@njit(cache=True)
def wrap_columns(X, angle_states):
    """Wrap the angle columns of ``X`` in place."""
    for j in range(X.shape[1]):
        if angle_states[j]:
            for i in range(X.shape[0]):
                X[i, j] = wrap_angle(X[i, j])
