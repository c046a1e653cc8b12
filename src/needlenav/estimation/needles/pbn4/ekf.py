"""The 15-state EKF of the four-segment PBN (thesis §4.2.2, eqs. 4.33-4.39), with a roll fix.

Filter (model in :mod:`needlenav.estimation.needles.pbn4.model`):

* state (4.33) x = [x, y, z, theta, psi, phi_1..4, delta_V, delta_H, delta_t1..4];
* prediction (4.34)-(4.37) with the inputs of each row (4.35): v1 dt = l_r(k+1) - l_r(k),
  l_1..l_4 and l_r = min_i l_i — the encoders' lengths, not differences of velocities,
  so an irregular ``t`` changes nothing; analytic F (``transition_jacobian``);
* update (4.38)-(4.39) with the four sensor positions mapped into the insertion frame
  (z_ins = M z_tracker; R_ins = Rm R Rm^T for a per-axis ``Qm_mm2``), analytic H; a missing
  sensor drops its three rows (``kalman.update_step``), a row with no sensor is a
  prediction only; estimates are mapped back (p_tr = M^-1 p_ins, R_tr = Rm^T R_ins).

Why roll converges slowly, and the fix (details and numbers in docs/estimation_pbn4.md,
analysis code in :mod:`needlenav.bench.estimation.observability`)
---------------------------------------------------------------------------------------
Roll enters h only through ``R_x(phi_i)``: d q_i / d phi_i = e_x x q_i, whose size is the
sensor's distance rho_i from the insertion axis. Two things make rho_i:

1. the sensor's lumen offset in its tip frame (0.6 mm) — present from the first sample,
   but weak: one sensor at sigma = 0.14 mm pins its roll to ~sigma/rho = 13 deg;
2. the needle's own lateral excursion from the axis (mm to cm after steering) — strong,
   but only usable when the filter trusts the kinematics enough that it cannot explain a
   sideways sensor displacement by moving y, z, theta, psi instead. With the thesis's
   uniform Qp = 1e-2 (in gel) every position state random-walks by 0.1 mm per sample and
   soaks up that signal: roll is then informed by (1) alone, slowly, and the four rolls
   are estimated independently although they start equal.

Fix, in four parts, each derived from that analysis (none fitted to a test insertion):

* **Process noise per state from the physics** (:data:`.defaults.DEFAULT_QP`): the kinematics are
  driven by the encoders, so position and heading get only what the Euler discretisation
  and a 10 % error of k need; the torsion random walk about twice the largest torsion
  change per sample that the torsion law (4.41) allows (0.055 deg per 0.1 mm).
* **A common-mode roll prior and process noise** (``common_prior=True``): the four
  segments' rolls are one twist of one needle plus small differences — the initial twist
  is the base's, and follow-the-leader hands each increment to every segment —
  so P0_phi = var_c 1 1^T + var_d I and 90 % of the torsion random walk is common
  (:data:`.defaults.COMMON_FRACTION`). All four sensors then inform the common twist together
  (four times the information of one).
* **A torsion-rate state** (``torsion_rate=True``; :func:`make_ekf`, the ``estimate``
  default): omega, rad per mm of depth, common to the segments; segment i twists by
  omega times its *own* advance (follow-the-leader: phi_i = Phi(l_i), so a segment pushed
  ahead twists faster). A random walk on the angle cannot follow a sustained twist ramp
  without lag unless its noise is large; the rate state follows it at small noise
  (the filter's process model with it: :func:`step`, shared with :mod:`.adapter`).
* **Initial roll from the first sample** (``roll_init=True``): at the first row the needle
  is straight at the origin (CONTRACTS §4), so each sensor's position rotated about x
  against its nominal lumen position is a direct measurement of the twist; the four are
  combined into one common twist by a least-squares rotation about x (2-D Procrustes),
  with variance Qm / sum(rho_i^2). The given ``initial_roll_deg`` is then only a fallback
  (no sensor in the first row), and the first row's update is not repeated (its
  information is already in the prior). With the wide default P0 (45 deg) the first EKF
  update already does this, so its measured effect is nil (docs/estimation_pbn4.md); it
  keeps the start independent of a badly chosen P0 or initial roll.

Steering coefficient on line (``estimate_k=True``; ``needlenav estimate --filter ekf``)
-----------------------------------------------------------------------------------------
As thesis (4.13) carries k1 in the sPBN's state, the four-segment filter carries ln k as
its last state, a random walk (per 0.1 mm of the rear's advance, like the pose's noise:
:data:`.defaults.LOGK_QP`, prior :data:`.defaults.LOGK_P0` around ``[needle] k``). ln k, not
k: k stays positive, and the Jacobians need no division by k — q depends on k only through
kappa_V = k (delta_V - eps theta), kappa_H = k (delta_H - eps psi), so
d q / d ln k = H_dV (delta_V - eps theta) + H_dH (delta_H - eps psi) (:func:`k_columns`), and
d theta' / d ln k = kappa_V dl_r, d psi' / d ln k = kappa_H dl_r (:func:`step_full`). k is
observable only while the needle steers (an offset delta != 0); with the segments flush it
random-walks and its variance grows. With k fixed, a truth steering ×2 (the bench's mismatch
table) left roll p95 at 19.5 deg and E_t 0.19 mm on the helix; with ln k estimated, 2.5 deg
and 0.021 mm, and no change without mismatch (docs/estimation_online.md). The extra EST.csv
column ``k_per_mm2`` is exp(ln k). ``--filter ekf-fixed-k`` is the filter with k fixed.
The UKF/PF/gated adapters keep k fixed (:mod:`.adapter`).

``Pbn4EKF(params, roll_init=False, common_prior=False)`` with a scalar ``Qp`` is the
thesis's filter as written; :func:`make_thesis_ekf` (``--filter ekf-thesis``) sets it up with
the thesis's own values (§4.3.2: Qp = 1e-2, Qm = 1 mm^2), the baseline of the benchmark.

Speed: the whole loop is one numba-compiled function on the compiled steps of
:mod:`needlenav.estimation.filters.kalman`; :func:`run_reference` runs the same model through the
readable :class:`~needlenav.estimation.filters.kalman.ExtendedKalmanFilter` (tests compare them).

``needlenav estimate --filter ekf`` is :func:`make_monitored_ekf`: :func:`make_ekf`'s filter on
the sensor positions (5-DoF axes in the log are not used) with the confidence columns of
:mod:`needlenav.estimation.filters.monitoring`.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numba import njit

from ....errors import BadInputError
from ....geometry.frames import apply_inverse_transform, apply_transform, rotate_frames_inverse
from ....geometry.rotations import rotation_to_quaternion
from ...data import EstimationParams, InsertionLog, PoseTrack
from ...filters.kalman import ExtendedKalmanFilter, predict_step, update_step
from ...filters.monitoring import MonitoredFilter
from . import model as pm
from .defaults import (
    ADVANCE_REF_MM,
    COMMON_FRACTION,
    DEFAULT_P0,
    DEFAULT_QM_MM2,
    DEFAULT_QP,
    DIFFERENTIAL_ROLL_STD,
    LOGK_P0,
    LOGK_QP,
    RATE_P0,
    RATE_QP,
    SCALED_STATES,
    THESIS_QM_MM2,
    THESIS_QP,
)


@njit(cache=True)
def step_full(x, l_new, l_old, dl_r, k, eps, irate, ik):
    """(f(x), F) of the filter's process model over one row, for any of its state layouts.

    The transition (4.36)-(4.37) of the 15 states with the steering coefficient ``k``; when
    ``irate >= 0`` the common torsion rate omega = x[irate] and follow-the-leader:
    phi_i = Phi(l_i), so segment i twists by omega times its *own* advance,
    phi_i += omega (l_i(k+1) - l_i(k)) (a segment pushed ahead twists faster), omega a random
    walk; when ``ik >= 0`` the state x[ik] = ln k (k estimated on line, a random walk) and
    ``k`` must be exp(x[ik]): then d theta'/d ln k = kappa_V dl_r and d psi'/d ln k =
    kappa_H dl_r (theta' = theta + k (delta_V - eps theta) dl_r, 4.24), the only rows of
    f that depend on k. l_new, l_old ndarray(4) the encoder lengths of rows k+1 and k."""
    n = x.shape[0]
    N = pm.N_STATE
    xn = np.empty(n)
    F = np.eye(n)
    xn[:N] = pm.transition(x[:N], l_new, dl_r, k, eps)
    F[:N, :N] = pm.transition_jacobian(x[:N], dl_r, k, eps)
    if irate >= 0:
        for i in range(pm.N_SEG):
            dli = l_new[i] - l_old[i]
            xn[pm.IPHI + i] += x[irate] * dli
            F[pm.IPHI + i, irate] = dli
        xn[irate] = x[irate]
    if ik >= 0:
        kv, kh = pm.curvatures(x[pm.IDV], x[pm.IDH], x[pm.ITH], x[pm.IPS], k, eps)
        F[pm.ITH, ik] = kv * dl_r
        F[pm.IPS, ik] = kh * dl_r
        xn[ik] = x[ik]
    return xn, F


@njit(cache=True)
def step(x, l_new, l_old, dl_r, k, eps):
    """(f(x), F) of the 15-state filter, or of the 16-state one with the common torsion
    rate omega appended (:func:`step_full` with k fixed)."""
    return step_full(x, l_new, l_old, dl_r, k, eps, pm.N_STATE if x.shape[0] > pm.N_STATE else -1, -1)


@njit(cache=True)
def k_columns(x, eps, H, G, ik):
    """Fill column ``ik`` (the state ln k) of the sensor Jacobian H and the tip Jacobian G
    ndarray(12, n) from their delta_V, delta_H columns: q depends on k only through
    kappa_V = k (delta_V - eps theta) and kappa_H = k (delta_H - eps psi), and
    dq/d delta_V = k dq/d kappa_V, so dq/d ln k = k (dq/dkappa_V (delta_V - eps theta) +
    dq/dkappa_H (delta_H - eps psi)) = H_dV (delta_V - eps theta) + H_dH (delta_H - eps psi)
    (no division by k)."""
    av = x[pm.IDV] - eps * x[pm.ITH]
    ah = x[pm.IDH] - eps * x[pm.IPS]
    for r in range(pm.N_MEAS):
        H[r, ik] = H[r, pm.IDV] * av + H[r, pm.IDH] * ah
        G[r, ik] = G[r, pm.IDV] * av + G[r, pm.IDH] * ah


def advance_noise(Qs: np.ndarray, Qc: np.ndarray, dl_r: float) -> np.ndarray:
    """Q of one prediction over a rear advance ``dl_r`` mm: ``Qc + max(dl_r, 0) / ADVANCE_REF_MM
    Qs`` (``Qs``, ``Qc`` from :meth:`Pbn4EKF.split_q`; see DEFAULT_QP). :func:`_run` computes
    the same inside its compiled loop."""
    return Qc + max(dl_r, 0.0) / ADVANCE_REF_MM * Qs


@njit(cache=True)
def filter_row(first, x, P, Q, Qs, Qc, R, dl_r, l_new, l_old, z, valid, k, eps, offsets, gate, skip_update,
               irate, ik, H, G, angle_rows, std_out):
    """One row of the filter, in place on x ndarray(n), P ndarray(n, n): unless ``first``, the
    prediction over the rear advance ``dl_r`` with Q = Qc + max(dl_r, 0) / ADVANCE_REF_MM Qs
    (:func:`advance_noise`, written into the scratch ``Q``); then, unless ``skip_update``, the
    update with the row's z ndarray(12), valid ndarray(12). Returns the update's d2 (0 when
    skipped). ``std_out[i]`` = sqrt(trace(G_i P G_i^T)) with the tip Jacobian G_i evaluated
    with H at the predicted state (they differ from the posterior's by the size of one update,
    far below the reported precision). ``irate``/``ik``: the torsion-rate and ln k states
    (-1 = absent; :func:`step_full`); with ln k, h and f use k = exp(x[ik]) — its prior value
    in the prediction, the predicted one in the update. ``H``, ``G`` ndarray(12, n) scratch.
    This is the filter: :func:`_run` (batch) and :class:`Pbn4Online` (on line) both call it."""
    n = x.shape[0]
    N = pm.N_STATE
    kk = math.exp(x[ik]) if ik >= 0 else k
    if not first:
        xn, F = step_full(x, l_new, l_old, dl_r, kk, eps, irate, ik)
        # process noise per 0.1 mm of the rear's advance (advance_noise, compiled)
        scale = max(dl_r, 0.0) / ADVANCE_REF_MM
        for a in range(n):
            for b in range(n):
                Q[a, b] = Qc[a, b] + scale * Qs[a, b]
        predict_step(x, P, xn, F, Q)
        if ik >= 0:
            kk = math.exp(x[ik])
    hx = pm.measurement_and_tip_jacobians(x[:N], kk, eps, offsets, H, G)
    if ik >= 0:
        k_columns(x, eps, H, G, ik)
    d2 = 0.0
    if not skip_update:
        d2 = update_step(x, P, z, hx, H, R, valid, angle_rows, gate)
    for i in range(pm.N_SEG):
        tr = 0.0
        for a in range(3):
            r = 3 * i + a
            for b in range(n):
                gb = G[r, b]
                if gb != 0.0:
                    acc = 0.0
                    for c in range(n):
                        acc += P[b, c] * G[r, c]
                    tr += gb * acc
        std_out[i] = math.sqrt(max(tr, 0.0))
    return d2


@njit(cache=True)
def _run(x0, P0, Qs, Qc, R, dlr, Lnew, z, valid, k, eps, offsets, gate, skip_first, irate, ik, xs, stds, d2s):
    """The batch filter: :func:`filter_row` over every row of the log (one compiled loop)."""
    T = z.shape[0]
    n = x0.shape[0]
    Q = Qc.copy()
    x = x0.copy()
    P = P0.copy()
    angle_rows = np.zeros(pm.N_MEAS, dtype=np.bool_)
    H = np.zeros((pm.N_MEAS, n))
    G = np.zeros((pm.N_MEAS, n))
    std = np.zeros(pm.N_SEG)
    for t in range(T):
        tp = t - 1 if t > 0 else 0
        d2s[t] = filter_row(t == 0, x, P, Q, Qs, Qc, R, dlr[t], Lnew[t], Lnew[tp], z[t], valid[t], k, eps,
                            offsets, gate, t == 0 and skip_first, irate, ik, H, G, angle_rows, std)
        for j in range(n):
            xs[t, j] = x[j]
        for i in range(pm.N_SEG):
            stds[t, i] = std[i]
    return x


def common_roll_fit(z_ins: np.ndarray, valid: np.ndarray, x0: np.ndarray, k: float, eps: float,
                    offsets: np.ndarray) -> tuple[float, float] | None:
    """Least-squares common twist about the insertion axis from one sample.

    z_ins ndarray(4, 3) sensor positions (insertion frame), valid ndarray(4) bool, x0 the
    untwisted 15-state. Minimises sum_i |z_i - R_x(phi) q_i(x0)|^2 over phi (rotation about
    x: a 2-D Procrustes in the yz plane): phi = atan2(sum q_i x z_i . e_x, sum q_i . z_i (yz)).
    Returns (phi, sum_i rho_i^2) or None without a valid sensor or with rho = 0.
    """
    num = den = rho2 = 0.0
    x = np.array(x0[:pm.N_STATE], dtype=float)
    x[pm.IPHI:pm.IPHI + 4] = 0.0
    for i in range(pm.N_SEG):
        if not valid[i]:
            continue
        q, _ = pm.segment_point(x, i, k, eps, offsets[i])
        zi = z_ins[i]
        num += q[1] * zi[2] - q[2] * zi[1]
        den += q[1] * zi[1] + q[2] * zi[2]
        rho2 += q[1] ** 2 + q[2] ** 2
    if rho2 <= 1e-12 or (num == 0.0 and den == 0.0):
        return None
    return math.atan2(num, den), rho2


class Pbn4EKF:
    """The four-segment EKF for ``params`` (model "pbn4"); ``run(log) -> PoseTrack``.

    ``roll_init`` / ``common_prior``: the roll fix (module docstring); both default on.
    ``torsion_rate``: the common torsion-rate state omega (index 15). ``estimate_k``: the
    state ln k (last index) — the steering coefficient estimated on line (module docstring,
    "Steering coefficient on line").

    State layout: the 15 states of (4.33), then omega (when on), then ln k (when on).
    ``[filter] Qp`` / ``P0``: a scalar (every state), or 15 values (the added states get
    their defaults, :data:`.defaults.RATE_QP`, :data:`.defaults.LOGK_QP` ...), or 15 plus
    the first of the added states, or all of them.
    """

    def __init__(self, params: EstimationParams, roll_init: bool = True, common_prior: bool = True,
                 common_fraction: float = COMMON_FRACTION, torsion_rate: bool = False, estimate_k: bool = False):
        if params.model != "pbn4":
            raise BadInputError(f"{params.source}: model {params.model!r} is not 'pbn4'")
        self.params = params
        self.roll_init = bool(roll_init)
        self.common_prior = bool(common_prior)
        self.torsion_rate = bool(torsion_rate)
        self.estimate_k = bool(estimate_k)
        self.irate = pm.N_STATE if self.torsion_rate else -1
        self.n_state = pm.N_STATE + int(self.torsion_rate) + int(self.estimate_k)
        self.ik = self.n_state - 1 if self.estimate_k else -1
        self.needle = pm.Pbn4Needle(radius_mm=params.radius_mm, k=params.k,
                                    sensor_offsets_mm=np.asarray(params.sensor_offsets_mm, float))
        self.k, self.eps = float(params.k), self.needle.eps
        if self.estimate_k and not self.k > 0:
            raise BadInputError(f"{params.source}: [needle] k: must be > 0 when the filter estimates "
                                f"ln k, got {self.k!r}")
        self.offsets = self.needle.offsets()
        qp = self._state_vector(params, "Qp", [RATE_QP, LOGK_QP])
        self.Q = np.diag(self._defaults(DEFAULT_QP, [RATE_QP, LOGK_QP]) if qp is None else qp)
        if self.common_prior and common_fraction > 0:
            # torsion is shared: followers take the leader's twist, so most of each step's
            # torsion change is common to the four segments
            b = slice(pm.IPHI, pm.IPHI + 4)
            q = np.diag(self.Q)[b]
            s = np.sqrt(q)
            self.Q[b, b] = common_fraction * np.outer(s, s) + (1.0 - common_fraction) * np.diag(q)
        p0 = self._state_vector(params, "P0", [RATE_P0, LOGK_P0])
        self.P0_diag = self._defaults(DEFAULT_P0, [RATE_P0, LOGK_P0]) if p0 is None else p0
        self.M = M = np.asarray(params.insertion_frame, dtype=float)
        Rm = M[:3, :3]
        qm = DEFAULT_QM_MM2 if params.Qm_mm2 is None else params.Qm_mm2
        qm = np.asarray(qm, dtype=float)
        R3 = np.diag(np.full(3, float(qm))) if qm.ndim == 0 else np.diag(qm)
        R3 = Rm @ R3 @ Rm.T
        self.R = np.kron(np.eye(pm.N_SEG), R3)
        self.qm_scalar = float(np.trace(R3) / 3.0)
        self.gate = float(params.gate)

    def _added(self, values):
        """The defaults of the added states (omega, ln k) that are on, in state order."""
        return [v for v, on in zip(values, (self.torsion_rate, self.estimate_k)) if on]

    def _defaults(self, base: np.ndarray, values) -> np.ndarray:
        return np.append(base, self._added(values))

    def _state_vector(self, params: EstimationParams, name: str, values):
        """``Qp``/``P0`` per state: a scalar applies to all; 15 values (the thesis's states)
        or 15 plus the first j added states get the remaining added states' defaults."""
        v = getattr(params, name)
        added = self._added(values)
        if v is not None and np.ndim(v) == 1 and pm.N_STATE <= np.shape(v)[0] < self.n_state:
            j = np.shape(v)[0] - pm.N_STATE
            return np.append(np.asarray(v, dtype=float), added[j:])
        return params.check_state_vector(name, self.n_state)

    def split_q(self):
        """(Qs, Qc): the part of ``Q`` that scales with the advance, and the per-row part."""
        scaled = np.zeros(self.n_state, dtype=bool)
        scaled[list(SCALED_STATES)] = True
        if self.torsion_rate:
            scaled[self.irate] = True
        if self.estimate_k:
            scaled[self.ik] = True   # k varies with depth (tissue): its walk is per mm, as the pose's
        mask = np.outer(scaled, scaled)
        return np.where(mask, self.Q, 0.0), np.where(mask, 0.0, self.Q)

    def q_for(self, dl_r: float) -> np.ndarray:
        """The process noise of one prediction over a rear advance ``dl_r`` (mm)."""
        return advance_noise(*self.split_q(), dl_r)

    # -- inputs -------------------------------------------------------------------------
    def inputs(self, log: InsertionLog):
        if log.n_segments != pm.N_SEG:
            raise BadInputError(f"{log.source}: a pbn4 log needs 4 segments, got {log.n_segments}")
        L = np.ascontiguousarray(log.lengths, dtype=float)
        lr = L.min(axis=1)
        dlr = np.concatenate([[0.0], np.diff(lr)])
        sens = np.where(log.valid[..., None], log.sensors, 0.0)
        z = apply_transform(self.M, sens)
        z = np.ascontiguousarray(z.reshape(len(log), pm.N_MEAS))
        valid = np.ascontiguousarray(np.repeat(log.valid, 3, axis=1))
        return L, dlr, z, valid

    def initial(self, L: np.ndarray, z: np.ndarray, valid: np.ndarray):
        """(x0, P0, skip_first_update) for the first row (module docstring)."""
        phi0 = math.radians(self.params.initial_roll_deg)
        x0 = pm.state_from_pose(np.zeros(5), L[0], np.full(4, phi0), self.eps)
        x0 = np.append(x0, self._added([0.0, math.log(self.k) if self.k > 0 else 0.0]))
        P0 = np.diag(self.P0_diag)
        skip = False
        if self.roll_init:
            fit = common_roll_fit(z[0].reshape(4, 3), valid[0, ::3], x0[:pm.N_STATE], self.k, self.eps, self.offsets)
            if fit is not None:
                phi0, rho2 = fit
                x0[pm.IPHI:pm.IPHI + 4] = phi0
                var_c = self.qm_scalar / rho2
                P0[pm.IPHI:pm.IPHI + 4, pm.IPHI:pm.IPHI + 4] = (var_c * np.ones((4, 4))
                                                                + DIFFERENTIAL_ROLL_STD ** 2 * np.eye(4))
                skip = True
        if self.common_prior and not skip:
            # the rolls' prior variance, split into one common twist and small differences
            var = float(np.mean(self.P0_diag[pm.IPHI:pm.IPHI + 4]))
            var_d = min(DIFFERENTIAL_ROLL_STD ** 2, var)
            P0[pm.IPHI:pm.IPHI + 4, pm.IPHI:pm.IPHI + 4] = ((var - var_d) * np.ones((4, 4)) + var_d * np.eye(4))
        return x0, P0, skip

    # -- run ----------------------------------------------------------------------------
    def run_states(self, log: InsertionLog):
        """(states ndarray(T, n), tip pos std ndarray(T, 4), d2 ndarray(T)) in the insertion frame."""
        L, dlr, z, valid = self.inputs(log)
        x0, P0, skip = self.initial(L, z, valid)
        T = len(log)
        xs = np.zeros((T, self.n_state))
        stds = np.zeros((T, pm.N_SEG))
        d2s = np.zeros(T)
        Qs, Qc = self.split_q()
        _run(x0, P0, Qs, Qc, self.R, dlr, L, z, valid, self.k, self.eps, self.offsets,
             self.gate, skip, self.irate, self.ik, xs, stds, d2s)
        return xs, stds, d2s

    def k_of(self, xs: np.ndarray) -> np.ndarray | None:
        """The steering coefficient of states ndarray(T, n) (mm^-2), None when k is fixed."""
        return np.exp(xs[:, self.ik]) if self.estimate_k else None

    def run(self, log: InsertionLog) -> PoseTrack:
        xs, stds, d2s = self.run_states(log)
        return self.to_track(log.t, xs, stds, d2s)

    def to_track(self, t, xs, stds, d2s) -> PoseTrack:
        """PoseTrack (tracker frame) of the filter's states; extras ``mahalanobis_d2`` and, when
        k is estimated, ``k_per_mm2``."""
        ks = self.k_of(xs)
        extras = {"mahalanobis_d2": d2s}
        if ks is not None:
            extras["k_per_mm2"] = ks
        return states_to_track(t, xs, self.needle, self.params.insertion_frame, stds, extras=extras, k=ks)


def make_ekf(params: EstimationParams, estimate_k: bool = False) -> Pbn4EKF:
    """The four-segment filter with the full roll fix: the 15 states of (4.33) plus the common
    torsion rate, the roll initialisation and the common-mode prior; with ``estimate_k`` also
    ln k — which is what ``needlenav estimate --filter ekf`` runs (:func:`make_monitored_ekf`).
    (``estimate_k`` defaults off so that ``make_ekf(params)`` stays the 16-state filter its
    callers and tests know; the registered filter asks for it explicitly.) ``Pbn4EKF(params)`` alone is the 15-state filter (with the
    initialisation and common-mode prior), which the UKF/PF adapters build on."""
    return Pbn4EKF(params, roll_init=True, common_prior=True, torsion_rate=True, estimate_k=estimate_k)


def thesis_params(params: EstimationParams) -> EstimationParams:
    """``params`` with the thesis's four-segment settings (§4.3.2: Qp = 1e-2 for every state,
    Qm = 1 mm^2; :data:`.defaults.THESIS_QP`) and no gate; the file's Qp, Qm_mm2 and gate are
    replaced, ``P0`` and ``initial_roll_deg`` kept (the thesis gives no initial covariance:
    without one, :data:`.defaults.DEFAULT_P0`, our choice)."""
    return dataclasses.replace(params, Qp=np.array(THESIS_QP), Qm_mm2=np.array(THESIS_QM_MM2), gate=0.0)


def make_thesis_ekf(params: EstimationParams, seed: int = 0) -> Pbn4EKF:
    """``needlenav estimate --filter ekf-thesis`` for "pbn4": the thesis's 15-state filter as
    written (4.33)-(4.39) with its in-gel settings (:func:`thesis_params`) — no torsion-rate
    state, no common-mode roll prior, no first-sample roll fit, no gate, no monitoring.
    ``seed`` unused."""
    return Pbn4EKF(thesis_params(params), roll_init=False, common_prior=False, torsion_rate=False)


def make_monitored_ekf(params: EstimationParams, seed: int = 0) -> MonitoredFilter:
    """``needlenav estimate --filter ekf`` for "pbn4": :func:`make_ekf`'s filter with ln k
    estimated on line, on the sensor positions, with frozen-sample removal and the confidence
    columns (``seed`` unused)."""
    return MonitoredFilter(make_ekf(params, estimate_k=True), gate=params.gate)


def make_monitored_ekf_fixed_k(params: EstimationParams, seed: int = 0) -> MonitoredFilter:
    """``needlenav estimate --filter ekf-fixed-k`` for "pbn4": :func:`make_monitored_ekf` with
    the steering coefficient fixed at ``[needle] k`` (the filter before k was estimated, 16
    states; kept so the comparison in docs/estimation_online.md can be rerun; ``seed`` unused)."""
    return MonitoredFilter(make_ekf(params, estimate_k=False), gate=params.gate)


def states_to_track(t, xs, needle: pm.Pbn4Needle, insertion_frame, stds=None, extras=None, k=None) -> PoseTrack:
    """States ndarray(T, >=15) (insertion frame) -> PoseTrack in the tracker frame; ``k``
    ndarray(T) the steering coefficient of each row (k estimated) or None (``needle.k``)."""
    M = np.asarray(insertion_frame, dtype=float)
    T = xs.shape[0]
    pos = np.empty((T, pm.N_SEG, 3))
    rot = np.empty((T, pm.N_SEG, 3, 3))
    zero = np.zeros(3)
    for r in range(T):
        if k is None:
            pos[r], rot[r] = pm.tip_poses(xs[r], needle)
        else:
            for i in range(pm.N_SEG):
                pos[r, i], rot[r, i] = pm.segment_point(xs[r], i, float(k[r]), needle.eps, zero)
    pos_tr = apply_inverse_transform(M, pos)
    quat = rotation_to_quaternion(rotate_frames_inverse(M, rot))
    roll = np.degrees(xs[:, pm.IPHI:pm.IPHI + 4])
    return PoseTrack(t=np.asarray(t, dtype=float), position=pos_tr, quaternion=quat, roll_deg=roll,
                     pos_std_mm=stds, extras=dict(extras or {}))


def run_reference(filt: Pbn4EKF, log: InsertionLog) -> np.ndarray:
    """The same filter through the readable Python EKF class; states ndarray(T, n)."""
    L, dlr, z, valid = filt.inputs(log)
    x0, P0, skip = filt.initial(L, z, valid)
    n = filt.n_state
    ekf = ExtendedKalmanFilter(n, pm.N_MEAS, x0, P0, filt.Q, filt.R, gate=filt.gate)
    eps, offs, irate, ik = filt.eps, filt.offsets, filt.irate, filt.ik

    def kk(x):
        return math.exp(x[ik]) if ik >= 0 else filt.k

    def h(x):
        return pm.measurement(x[:pm.N_STATE], kk(x), eps, offs)

    def H(x):
        out = np.zeros((pm.N_MEAS, n))
        out[:, :pm.N_STATE] = pm.measurement_jacobian(x[:pm.N_STATE], kk(x), eps, offs)[1]
        if ik >= 0:
            k_columns(x, eps, out, np.zeros((pm.N_MEAS, n)), ik)
        return out

    out = np.zeros((len(log), n))
    for t in range(len(log)):
        if t > 0:
            ekf.Q = filt.q_for(dlr[t])
            ekf.predict(None, lambda x, u, t=t: step_full(x, L[t], L[t - 1], dlr[t], kk(x), eps, irate, ik)[0],
                        lambda x, u, t=t: step_full(x, L[t], L[t - 1], dlr[t], kk(x), eps, irate, ik)[1])
        if not (t == 0 and skip):
            ekf.update(z[t], h, H, valid=valid[t])
        out[t] = ekf.x
    return out
