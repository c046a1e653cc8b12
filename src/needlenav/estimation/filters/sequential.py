"""Sequential filters for any needle model: a per-sensor-gated EKF, a UKF and a particle
filter, one run loop over a model *adapter* passed in (what it offers:
:mod:`needlenav.estimation.filters.protocol`; the two needles' adapters are
``needles/spbn/adapter.py`` and ``needles/pbn4/adapter.py``).

An adapter carries the model's own process and measurement functions and the filter
settings of the model's registered EKF (Q, P0, R, the tracker -> insertion frame, the
encoder inputs, the initial state), so the three filters differ only in how they
propagate uncertainty — which is what a comparison should vary. Its measurements are the
sensor positions, then the 5-DoF sensor axes when the log has them; a model may add a
linear pseudo-measurement per row (``coupling``: the two-segment needle's follow-the-leader
torsion), applied as an exact Kalman update in the EKF and UKF (for a linear h the
unscented and the Kalman update coincide) and as a likelihood factor in the PF.

Measurements are processed sensor by sensor (sequential updates; exact for the block-
diagonal R, and what lets the gate reject one coil's sample and keep the other's). Each
sample is gated at ``monitoring.gate_threshold(dof, p_false)`` (``[filter] gate > 0`` in the
parameters fixes the threshold instead); a sensor rejected ``reacquire_after`` times in a
row has its position states freed by the size of its residual and the sample is accepted
(re-acquisition); frozen samples (:func:`monitoring.detect_frozen`) are dropped first; the
extra EST.csv columns are :func:`monitoring.confidence_columns`'s.

Filters: :class:`GatedEKF` (the EKF, sequential and gated; ``needlenav estimate --filter
ekf-gated``), :class:`PoseUKF` (:mod:`.ukf`), :class:`PosePF` (:mod:`.particle`; ``seed``
from ``--seed``). Each is ``Filter(adapter, seed)``; ``run(log) -> PoseTrack``, the loop over
``row`` (one row: predict, gated updates, coupling, estimate) that the on-line estimator
(:mod:`needlenav.estimation.online`) calls once per step, the adapter appending each row's
inputs (``start`` / ``extend``) instead of preparing the whole log.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from numba import njit

from ...errors import BadInputError
from ..data import InsertionLog, PoseTrack
from . import monitoring
from .kalman import predict_step, update_step
from .particle import (
    effective_sample_size,
    gaussian_loglik_update,
    kernel_bandwidth,
    matrix_sqrt,
    normalise_log_weights,
    systematic_resample,
    weighted_moments,
    wrap_columns,
)
from .ukf import predict_from_sigma, sigma_points, sigma_weights, update_from_sigma, weighted_mean


@njit(cache=True)
def _tip_cov_trace(T, Wc):
    """sqrt(trace) of the weighted covariance of each segment's tip (rows of T ndarray(s, 3N))."""
    s, m = T.shape
    nseg = m // 3
    mean = np.zeros(m)
    tot = 0.0
    for i in range(s):
        tot += Wc[i]
    out = np.zeros(nseg)
    for j in range(m):
        acc = 0.0
        for i in range(s):
            acc += Wc[i] * T[i, j]
        mean[j] = acc / tot
    for j in range(m):
        acc = 0.0
        for i in range(s):
            d = T[i, j] - mean[j]
            acc += Wc[i] * d * d
        out[j // 3] += acc / tot
    for g in range(nseg):
        out[g] = math.sqrt(max(out[g], 0.0))
    return out


def reacquire_variance(z, h, mask, n_pos_rows: int = 3) -> float:
    """Variance per position state that makes a rejected sample's position residual
    plausible again: the mean square of its position rows' residuals (mm^2)."""
    r = (z - h)[mask]
    r = r[:n_pos_rows]
    return float(np.mean(r * r)) if r.size else 0.0


# --- the shared run loop -----------------------------------------------------------------

class _PoseFilterBase:
    """Common run loop: frozen-sample removal, per-sensor gated updates with re-acquisition,
    confidence columns. Subclasses implement ``_predict``, ``_update_sensor`` (returns d2
    and whether accepted) and ``_estimate`` (state, tip stds); ``_init`` and ``_couple``
    here are the Gaussian filters' (the PF overrides both).

    ``adapter``: the needle model (:class:`needlenav.estimation.filters.protocol.NeedleAdapter`);
    its ``params.gate > 0`` fixes the gate, else ``p_false`` sets it per sample size;
    ``use_directions=False`` ignores 5-DoF axes in the log.
    """

    def __init__(self, adapter, seed: int = 0, *, p_false: float = monitoring.DEFAULT_P_FALSE,
                 monitor: monitoring.MonitorParams = monitoring.MonitorParams(), use_directions: bool = True):
        self.adapter = adapter
        self.params = adapter.params
        self.seed = seed
        self.monitor = monitor
        self.p_false = float(p_false)
        self.use_directions = bool(use_directions)

    def _init(self, prep):
        """Start from the adapter's x0, P0 (the Gaussian filters; the PF draws its cloud)."""
        self.x = prep.x0.copy()
        self.P = prep.P0.copy()
        self.angle_rows = np.zeros(prep.z.shape[1], dtype=np.bool_)

    def _couple(self, k):
        """The adapter's linear pseudo-measurement (the follow-the-leader coupling), if any, as
        an exact Kalman update (the Gaussian filters; for a linear h the unscented update
        equals it). The PF applies it as a likelihood factor instead."""
        c = self.adapter.coupling(k, self.x)
        if c is None:
            return
        G, r = c
        update_step(self.x, self.P, np.zeros(1), np.array([G @ self.x]), G[None, :],
                    np.array([[r]]), np.ones(1, dtype=np.bool_), np.zeros(1, dtype=np.bool_), 0.0)

    def _threshold(self, dof: int) -> float:
        if self.params.gate > 0:
            return float(self.params.gate)
        return monitoring.gate_threshold(dof, self.p_false)

    def begin(self, prep, n_rows_hint: int = 0):
        """Start a run from the adapter's prepared first row(s) ``prep`` (its x0, P0, R,
        with_dir): the state, the gate thresholds and the per-sensor rejection runs."""
        ad = self.adapter
        self._prep_with_dir = prep.with_dir
        self._skip_first = prep.skip_first
        self._rows = [ad.sensor_rows(j, prep.with_dir) for j in range(ad.n_seg)]
        self._thr = {}
        self._run = np.zeros(ad.n_seg, dtype=int)
        self._mask = np.zeros(prep.z.shape[1], dtype=np.bool_)
        self._init(prep)

    def row(self, k: int, z: np.ndarray, valid: np.ndarray):
        """Row k (the adapter already holds its inputs): predict (k >= 1), the per-sensor gated
        updates with re-acquisition, the coupling, the estimate. Returns (state ndarray(n),
        tip std ndarray(N), d2 ndarray(N), dof ndarray(N), accepted ndarray(N))."""
        ad = self.adapter
        N = ad.n_seg
        d2 = np.zeros(N)
        dof = np.zeros(N, dtype=int)
        acc = np.zeros(N, dtype=bool)
        mask = self._mask
        if k > 0:
            self._predict(k)
        if not (k == 0 and self._skip_first):
            for j in range(N):
                mask[:] = False
                r = self._rows[j]
                mask[r] = valid[r]
                m = int(mask.sum())
                if m == 0:
                    continue
                if m not in self._thr:
                    self._thr[m] = self._threshold(m)
                force = self._run[j] + 1 >= self.monitor.reacquire_after
                dk, ok = self._update_sensor(z, mask, self._thr[m], self._prep_with_dir, force)
                d2[j], dof[j], acc[j] = dk, m, ok
                self._run[j] = 0 if ok else self._run[j] + 1
        self._couple(k)
        x, std = self._estimate()
        return x, std, d2, dof, acc

    def clean(self, log: InsertionLog):
        """(log without its frozen samples and, with ``use_directions=False``, its axes; frozen
        ndarray(T, N))."""
        frozen = monitoring.detect_frozen(log)
        if frozen.any():
            log = monitoring.drop_samples(log, frozen)
        if not self.use_directions and log.directions is not None:
            log = replace(log, directions=None)
        return log, frozen

    def run_states(self, log: InsertionLog):
        """(states ndarray(T, n), tip std ndarray(T, N), extras dict) — insertion frame.
        The loop over :meth:`row` (which the on-line estimator calls row by row)."""
        log, frozen = self.clean(log)
        ad = self.adapter
        prep = ad.prepare(log)
        T, N = len(log), ad.n_seg
        xs = np.empty((T, ad.n))
        stds = np.empty((T, N))
        d2 = np.zeros((T, N))
        dof = np.zeros((T, N), dtype=int)
        acc = np.zeros((T, N), dtype=bool)
        self.begin(prep)
        for k in range(T):
            xs[k], stds[k], d2[k], dof[k], acc[k] = self.row(k, prep.z[k], prep.valid[k])
        extras = monitoring.confidence_columns(prep.depth, d2, dof, acc, stds, frozen, self.monitor)
        return xs, stds, extras

    def run(self, log: InsertionLog) -> PoseTrack:
        xs, stds, extras = self.run_states(log)
        return self.adapter.to_track(log.t, xs, stds, extras)


class GatedEKF(_PoseFilterBase):
    """The models' EKF (same f, F, h, H, Q, R) with sequential per-sensor gated Joseph
    updates (``kalman.update_step``), re-acquisition and the 5-DoF directions."""

    def _predict(self, k):
        ad = self.adapter
        F = ad.F(self.x, k)
        xn = ad.f(self.x, k)
        predict_step(self.x, self.P, xn, F, ad.Q_at(k))

    def _update_sensor(self, z, mask, thr, with_dir, force):
        ad = self.adapter
        h, H = ad.h_jac(self.x, with_dir)
        d2 = update_step(self.x, self.P, z, h, H, ad.R, mask, self.angle_rows, thr)
        if thr > 0 and d2 > thr:
            if not force:
                return d2, False
            # re-acquisition: the readings moved away from the prediction for a while — free
            # the position states by the residual's size (heading, k1, torsion keep their
            # covariance: inflating those too would let one jump corrupt them), then accept
            pp = ad.position_states
            self.P[pp, pp] += reacquire_variance(z, h, mask)
            update_step(self.x, self.P, z, h, H, ad.R, mask, self.angle_rows, 0.0)
        return d2, True

    def _estimate(self):
        ad = self.adapter
        J = ad.tip_jacobian(self.x)  # h with zero sensor offsets
        C = J @ self.P @ J.T
        d = np.diag(C).reshape(ad.n_seg, 3).sum(axis=1)
        return self.x.copy(), np.sqrt(np.maximum(d, 0.0))


class PoseUKF(_PoseFilterBase):
    """Unscented Kalman filter (:mod:`.ukf`) on the models' f and h; ``alpha``, ``beta``,
    ``kappa`` as in :func:`ukf.sigma_weights`."""

    def __init__(self, adapter, seed=0, *, alpha=1.0, beta=2.0, kappa=0.0, **kw):
        super().__init__(adapter, seed, **kw)
        self.w = sigma_weights(self.adapter.n, alpha, beta, kappa)
        self.repairs = 0

    def _sigma(self):
        X, rep = sigma_points(self.x, self.P, self.w.c, self.adapter.angle_states)
        self.repairs += int(rep)
        return X

    def _predict(self, k):
        ad = self.adapter
        Xf = ad.propagate(self._sigma(), k)
        self.x, self.P = predict_from_sigma(Xf, self.w.Wm, self.w.Wc, ad.Q_at(k), ad.angle_states)

    def _update_sensor(self, z, mask, thr, with_dir, force):
        ad = self.adapter
        X = self._sigma()
        Z = ad.measure(X, with_dir)
        d2 = update_from_sigma(self.x, self.P, X, Z, z, ad.R, mask, self.w.Wm, self.w.Wc,
                               ad.angle_states, self.angle_rows, thr)
        if thr > 0 and d2 > thr:
            if not force:
                return d2, False
            pp = ad.position_states  # re-acquisition, as GatedEKF
            self.P[pp, pp] += reacquire_variance(z, weighted_mean(Z, self.w.Wm, self.angle_rows), mask)
            X = self._sigma()
            Z = ad.measure(X, with_dir)
            update_from_sigma(self.x, self.P, X, Z, z, ad.R, mask, self.w.Wm, self.w.Wc,
                              ad.angle_states, self.angle_rows, 0.0)
        return d2, True

    def _estimate(self):
        X = self._sigma()
        return self.x.copy(), _tip_cov_trace(self.adapter.tips(X), self.w.Wc)


class PosePF(_PoseFilterBase):
    """Bootstrap particle filter (:mod:`.particle`) on the models' f and h.

    ``n_particles`` drawn from N(x0, P0); process noise N(0, Q) per step; systematic
    resampling when ESS < ``ess_fraction`` N, then the kernel jitter with Liu & West's
    shrinkage ``x <- a x + (1 - a) mean + h chol(C) e``, ``a = sqrt(1 - h^2)``, so the
    jitter keeps the particles' mean and covariance instead of inflating it (Musso's plain
    kernel would add h^2 C at every resampling — with h ~ 0.6 in 11-15 dimensions the
    filter would forget its own precision). Seeded by ``seed`` (``--seed``).
    """

    def __init__(self, adapter, seed=0, *, n_particles: int | None = None, ess_fraction: float = 0.5, **kw):
        super().__init__(adapter, seed, **kw)
        if n_particles is None:
            n_particles = adapter.default_particles
        if n_particles < 10:
            raise BadInputError(f"particle filter: need at least 10 particles, got {n_particles}")
        self.N = int(n_particles)
        self.ess_fraction = float(ess_fraction)
        Q = self.adapter.Q
        # a constant diagonal Q: one multiply per state instead of a matrix product
        diagonal = np.count_nonzero(Q - np.diag(np.diag(Q))) == 0
        self.Q_diag = np.sqrt(np.diag(Q)) if self.adapter.constant_q and diagonal else None
        self._Z = None
        self.h = kernel_bandwidth(self.N, self.adapter.n)
        self.resamples = 0

    def _init(self, prep):
        self.rng = np.random.default_rng(self.seed)
        n = self.adapter.n
        A = matrix_sqrt(prep.P0)
        self.X = prep.x0 + self.rng.standard_normal((self.N, n)) @ A.T
        self.logw = np.full(self.N, -math.log(self.N))

    def _wrap(self):
        wrap_columns(self.X, self.adapter.angle_states)

    def _predict(self, k):
        X = self.adapter.propagate(self.X, k)
        e = self.rng.standard_normal(X.shape)
        X += e * self.Q_diag if self.Q_diag is not None else e @ self.adapter.Q_sqrt_at(k).T
        self.X = X
        self._wrap()
        self._Z = None

    def _update_sensor(self, z, mask, thr, with_dir, force):
        # h of every particle once per step (both sensors' rows); recomputed only when
        # the particles moved (prediction, resampling)
        if self._Z is None:
            self._Z = self.adapter.measure(self.X, with_dir)
        Z = self._Z
        R = self.adapter.R
        d2 = gaussian_loglik_update(self.logw, Z, z, R, mask, thr)
        if thr > 0 and d2 > thr:
            if not force:
                return d2, False
            # re-acquisition, as GatedEKF: spread the particles' positions by the residual
            w = normalise_log_weights(self.logw)
            zhat = w @ Z
            s = math.sqrt(reacquire_variance(z, zhat, mask))
            pp = self.adapter.position_states
            self.X[:, pp] += s * self.rng.standard_normal((self.N, pp.size))
            self._Z = Z = self.adapter.measure(self.X, with_dir)
            gaussian_loglik_update(self.logw, Z, z, R, mask, 0.0)
        return d2, True

    def _resample(self, force=False):
        w = normalise_log_weights(self.logw)
        if not force and effective_sample_size(w) >= self.ess_fraction * self.N:
            return
        ad = self.adapter
        mean, C = weighted_moments(self.X, w, ad.angle_states)
        idx = systematic_resample(w, self.rng.random())
        X = self.X[idx]
        h = self.h
        a = math.sqrt(1.0 - h * h)
        D = X - mean
        D[:, ad.angle_states] = (D[:, ad.angle_states] + np.pi) % (2 * np.pi) - np.pi
        jitter = self.rng.standard_normal(X.shape) @ matrix_sqrt(C).T
        self.X = mean + a * D + h * jitter
        self._wrap()
        self.logw = np.full(self.N, -math.log(self.N))
        self.resamples += 1
        self._Z = None

    def _couple(self, k):
        # the pseudo-measurement's row (which segment leads) from the cloud's weighted mean:
        # one row for all particles, as the Gaussian filters use their mean
        w = normalise_log_weights(self.logw)
        c = self.adapter.coupling(k, weighted_mean(self.X, w, self.adapter.angle_states))
        if c is None:
            return
        G, r = c
        g = self.X @ G
        self.logw += -0.5 * g * g / r

    def _estimate(self):
        # estimate before resampling (the weighted cloud is the better description), then
        # resample for the next step when the ESS asks for it
        w = normalise_log_weights(self.logw)
        mean = weighted_mean(self.X, w, self.adapter.angle_states)
        std = _tip_cov_trace(self.adapter.tips(self.X), w)
        self._resample()
        return mean, std
