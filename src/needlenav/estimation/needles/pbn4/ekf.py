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
    RATE_P0,
    RATE_QP,
    SCALED_STATES,
    THESIS_QM_MM2,
    THESIS_QP,
)


@njit(cache=True)
def step(x, l_new, l_old, dl_r, k, eps):
    """(f(x), F) of the filter's process model over one row: the transition (4.36)-(4.37) of
    the 15 states and, when x has a 16th (the common torsion rate omega), follow-the-leader:
    phi_i = Phi(l_i), so segment i twists by omega times its *own* advance,
    phi_i += omega (l_i(k+1) - l_i(k)) (a segment pushed ahead twists faster); omega is a
    random walk. l_new, l_old ndarray(4) the encoder lengths of rows k+1 and k."""
    n = x.shape[0]
    N = pm.N_STATE
    xn = np.empty(n)
    F = np.eye(n)
    xn[:N] = pm.transition(x[:N], l_new, dl_r, k, eps)
    F[:N, :N] = pm.transition_jacobian(x[:N], dl_r, k, eps)
    if n > N:
        for i in range(pm.N_SEG):
            dli = l_new[i] - l_old[i]
            xn[pm.IPHI + i] += x[N] * dli
            F[pm.IPHI + i, N] = dli
        xn[N] = x[N]
    return xn, F


def advance_noise(Qs: np.ndarray, Qc: np.ndarray, dl_r: float) -> np.ndarray:
    """Q of one prediction over a rear advance ``dl_r`` mm: ``Qc + max(dl_r, 0) / ADVANCE_REF_MM
    Qs`` (``Qs``, ``Qc`` from :meth:`Pbn4EKF.split_q`; see DEFAULT_QP). :func:`_run` computes
    the same inside its compiled loop."""
    return Qc + max(dl_r, 0.0) / ADVANCE_REF_MM * Qs


@njit(cache=True)
def _run(x0, P0, Qs, Qc, R, dlr, Lnew, z, valid, k, eps, offsets, gate, skip_first, xs, stds, d2s):
    """The filter loop. ``x0`` has 15 states, or 16 with the common torsion rate
    omega (rad/mm of depth) appended (:func:`step`). ``stds[t, i]`` = sqrt(trace(G_i P G_i^T)) with the tip Jacobian G_i
    evaluated with H at the predicted state (they differ from the posterior's by the size
    of one update, far below the reported precision)."""
    T = z.shape[0]
    n = x0.shape[0]
    N = pm.N_STATE
    Q = Qc.copy()
    x = x0.copy()
    P = P0.copy()
    angle_rows = np.zeros(pm.N_MEAS, dtype=np.bool_)
    H = np.zeros((pm.N_MEAS, n))
    G = np.zeros((pm.N_MEAS, n))
    for t in range(T):
        if t > 0:
            xn, F = step(x, Lnew[t], Lnew[t - 1], dlr[t], k, eps)
            # process noise per 0.1 mm of the rear's advance (advance_noise, compiled)
            scale = max(dlr[t], 0.0) / ADVANCE_REF_MM
            for a in range(n):
                for b in range(n):
                    Q[a, b] = Qc[a, b] + scale * Qs[a, b]
            predict_step(x, P, xn, F, Q)
        hx = pm.measurement_and_tip_jacobians(x[:N], k, eps, offsets, H, G)
        if not (t == 0 and skip_first):
            d2s[t] = update_step(x, P, z[t], hx, H, R, valid[t], angle_rows, gate)
        for j in range(n):
            xs[t, j] = x[j]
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
            stds[t, i] = math.sqrt(max(tr, 0.0))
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
    """

    def __init__(self, params: EstimationParams, roll_init: bool = True, common_prior: bool = True,
                 common_fraction: float = COMMON_FRACTION, torsion_rate: bool = False):
        if params.model != "pbn4":
            raise BadInputError(f"{params.source}: model {params.model!r} is not 'pbn4'")
        self.params = params
        self.roll_init = bool(roll_init)
        self.common_prior = bool(common_prior)
        self.torsion_rate = bool(torsion_rate)
        self.n_state = pm.N_STATE + (1 if self.torsion_rate else 0)
        self.needle = pm.Pbn4Needle(radius_mm=params.radius_mm, k=params.k,
                                    sensor_offsets_mm=np.asarray(params.sensor_offsets_mm, float))
        self.k, self.eps = float(params.k), self.needle.eps
        self.offsets = self.needle.offsets()
        qp = self._state_vector(params, "Qp", RATE_QP)
        default_qp = np.append(DEFAULT_QP, RATE_QP) if self.torsion_rate else DEFAULT_QP
        self.Q = np.diag(default_qp if qp is None else qp)
        if self.common_prior and common_fraction > 0:
            # torsion is shared: followers take the leader's twist, so most of each step's
            # torsion change is common to the four segments
            b = slice(pm.IPHI, pm.IPHI + 4)
            q = np.diag(self.Q)[b]
            s = np.sqrt(q)
            self.Q[b, b] = common_fraction * np.outer(s, s) + (1.0 - common_fraction) * np.diag(q)
        p0 = self._state_vector(params, "P0", RATE_P0)
        default_p0 = np.append(DEFAULT_P0, RATE_P0) if self.torsion_rate else DEFAULT_P0
        self.P0_diag = default_p0.copy() if p0 is None else p0
        self.M = M = np.asarray(params.insertion_frame, dtype=float)
        Rm = M[:3, :3]
        qm = DEFAULT_QM_MM2 if params.Qm_mm2 is None else params.Qm_mm2
        qm = np.asarray(qm, dtype=float)
        R3 = np.diag(np.full(3, float(qm))) if qm.ndim == 0 else np.diag(qm)
        R3 = Rm @ R3 @ Rm.T
        self.R = np.kron(np.eye(pm.N_SEG), R3)
        self.qm_scalar = float(np.trace(R3) / 3.0)
        self.gate = float(params.gate)

    def _state_vector(self, params: EstimationParams, name: str, rate_default: float):
        """``Qp``/``P0`` per state: 15 values (the thesis's states; the rate state, when on,
        gets its default) or 16 (rate state included); a scalar applies to all."""
        v = getattr(params, name)
        if v is not None and np.ndim(v) == 1 and self.torsion_rate and np.shape(v)[0] == pm.N_STATE:
            return np.append(np.asarray(v, dtype=float), rate_default)
        return params.check_state_vector(name, self.n_state)

    def split_q(self):
        """(Qs, Qc): the part of ``Q`` that scales with the advance, and the per-row part."""
        scaled = np.zeros(self.n_state, dtype=bool)
        scaled[list(SCALED_STATES)] = True
        if self.torsion_rate:
            scaled[pm.N_STATE] = True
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
        if self.torsion_rate:
            x0 = np.append(x0, 0.0)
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
        """(states ndarray(T, 15), tip pos std ndarray(T, 4), d2 ndarray(T)) in the insertion frame."""
        L, dlr, z, valid = self.inputs(log)
        x0, P0, skip = self.initial(L, z, valid)
        T = len(log)
        xs = np.zeros((T, self.n_state))
        stds = np.zeros((T, pm.N_SEG))
        d2s = np.zeros(T)
        Qs, Qc = self.split_q()
        _run(x0, P0, Qs, Qc, self.R, dlr, L, z, valid, self.k, self.eps, self.offsets,
             self.gate, skip, xs, stds, d2s)
        return xs, stds, d2s

    def run(self, log: InsertionLog) -> PoseTrack:
        xs, stds, d2s = self.run_states(log)
        return states_to_track(log.t, xs, self.needle, self.params.insertion_frame, stds,
                               extras={"mahalanobis_d2": d2s})


def make_ekf(params: EstimationParams) -> Pbn4EKF:
    """The four-segment filter of ``needlenav estimate --filter ekf``: the 15 states of
    (4.33) plus the common torsion rate, with the roll initialisation and the common-mode
    prior (the full fix). ``Pbn4EKF(params)`` alone is the 15-state filter (with the
    initialisation and common-mode prior), which the UKF/PF adapters build on."""
    return Pbn4EKF(params, roll_init=True, common_prior=True, torsion_rate=True)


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
    """``needlenav estimate --filter ekf`` for "pbn4": :func:`make_ekf`'s filter on the sensor
    positions with frozen-sample removal and the confidence columns (``seed`` unused)."""
    return MonitoredFilter(make_ekf(params), gate=params.gate)


def states_to_track(t, xs, needle: pm.Pbn4Needle, insertion_frame, stds=None, extras=None) -> PoseTrack:
    """15-states ndarray(T, 15) (insertion frame) -> PoseTrack in the tracker frame."""
    M = np.asarray(insertion_frame, dtype=float)
    T = xs.shape[0]
    pos = np.empty((T, pm.N_SEG, 3))
    rot = np.empty((T, pm.N_SEG, 3, 3))
    for r in range(T):
        pos[r], rot[r] = pm.tip_poses(xs[r], needle)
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
    k, eps, offs = filt.k, filt.eps, filt.offsets

    def h(x):
        return pm.measurement(x[:pm.N_STATE], k, eps, offs)

    def H(x):
        out = np.zeros((pm.N_MEAS, n))
        out[:, :pm.N_STATE] = pm.measurement_jacobian(x[:pm.N_STATE], k, eps, offs)[1]
        return out

    out = np.zeros((len(log), n))
    for t in range(len(log)):
        if t > 0:
            ekf.Q = filt.q_for(dlr[t])
            ekf.predict(None, lambda x, u, t=t: step(x, L[t], L[t - 1], dlr[t], k, eps)[0],
                        lambda x, u, t=t: step(x, L[t], L[t - 1], dlr[t], k, eps)[1])
        if not (t == 0 and skip):
            ekf.update(z[t], h, H, valid=valid[t])
        out[t] = ekf.x
    return out
