"""The four-segment needle for the sequential filters of
:mod:`needlenav.estimation.filters.sequential` (the interface: :mod:`..protocol`).

The same filter model as the registered EKF (:func:`.ekf.make_ekf`: the 15 states of
(4.33) plus the common torsion-rate state, its process model :func:`.ekf.step`, its
process noise per rear advance ``q_for``, its initialisation), with the model's kernels
``transition / transition_jacobian / measurement / measurement_jacobian`` (4.34-4.39) and
the 5-DoF axes of :mod:`..five_dof`, evaluated for many states in one compiled call.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ...data import EstimationParams, InsertionLog, PoseTrack
from ...filters.particle import matrix_sqrt
from ...filters.protocol import Prepared
from .. import five_dof as fd
from . import model as pm
from .defaults import ADVANCE_REF_MM
from .ekf import advance_noise, make_ekf, states_to_track, step

#: particles of the particle filter by default: the measurement kernel costs ~20 us per
#: state (model.segment_point), so 1000 particles would cost ~50 ms per sample
DEFAULT_PARTICLES = 400


@njit(cache=True)
def propagate_batch(X, Lnew, Lold, dlr, k, eps):
    """f (:func:`.ekf.step`) of every row of X ndarray(s, n)."""
    out = np.empty_like(X)
    for i in range(X.shape[0]):
        out[i], _ = step(X[i], Lnew, Lold, dlr, k, eps)
    return out


@njit(cache=True)
def measure_batch(X, k, eps, offsets, with_dir):
    """h of every row of X: sensor positions ndarray(s, 12), then the axes (s, 24) with_dir."""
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
def h_and_jacobian(x, k, eps, offsets, with_dir):
    """(h ndarray(m), H ndarray(m, n)) at x (15 or 16 states), m = 12 or 24 with_dir."""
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


class Pbn4Adapter:
    """The four-segment needle for the sequential filters."""

    n_seg = 4
    constant_q = False  # Q_at(k) scales with the rear's advance
    default_particles = DEFAULT_PARTICLES

    def __init__(self, params: EstimationParams, direction_std_deg: float = fd.DEFAULT_DIRECTION_STD_DEG):
        # k fixed: the UKF and PF keep [needle] k (only the EKF estimates ln k on line)
        self.cfg = make_ekf(params, estimate_k=False)
        self.params = params
        self.n = self.cfg.n_state
        self.angle_states = np.zeros(self.n, dtype=np.bool_)
        self.angle_states[[pm.ITH, pm.IPS, pm.IPHI, pm.IPHI + 1, pm.IPHI + 2, pm.IPHI + 3]] = True
        self.position_states = np.array([pm.IX, pm.IY, pm.IZ])
        self.Q = self.cfg.Q
        self.Qs, self.Qc = self.cfg.split_q()
        self.As, self.Ac = matrix_sqrt(self.Qs), matrix_sqrt(self.Qc)
        self.k, self.eps, self.offsets = self.cfg.k, self.cfg.eps, self.cfg.offsets
        self.zero_off = np.zeros((4, 3))
        self.var_u = math.radians(direction_std_deg) ** 2

    def prepare(self, log: InsertionLog) -> Prepared:
        L, dlr, z, valid = self.cfg.inputs(log)
        x0, P0, skip = self.cfg.initial(L, z, valid)
        self.L, self.dlr = L, dlr
        z, valid, self.R, with_dir = fd.append_direction_rows(log, self.cfg.M, z, valid, self.cfg.R, self.var_u)
        return Prepared(z, valid, x0, P0, with_dir, skip, L.min(axis=1))

    def start(self, row: InsertionLog) -> Prepared:
        """On line: :meth:`prepare` of the first row (a one-row log); :meth:`extend` appends
        the next rows' inputs."""
        prep = self.prepare(row)
        self._with_dir = prep.with_dir
        self.L, self.dlr = [self.L[0]], [float(self.dlr[0])]
        return prep

    def extend(self, row: InsertionLog):
        """On line: append one row's inputs (a one-row log; the same arithmetic as
        :meth:`prepare`'s over the whole log: dl_r = l_r(k) - l_r(k-1)). Returns (z ndarray(m),
        valid ndarray(m), depth) of the row."""
        L, _, z, valid = self.cfg.inputs(row)
        self.dlr.append(float(L[0].min() - self.L[-1].min()))
        self.L.append(L[0])
        if self._with_dir:
            z, valid, _, _ = fd.append_direction_rows(row, self.cfg.M, z, valid, self.cfg.R, self.var_u)
        return z[0], valid[0], float(L[0].min())

    def _scale(self, k):
        return max(self.dlr[k], 0.0) / ADVANCE_REF_MM

    def Q_at(self, k):
        """Process noise of the prediction into row k (the EKF's ``q_for``)."""
        return advance_noise(self.Qs, self.Qc, self.dlr[k])

    def Q_sqrt_at(self, k):
        # Qs and Qc act on disjoint sets of states, so their square roots add
        return self.Ac + math.sqrt(self._scale(k)) * self.As

    def sensor_rows(self, j: int, with_dir: bool) -> np.ndarray:
        return fd.sensor_rows(j, self.n_seg, with_dir)

    def F(self, x, k):
        return step(x, self.L[k], self.L[k - 1], self.dlr[k], self.k, self.eps)[1]

    def f(self, x, k):
        return step(x, self.L[k], self.L[k - 1], self.dlr[k], self.k, self.eps)[0]

    def propagate(self, X, k):
        return propagate_batch(X, self.L[k], self.L[k - 1], self.dlr[k], self.k, self.eps)

    def measure(self, X, with_dir):
        return measure_batch(X, self.k, self.eps, self.offsets, with_dir)

    def h_jac(self, x, with_dir):
        return h_and_jacobian(x, self.k, self.eps, self.offsets, with_dir)

    def tips(self, X):
        return measure_batch(X, self.k, self.eps, self.zero_off, False)

    def tip_jacobian(self, x):
        return h_and_jacobian(x, self.k, self.eps, self.zero_off, False)[1]

    def coupling(self, k, x=None):
        return None  # the follow-the-leader torsion is in the process model (the rate state)

    def to_track(self, t, xs, stds, extras) -> PoseTrack:
        return states_to_track(t, xs, self.cfg.needle, self.params.insertion_frame, stds, extras)
