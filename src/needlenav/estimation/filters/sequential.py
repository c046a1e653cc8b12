"""UKF, particle filter and a per-sensor-gated EKF for both needle models, on the models'
own process and measurement functions.

The models' kernels are imported, not copied: the two-segment needle's
``spbn_model.transition / transition_jacobian / measurement_and_jacobian`` (4.14-4.20) and
the four-segment needle's ``pbn4_model.transition / transition_jacobian / measurement /
measurement_jacobian`` (4.34-4.39). The filter settings (Q, P0, R, the tracker ->
insertion frame, the encoder inputs, the initial state) come from the models' EKF classes
(:class:`spbn_ekf.SpbnEKF`, :class:`pbn4_ekf.Pbn4EKF`), so the three filters differ only
in how they propagate uncertainty — which is what a comparison should vary.

Per model an *adapter* turns a log into per-row inputs and offers batch kernels over many
states at once (sigma points, particles): ``propagate(X, k)``, ``measure(X)`` (sensor
positions, then the 5-DoF directions of :mod:`five_dof` when the log has them),
``h_jac(x)`` and ``F(x, k)`` for the EKF. The two-segment adapter also carries the
follow-the-leader torsion coupling of ``SpbnEKF`` (the rear's roll equals the leader's
roll of ``tau = lead / v1`` seconds ago, phi_r - phi_l + tau dphi_l = 0 with std
``coupling_deg``): a linear pseudo-measurement, applied as an exact Kalman update in the
EKF and UKF (for a linear h the unscented and the Kalman update coincide) and as a
likelihood factor in the PF.

Measurements are processed sensor by sensor (sequential updates; exact for the block-
diagonal R, and what lets the gate reject one coil's sample and keep the other's). Each
sample is gated at ``faults.gate_threshold(dof, p_false)`` (``[filter] gate > 0`` in the
parameters fixes the threshold instead); a sensor rejected ``reacquire_after`` times in a
row has its position states freed by the size of its residual and the sample is accepted
(re-acquisition); frozen samples (:func:`faults.detect_frozen`) are dropped first; the
extra EST.csv columns are :func:`faults.confidence_columns`'s.

Filters: :class:`GatedEKF` (the EKF, sequential and gated, 5-DoF aware), :class:`PoseUKF`
(:mod:`ukf`), :class:`PosePF` (:mod:`particle_filter`; ``seed`` from ``--seed``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numba import njit

from ...errors import BadInputError
from ..data import EstimationParams, InsertionLog, PoseTrack
from ..needles import five_dof as fd
from ..needles.pbn4 import model as pm
from ..needles.spbn import model as sm
from . import monitoring as faults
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

#: particles per model: the four-segment model's measurement kernel costs ~20 us per state
#: (pbn4_model.segment_point), so 1000 particles would cost ~50 ms per sample
DEFAULT_PARTICLES = {"spbn": 1000, "pbn4": 400}


# --- batch kernels (one compiled call per step for all sigma points / particles) -------------

@njit(cache=True)
def _spbn_propagate(X, ds, dd, dt, eps):
    out = np.empty_like(X)
    for i in range(X.shape[0]):
        out[i] = sm.transition(X[i], ds, dd, dt, eps)
    return out


@njit(cache=True)
def _spbn_measure(X, eps, offsets, with_dir):
    m = 12 if with_dir else 6
    out = np.empty((X.shape[0], m))
    for i in range(X.shape[0]):
        h, _ = sm.measurement_and_jacobian(X[i], eps, offsets)
        out[i, :6] = h
        if with_dir:
            out[i, 6:] = fd.spbn_directions(X[i], eps)
    return out


@njit(cache=True)
def _spbn_h_jac(x, eps, offsets, with_dir):
    h, H = sm.measurement_and_jacobian(x, eps, offsets)
    if not with_dir:
        return h, H
    u, J = fd.spbn_directions_and_jacobian(x, eps)
    hh = np.empty(12)
    HH = np.empty((12, sm.N_STATES))
    hh[:6], hh[6:] = h, u
    HH[:6], HH[6:] = H, J
    return hh, HH


@njit(cache=True)
def _pbn4_step(x, Lnew, Lold, dlr, k, eps):
    """(f(x), F) of the four-segment filter: the model's transition (4.36)-(4.37) on the 15
    states and, when x has a 16th (the common torsion rate omega of ``pbn4_ekf``), its
    follow-the-leader term phi_i += omega (l_i(k+1) - l_i(k))."""
    n = x.shape[0]
    N = pm.N_STATE
    xn = np.empty(n)
    F = np.eye(n)
    xn[:N] = pm.transition(x[:N], Lnew, dlr, k, eps)
    F[:N, :N] = pm.transition_jacobian(x[:N], dlr, k, eps)
    if n > N:
        for i in range(pm.N_SEG):
            dli = Lnew[i] - Lold[i]
            xn[pm.IPHI + i] += x[N] * dli
            F[pm.IPHI + i, N] = dli
        xn[N] = x[N]
    return xn, F


@njit(cache=True)
def _pbn4_propagate(X, Lnew, Lold, dlr, k, eps):
    out = np.empty_like(X)
    for i in range(X.shape[0]):
        out[i], _ = _pbn4_step(X[i], Lnew, Lold, dlr, k, eps)
    return out


@njit(cache=True)
def _pbn4_measure(X, k, eps, offsets, with_dir):
    m = 24 if with_dir else 12
    N = pm.N_STATE
    out = np.empty((X.shape[0], m))
    for i in range(X.shape[0]):
        x = X[i, :N].copy()
        out[i, :12] = pm.measurement(x, k, eps, offsets)
        if with_dir:
            out[i, 12:] = fd.pbn4_directions(x, k, eps)
    return out


@njit(cache=True)
def _pbn4_h_jac(x, k, eps, offsets, with_dir):
    N = pm.N_STATE
    x15 = x[:N].copy()
    h, H15 = pm.measurement_jacobian(x15, k, eps, offsets)
    m = 24 if with_dir else 12
    hh = np.empty(m)
    HH = np.zeros((m, x.shape[0]))
    hh[:12] = h
    HH[:12, :N] = H15
    if with_dir:
        u, J = fd.pbn4_directions_and_jacobian(x15, k, eps)
        hh[12:] = u
        HH[12:, :N] = J
    return hh, HH


@njit(cache=True)
def _spbn_tips(X, eps):
    out = np.empty((X.shape[0], 6))
    for i in range(X.shape[0]):
        pos, _ = sm.tip_poses(X[i], eps)
        for a in range(3):
            out[i, a] = pos[0, a]
            out[i, 3 + a] = pos[1, a]
    return out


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


# --- adapters ----------------------------------------------------------------------------

@dataclass
class _Prepared:
    """Per-log arrays: z ndarray(T, m), valid ndarray(T, m) bool, x0, P0, frozen ndarray(T, N)."""

    z: np.ndarray
    valid: np.ndarray
    x0: np.ndarray
    P0: np.ndarray
    with_dir: bool
    frozen: np.ndarray
    skip_first: bool
    depth: np.ndarray


def _with_directions(log: InsertionLog, Rm: np.ndarray, z, valid, R_pos, var_u):
    """Append the 5-DoF axis rows (when the log has them) to the position measurements.

    Returns (z, valid, R, with_dir): R is block diagonal, ``R_pos`` for the positions and
    ``var_u`` for each axis component.
    """
    zd, vd = _directions_ins(log, Rm)
    n_pos = z.shape[1]
    if zd is not None:
        z = np.concatenate([z, zd], axis=1)
        valid = np.concatenate([valid, vd], axis=1)
    m = z.shape[1]
    R = np.zeros((m, m))
    R[:n_pos, :n_pos] = R_pos
    R[n_pos:, n_pos:] = var_u * np.eye(m - n_pos)
    return np.ascontiguousarray(z), np.ascontiguousarray(valid), R, zd is not None


def _directions_ins(log: InsertionLog, Rm: np.ndarray):
    """(z_dir ndarray(T, N*3) insertion frame, valid ndarray(T, N*3)) or (None, None)."""
    if log.directions is None:
        return None, None
    d = log.directions
    dv = ~np.isnan(d).any(axis=2) & log.valid
    u = np.einsum("ij,tnj->tni", Rm, np.where(dv[..., None], d, 0.0))
    return u.reshape(len(log), -1), np.repeat(dv, 3, axis=1)


class SpbnAdapter:
    """The two-segment needle (11 states) for the generic filter loops."""

    n_seg = 2

    def __init__(self, params: EstimationParams, direction_std_deg: float = fd.DEFAULT_DIRECTION_STD_DEG):
        from ..needles.spbn.ekf import SpbnEKF

        self.cfg = SpbnEKF(params)
        self.params = params
        self.n = sm.N_STATES
        self.angle_states = np.zeros(self.n, dtype=np.bool_)
        self.angle_states[[sm.IPSI, sm.IPHI_A, sm.IPHI_B]] = True
        self.position_states = np.array([sm.IX, sm.IY])
        self.Q = self.cfg.Q
        self.Q_sqrt = matrix_sqrt(self.Q)
        self.eps, self.offsets = self.cfg.eps, self.cfg.offsets
        self.zero_off = np.zeros((2, 3))
        self.var_u = math.radians(direction_std_deg) ** 2

    def prepare(self, log: InsertionLog) -> _Prepared:
        from ..needles.spbn.ekf import follow_lag

        ds, dd, dt, z, valid, x0 = self.cfg.inputs(log)
        self.ds, self.dd, self.dt = ds, dd, dt
        L = log.lengths
        self.lead_a = L[:, 0] >= L[:, 1]
        self.depth_r, self.depth_l = L.min(axis=1), L.max(axis=1)
        # the EKF's own follow-the-leader lag (in mm of cruise since its torsion derivatives
        # are per mm) and initial covariance, so the three filters share one model
        self.tau = np.minimum(follow_lag(L.min(axis=1), L), 60.0)
        P0 = (self.cfg.initial_covariance(log) if hasattr(self.cfg, "initial_covariance")
              else self.cfg.P0.copy())
        z, valid, self.R, with_dir = _with_directions(log, self.cfg.Rm, z, valid, self.cfg.R, self.var_u)
        return _Prepared(z, valid, x0, P0, with_dir, np.zeros(L.shape, dtype=bool), False, self.depth_r)

    def sensor_rows(self, j: int, with_dir: bool) -> np.ndarray:
        rows = [3 * j, 3 * j + 1, 3 * j + 2]
        if with_dir:
            rows += [6 + 3 * j, 7 + 3 * j, 8 + 3 * j]
        return np.array(rows)

    def Q_at(self, k):
        return self.Q

    def Q_sqrt_at(self, k):
        return self.Q_sqrt

    def tip_jacobian(self, x):
        return sm.tip_position_jacobian(x, self.eps)

    def F(self, x, k):
        return sm.transition_jacobian(x, self.ds[k], self.dd[k], self.dt[k], self.eps)

    def f(self, x, k):
        return sm.transition(x, self.ds[k], self.dd[k], self.dt[k], self.eps)

    def propagate(self, X, k):
        return _spbn_propagate(X, self.ds[k], self.dd[k], self.dt[k], self.eps)

    def measure(self, X, with_dir):
        return _spbn_measure(X, self.eps, self.offsets, with_dir)

    def h_jac(self, x, with_dir):
        return _spbn_h_jac(x, self.eps, self.offsets, with_dir)

    def tips(self, X):
        return _spbn_tips(X, self.eps)

    def coupling(self, k):
        """(G ndarray(n), variance) of the follow-the-leader pseudo-measurement G x = 0, or None."""
        r_c = self.cfg.r_c
        if not r_c > 0:
            return None
        il = sm.IPHI_A if self.lead_a[k] else sm.IPHI_B
        ir = sm.IPHI_B if self.lead_a[k] else sm.IPHI_A
        G = np.zeros(self.n)
        G[ir], G[il] = 1.0, -1.0
        G[il + 1] = self.tau[k]
        return G, r_c

    def to_track(self, t, xs, stds, extras) -> PoseTrack:
        from ..needles.spbn.ekf import states_to_track

        return states_to_track(t, xs, self.eps, self.params.insertion_frame, stds, extras)


class Pbn4Adapter:
    """The four-segment needle for the generic filter loops: the same filter model as the
    registered EKF (``pbn4_ekf.make_ekf``: the 15 states of (4.33) plus, when it has one,
    the common torsion-rate state; its process noise per rear advance, ``q_for``)."""

    n_seg = 4

    def __init__(self, params: EstimationParams, direction_std_deg: float = fd.DEFAULT_DIRECTION_STD_DEG):
        from ..needles.pbn4 import ekf as pbn4_ekf

        self.cfg = pbn4_ekf.make_ekf(params) if hasattr(pbn4_ekf, "make_ekf") else pbn4_ekf.Pbn4EKF(params)
        self.params = params
        self.n = int(getattr(self.cfg, "n_state", pm.N_STATE))
        self.angle_states = np.zeros(self.n, dtype=np.bool_)
        self.angle_states[[pm.ITH, pm.IPS, pm.IPHI, pm.IPHI + 1, pm.IPHI + 2, pm.IPHI + 3]] = True
        self.position_states = np.array([pm.IX, pm.IY, pm.IZ])
        self.Q = self.cfg.Q
        if hasattr(self.cfg, "split_q"):
            self.Qs, self.Qc = self.cfg.split_q()
        else:
            self.Qs, self.Qc = np.zeros_like(self.Q), self.Q
        self.q_ref = float(getattr(pbn4_ekf, "ADVANCE_REF_MM", 0.1))
        self.As, self.Ac = matrix_sqrt(self.Qs), matrix_sqrt(self.Qc)
        self.k, self.eps, self.offsets = self.cfg.k, self.cfg.eps, self.cfg.offsets
        self.zero_off = np.zeros((4, 3))
        self.var_u = math.radians(direction_std_deg) ** 2

    def prepare(self, log: InsertionLog) -> _Prepared:
        L, dlr, z, valid = self.cfg.inputs(log)
        x0, P0, skip = self.cfg.initial(L, z, valid)
        self.L, self.dlr = L, dlr
        z, valid, self.R, with_dir = _with_directions(log, self.cfg.Rm, z, valid, self.cfg.R, self.var_u)
        return _Prepared(z, valid, x0, P0, with_dir,
                         np.zeros(L.shape, dtype=bool), skip, L.min(axis=1))

    def _scale(self, k):
        return max(self.dlr[k], 0.0) / self.q_ref

    def Q_at(self, k):
        """Process noise of the prediction into row k (the EKF's ``q_for``)."""
        return self.Qc + self._scale(k) * self.Qs

    def Q_sqrt_at(self, k):
        # Qs and Qc act on disjoint sets of states, so their square roots add
        return self.Ac + math.sqrt(self._scale(k)) * self.As

    def sensor_rows(self, j: int, with_dir: bool) -> np.ndarray:
        rows = [3 * j, 3 * j + 1, 3 * j + 2]
        if with_dir:
            rows += [12 + 3 * j, 13 + 3 * j, 14 + 3 * j]
        return np.array(rows)

    def F(self, x, k):
        return _pbn4_step(x, self.L[k], self.L[k - 1], self.dlr[k], self.k, self.eps)[1]

    def f(self, x, k):
        return _pbn4_step(x, self.L[k], self.L[k - 1], self.dlr[k], self.k, self.eps)[0]

    def propagate(self, X, k):
        return _pbn4_propagate(X, self.L[k], self.L[k - 1], self.dlr[k], self.k, self.eps)

    def measure(self, X, with_dir):
        return _pbn4_measure(X, self.k, self.eps, self.offsets, with_dir)

    def h_jac(self, x, with_dir):
        return _pbn4_h_jac(x, self.k, self.eps, self.offsets, with_dir)

    def tips(self, X):
        return _pbn4_measure(X, self.k, self.eps, self.zero_off, False)

    def tip_jacobian(self, x):
        return _pbn4_h_jac(x, self.k, self.eps, self.zero_off, False)[1]

    def coupling(self, k):
        return None

    def to_track(self, t, xs, stds, extras) -> PoseTrack:
        from ..needles.pbn4.ekf import states_to_track

        return states_to_track(t, xs, self.cfg.needle, self.params.insertion_frame, stds, extras)


ADAPTERS = {"spbn": SpbnAdapter, "pbn4": Pbn4Adapter}


def make_adapter(params: EstimationParams, **kw):
    if params.model not in ADAPTERS:
        raise BadInputError(f"{params.source}: no pose filter adapter for model {params.model!r}")
    return ADAPTERS[params.model](params, **kw)


def reacquire_variance(z, h, mask, n_pos_rows: int = 3) -> float:
    """Variance per position state that makes a rejected sample's position residual
    plausible again: the mean square of its position rows' residuals (mm^2)."""
    r = (z - h)[mask]
    r = r[:n_pos_rows]
    return float(np.mean(r * r)) if r.size else 0.0


# --- the shared run loop -----------------------------------------------------------------

class _PoseFilterBase:
    """Common run loop: frozen-sample removal, per-sensor gated updates with re-acquisition,
    confidence columns. Subclasses implement ``_init``, ``_predict``, ``_update_sensor``
    (returns d2 and whether accepted), ``_couple`` and ``_estimate`` (state, tip stds)."""

    name = "base"

    def __init__(self, params: EstimationParams, seed: int = 0, *, p_false: float = faults.DEFAULT_P_FALSE,
                 monitor: faults.MonitorParams = faults.MonitorParams(), use_directions: bool = True,
                 direction_std_deg: float = fd.DEFAULT_DIRECTION_STD_DEG):
        self.params = params
        self.seed = seed
        self.adapter = make_adapter(params, direction_std_deg=direction_std_deg)
        self.monitor = monitor
        self.p_false = float(p_false)
        self.use_directions = bool(use_directions)
        self.steps_per_s = float("nan")

    def _threshold(self, dof: int) -> float:
        if self.params.gate > 0:
            return float(self.params.gate)
        return faults.gate_threshold(dof, self.p_false)

    def run_states(self, log: InsertionLog):
        """(states ndarray(T, n), tip std ndarray(T, N), extras dict) — insertion frame."""
        from dataclasses import replace

        frozen = faults.detect_frozen(log)
        if frozen.any():
            log = faults.drop_samples(log, frozen)
        if not self.use_directions and log.directions is not None:
            log = replace(log, directions=None)
        ad = self.adapter
        prep = ad.prepare(log)
        T, N = len(log), ad.n_seg
        rows = [ad.sensor_rows(j, prep.with_dir) for j in range(N)]
        thr = {}
        xs = np.empty((T, ad.n))
        stds = np.empty((T, N))
        d2 = np.zeros((T, N))
        dof = np.zeros((T, N), dtype=int)
        acc = np.zeros((T, N), dtype=bool)
        run = np.zeros(N, dtype=int)
        t0 = time.perf_counter()
        self._init(prep)
        mask = np.zeros(prep.z.shape[1], dtype=np.bool_)
        for k in range(T):
            if k > 0:
                self._predict(k)
            if not (k == 0 and prep.skip_first):
                for j in range(N):
                    mask[:] = False
                    r = rows[j]
                    mask[r] = prep.valid[k, r]
                    m = int(mask.sum())
                    if m == 0:
                        continue
                    if m not in thr:
                        thr[m] = self._threshold(m)
                    force = run[j] + 1 >= self.monitor.reacquire_after
                    dk, ok = self._update_sensor(prep.z[k], mask, thr[m], prep.with_dir, force)
                    d2[k, j], dof[k, j], acc[k, j] = dk, m, ok
                    run[j] = 0 if ok else run[j] + 1
            self._couple(k)
            xs[k], stds[k] = self._estimate()
        self.steps_per_s = T / max(time.perf_counter() - t0, 1e-12)
        extras = faults.confidence_columns(prep.depth, d2, dof, acc, stds, frozen, self.monitor)
        return xs, stds, extras

    def run(self, log: InsertionLog) -> PoseTrack:
        xs, stds, extras = self.run_states(log)
        return self.adapter.to_track(log.t, xs, stds, extras)


class GatedEKF(_PoseFilterBase):
    """The models' EKF (same f, F, h, H, Q, R) with sequential per-sensor gated Joseph
    updates (``kalman.update_step``), re-acquisition and the 5-DoF directions."""

    name = "ekf"

    def _init(self, prep):
        self.prep = prep
        self.x = prep.x0.copy()
        self.P = prep.P0.copy()
        self.angle_rows = np.zeros(prep.z.shape[1], dtype=np.bool_)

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

    def _couple(self, k):
        c = self.adapter.coupling(k)
        if c is None:
            return
        G, r = c
        update_step(self.x, self.P, np.zeros(1), np.array([G @ self.x]), G[None, :],
                    np.array([[r]]), np.ones(1, dtype=np.bool_), np.zeros(1, dtype=np.bool_), 0.0)

    def _estimate(self):
        ad = self.adapter
        J = ad.tip_jacobian(self.x)  # h with zero sensor offsets
        C = J @ self.P @ J.T
        d = np.diag(C).reshape(ad.n_seg, 3).sum(axis=1)
        return self.x.copy(), np.sqrt(np.maximum(d, 0.0))


class PoseUKF(_PoseFilterBase):
    """Unscented Kalman filter (:mod:`ukf`) on the models' f and h; ``alpha``, ``beta``,
    ``kappa`` as in :func:`ukf.sigma_weights`."""

    name = "ukf"

    def __init__(self, params, seed=0, *, alpha=1.0, beta=2.0, kappa=0.0, **kw):
        super().__init__(params, seed, **kw)
        self.w = sigma_weights(self.adapter.n, alpha, beta, kappa)
        self.repairs = 0

    def _sigma(self):
        X, rep = sigma_points(self.x, self.P, self.w.c, self.adapter.angle_states)
        self.repairs += int(rep)
        return X

    def _init(self, prep):
        self.x = prep.x0.copy()
        self.P = prep.P0.copy()
        self.angle_rows = np.zeros(prep.z.shape[1], dtype=np.bool_)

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

    def _couple(self, k):
        c = self.adapter.coupling(k)
        if c is None:
            return
        G, r = c  # linear: the unscented update equals the Kalman one
        update_step(self.x, self.P, np.zeros(1), np.array([G @ self.x]), G[None, :],
                    np.array([[r]]), np.ones(1, dtype=np.bool_), np.zeros(1, dtype=np.bool_), 0.0)

    def _estimate(self):
        X = self._sigma()
        return self.x.copy(), _tip_cov_trace(self.adapter.tips(X), self.w.Wc)


class PosePF(_PoseFilterBase):
    """Bootstrap particle filter (:mod:`particle_filter`) on the models' f and h.

    ``n_particles`` drawn from N(x0, P0); process noise N(0, Q) per step; systematic
    resampling when ESS < ``ess_fraction`` N, then the kernel jitter with Liu & West's
    shrinkage ``x <- a x + (1 - a) mean + h chol(C) e``, ``a = sqrt(1 - h^2)``, so the
    jitter keeps the particles' mean and covariance instead of inflating it (Musso's plain
    kernel would add h^2 C at every resampling — with h ~ 0.6 in 11-15 dimensions the
    filter would forget its own precision). Seeded by ``seed`` (``--seed``).
    """

    name = "pf"

    def __init__(self, params, seed=0, *, n_particles: int | None = None, ess_fraction: float = 0.5, **kw):
        super().__init__(params, seed, **kw)
        if n_particles is None:
            n_particles = DEFAULT_PARTICLES.get(params.model, 1000)
        if n_particles < 10:
            raise BadInputError(f"particle filter: need at least 10 particles, got {n_particles}")
        self.N = int(n_particles)
        self.ess_fraction = float(ess_fraction)
        Q = self.adapter.Q
        # a constant diagonal Q: one multiply per state instead of a matrix product
        constant = isinstance(self.adapter, SpbnAdapter)
        self.Q_diag = (np.sqrt(np.diag(Q)) if constant and np.count_nonzero(Q - np.diag(np.diag(Q))) == 0
                       else None)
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
        c = self.adapter.coupling(k)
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


def make_pose_filter(params: EstimationParams, kind: str, seed: int = 0, **kw):
    """``GatedEKF`` / ``PoseUKF`` / ``PosePF`` for ``kind`` in {"ekf", "ukf", "pf"}."""
    classes = {"ekf": GatedEKF, "ukf": PoseUKF, "pf": PosePF}
    if kind not in classes:
        raise BadInputError(f"pose filter: unknown kind {kind!r} (known: {', '.join(classes)})")
    return classes[kind](params, seed, **kw)


class DirectionAwareEKF:
    """The model's own EKF (its registered fast loop) for position-only logs; the gated,
    5-DoF-aware :class:`GatedEKF` on the same model when the log has sensor directions.
    Both outputs carry the confidence columns of :mod:`faults`."""

    def __init__(self, inner, params: EstimationParams, seed: int = 0):
        self.inner = faults.MonitoredFilter(inner, gate=params.gate)
        self.params = params
        self.seed = seed

    def __getattr__(self, name):
        if name == "inner":  # not set yet (e.g. while unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.inner, name)

    def run(self, log: InsertionLog) -> PoseTrack:
        if log.directions is not None and np.isfinite(log.directions).any():
            filt = GatedEKF(self.params, self.seed)
            track = filt.run(log)
        else:
            filt = self.inner
            track = filt.run(log)
        self.steps_per_s = filt.steps_per_s
        return track
