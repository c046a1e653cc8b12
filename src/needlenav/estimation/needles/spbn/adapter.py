"""The two-segment needle (11 states) for the sequential filters of
:mod:`needlenav.estimation.filters.sequential` (the interface: :mod:`..protocol`).

The filter model is the registered EKF's (:class:`.ekf.SpbnEKF`: its Q, P0, R, insertion
frame, encoder inputs and initial state), so the gated EKF, UKF and PF differ from it only
in how they propagate uncertainty. The model's kernels are imported, not copied:
``transition / transition_jacobian / measurement_and_jacobian`` (4.14-4.20), the 5-DoF
axes of :mod:`..five_dof`, and the follow-the-leader coupling of :mod:`.ekf` (the rear's
roll equals the leader's roll of ``tau`` mm of cruise ago, phi_r - phi_l + tau dphi_l = 0
with std ``coupling_deg``: a linear pseudo-measurement, :meth:`SpbnAdapter.coupling`; the
leader from the sign of delta_t of the filter's current estimate, eq. 4.5).
Batch kernels evaluate many states in one compiled call.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ...data import EstimationParams, InsertionLog, PoseTrack
from ...filters.particle import matrix_sqrt
from ...filters.protocol import Prepared
from .. import five_dof as fd
from . import model as sm
from .ekf import FollowLag, SpbnEKF, coupling_lags, coupling_row

#: particles of the particle filter by default
DEFAULT_PARTICLES = 1000


@njit(cache=True)
def propagate_batch(X, ds, dd, dt, eps):
    """f of every row of X ndarray(s, 11)."""
    out = np.empty_like(X)
    for i in range(X.shape[0]):
        out[i] = sm.transition(X[i], ds, dd, dt, eps)
    return out


@njit(cache=True)
def measure_batch(X, eps, offsets, with_dir):
    """h of every row of X: sensor positions ndarray(s, 6), then the axes (s, 12) with_dir."""
    m = 12 if with_dir else 6
    out = np.empty((X.shape[0], m))
    for i in range(X.shape[0]):
        h, _ = sm.measurement_and_jacobian(X[i], eps, offsets)
        out[i, :6] = h
        if with_dir:
            out[i, 6:] = fd.spbn_directions(X[i], eps)
    return out


@njit(cache=True)
def h_and_jacobian(x, eps, offsets, with_dir):
    """(h ndarray(m), H ndarray(m, 11)) at x, m = 6 or 12 with_dir."""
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
def tips_batch(X, eps):
    """Tip positions of every row of X: ndarray(s, 6) (segment A, then B)."""
    out = np.empty((X.shape[0], 6))
    for i in range(X.shape[0]):
        pos, _ = sm.tip_poses(X[i], eps)
        for a in range(3):
            out[i, a] = pos[0, a]
            out[i, 3 + a] = pos[1, a]
    return out


class SpbnAdapter:
    """The two-segment needle (11 states) for the sequential filters."""

    n_seg = 2
    constant_q = True
    default_particles = DEFAULT_PARTICLES

    def __init__(self, params: EstimationParams, direction_std_deg: float = fd.DEFAULT_DIRECTION_STD_DEG,
                 leader: str = "state"):
        self.cfg = SpbnEKF(params, leader=leader)
        self.params = params
        self.n = sm.N_STATES
        self.angle_states = np.zeros(self.n, dtype=np.bool_)
        self.angle_states[[sm.IPSI, sm.IPHI_A, sm.IPHI_B]] = True
        self.position_states = np.array([sm.IX, sm.IY])
        self.Q = self.cfg.Q
        self.Q_sqrt = matrix_sqrt(self.Q)
        self.eps, self.offsets = self.cfg.eps, self.cfg.offsets
        self.var_u = math.radians(direction_std_deg) ** 2

    def prepare(self, log: InsertionLog) -> Prepared:
        ds, dd, dt, z, valid, x0 = self.cfg.inputs(log)
        self.ds, self.dd, self.dt = ds, dd, dt
        # the EKF's own follow-the-leader lag (in mm of cruise since its torsion derivatives
        # are per mm) and initial covariance, so the three filters share one model
        self.lead_a, self.tau = coupling_lags(log.lengths)
        P0 = self.cfg.initial_covariance(log)
        z, valid, self.R, with_dir = fd.append_direction_rows(log, self.cfg.M, z, valid, self.cfg.R, self.var_u)
        return Prepared(z, valid, x0, P0, with_dir, False, log.lengths.min(axis=1))

    def start(self, row: InsertionLog) -> Prepared:
        """On line: :meth:`prepare` of the first row (a one-row log); :meth:`extend` appends
        the next rows' inputs (the follow-the-leader lag row by row, :class:`.ekf.FollowLag`)."""
        prep = self.prepare(row)
        self._with_dir = prep.with_dir
        self._lag = FollowLag()
        self._lag.push(row.lengths[0])
        self._last = (float(row.t[0]), row.lengths[0].copy())
        self.ds, self.dd, self.dt = [0.0], [0.0], [0.0]
        self.lead_a, self.tau = [bool(self.lead_a[0])], [float(self.tau[0])]
        return prep

    def extend(self, row: InsertionLog):
        """On line: append one row's inputs (a one-row log) — the increments of
        :meth:`SpbnEKF.inputs` and the lag of :func:`.ekf.coupling_lags` for that row.
        Returns (z ndarray(m), valid ndarray(m), depth) of the row."""
        t_prev, L_prev = self._last
        L = row.lengths[0]
        self.ds.append(float(L.min() - L_prev.min()))
        self.dd.append(float((L[0] - L[1]) - (L_prev[0] - L_prev[1])))
        self.dt.append(float(row.t[0] - t_prev))
        la, tau = self._lag.push(L)
        self.lead_a.append(la)
        self.tau.append(tau)
        self._last = (float(row.t[0]), L.copy())
        _, _, _, z, valid, _ = self.cfg.inputs(row)
        if self._with_dir:
            z, valid, _, _ = fd.append_direction_rows(row, self.cfg.M, z, valid, self.cfg.R, self.var_u)
        return z[0], valid[0], float(L.min())

    def sensor_rows(self, j: int, with_dir: bool) -> np.ndarray:
        return fd.sensor_rows(j, self.n_seg, with_dir)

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
        return propagate_batch(X, self.ds[k], self.dd[k], self.dt[k], self.eps)

    def measure(self, X, with_dir):
        return measure_batch(X, self.eps, self.offsets, with_dir)

    def h_jac(self, x, with_dir):
        return h_and_jacobian(x, self.eps, self.offsets, with_dir)

    def tips(self, X):
        return tips_batch(X, self.eps)

    def coupling(self, k, x=None):
        """(G ndarray(n), variance) of the follow-the-leader pseudo-measurement G x = 0, or None.

        The leader is the EKF's rule (:class:`.ekf.SpbnEKF` ``leader``): by default the sign
        of delta_t = delta - eps psi of the current estimate ``x`` (eq. 4.5,
        :func:`.model.leads_a`); ``leader="encoder"`` (or no ``x``) the encoders' l1 >= l2."""
        r_c = self.cfg.r_c
        if not r_c > 0:
            return None
        G = np.zeros(self.n)
        if self.cfg.leader == "state" and x is not None:
            lead = bool(sm.leads_a(np.ascontiguousarray(x, dtype=float), self.eps))
        else:
            lead = bool(self.lead_a[k])
        coupling_row(G, lead, self.tau[k])
        return G, r_c

    def to_track(self, t, xs, stds, extras) -> PoseTrack:
        return sm.states_to_track(t, xs, self.eps, self.params.insertion_frame, stds, extras)
