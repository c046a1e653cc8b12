"""The 11-state EKF of the two-segment needle (thesis §4.2.1, eqs. 4.13-4.20).

Inputs from the encoder lengths of each row (CONTRACTS §4): the rear advance
ds = v1 dt = min(l)(k) - min(l)(k-1) and the offset change dd = v2 dt = delta(k) - delta(k-1)
with delta = l1 - l2; dt from ``t``. Measurements: the two sensor positions, mapped from
the tracker frame into the insertion frame with the parameters' ``insertion_frame`` M
(z_ins = M z_tracker; a per-axis ``Qm_mm2`` is rotated with it: R_ins = Rm R Rm^T).
Missing sensor samples drop their three rows (kalman.update_step). The estimate is
mapped back: p_tracker = M^-1 p_ins, R_tracker = Rm^T R_ins.

Initial state: the contract fixes the rear tip at the origin heading +x at the first row
(x = y = psi = 0, tight variance), delta from the encoders, k1 from ``[needle] k`` (loose
variance: k1 is estimated online), torsion ``initial_roll_deg`` (default 0) with a wide
variance because the initial twist of a real needle is unknown.

Process noise: one variance per state per step (``Qp``; :data:`.defaults.DEFAULT_QP` when
the file gives none). The defaults follow the physics' scales: the torsion of the thesis's needle
changes by at most ~0.055 deg per 0.1 mm step (4.41, i.e. <= 1e-3 rad/step) and its rate
changes over ~10 mm, so phi and dphi get random walks of std 1e-4 per step and ddphi one
of ~3e-5 rad/mm^2 per step (derivatives are per mm of cruise, see :mod:`.model`);
positions and heading small variances that absorb the Euler
discretisation of (4.1); k1 a tiny one so it can still drift to its true value. (Chosen
among powers of ten on simulated insertions with seeds other than the tests', the way
the thesis chose Qp = 10^-j.)

Follow-the-leader coupling (our addition, ``[filter] coupling_deg``, default 1.5 deg, 0 =
off, which is not the thesis's filter, see ``ekf-thesis`` below): the thesis's torsion
hypothesis (§4.3.1) says the rear segment has the torsion the leader had at the same
depth, i.e. tau mm of cruise earlier, tau known from the encoders alone
(:func:`follow_lag`: when the needle's front reached the rear's current depth; capped at
60 mm). After each sensor update the filter applies the scalar pseudo-measurement ``0 =
phi_r - phi_l + tau dphi_l`` (first-order phi_l(l - tau)) with std ``coupling_deg`` (its
row: :func:`coupling_row`, shared with the sequential filters of :mod:`.adapter`). Which
segment leads (``leader="state"``, the default): the sign of the tip offset of the
filter's own state, delta_t = delta - eps psi (eqs. 4.2, 4.5; :func:`.model.leads_a`),
evaluated on the posterior after the row's sensor update — the same rule the measurement
function uses to place the two tips, so the coupling and h never disagree about who is in
front. ``leader="encoder"`` is the rule before this fix: A leads when l1 >= l2, i.e. the
sign of the *base* offset delta alone. The two differ whenever |delta| < eps |psi|: near
every leader switch of a bent needle (eps = 1.06 mm for R_n = 1.25 mm, so at psi = 20 deg
for |delta| < 0.37 mm) — there the old rule tied the wrong segment to the other's past.
The lag tau stays an encoder quantity (how long ago the front reached the rear's depth).

Why: roll is observable from a sensor only through its distance from the insertion axis
(T' = R_x(phi) T rotates about that axis); early in the insertion that distance is just
the 0.6 mm lateral sensor offset, and later a rear sensor can pass close to the axis
(y_rear ~ -offset_y) where its phi is unobservable and drifts. Coupling lets both sensors
inform both torsions: on the simulated protocol at sigma = 0.28 mm the roll error p95
drops from ~4 deg (median per run, no coupling) to ~2.3 deg (bench of 2026-12-16).

Speed: the whole filter loop is one numba-compiled function (``_run``) built on the
generic compiled steps of :mod:`needlenav.estimation.filters.kalman`; the readable Python
:class:`~needlenav.estimation.filters.kalman.ExtendedKalmanFilter` runs the same model in
:func:`run_reference` (tests check both agree).

``needlenav estimate --filter ekf-thesis`` is :func:`make_thesis_ekf`: this filter with Table
4.1's Qp = 1e-9 (every state) and Qm = 1 mm^2, coupling off — the thesis's plain filter.
(Turning ``coupling_deg`` off alone is *not* the thesis's filter: it keeps our per-state Qp
and the noise-matched Qm.)

``needlenav estimate --filter ekf`` is :func:`make_monitored_ekf`: this filter on the sensor
positions (5-DoF axes in the log are not used) with the confidence columns of
:mod:`needlenav.estimation.filters.monitoring`.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numba import njit

from ....errors import BadInputError
from ....geometry.frames import apply_transform
from ...data import EstimationParams, InsertionLog, PoseTrack
from ...filters.kalman import ExtendedKalmanFilter, predict_step, update_step
from ...filters.monitoring import MonitoredFilter
from . import model as sm
from .defaults import (
    DEFAULT_COUPLING_DEG,
    DEFAULT_P0,
    DEFAULT_QM_MM2,
    DEFAULT_QP,
    MAX_FOLLOW_LAG_MM,
    MAX_TORSION_RATE,
    THESIS_QM_MM2,
    THESIS_QP,
)


def default_p0(delta0_mm: float) -> np.ndarray:
    """Initial covariance diagonal ndarray(11) for an insertion starting at offset delta0.

    Torsion is unknown in angle (45 deg std) but its derivatives along the insertion are
    bounded by the torsion model: with the segments aligned at the start (|delta0| < 1 mm)
    the increment (4.41) is ~0, so the rate prior is 0.005 rad/mm (~0.3 deg/mm, half the
    bound) and the second-derivative prior 2e-4 rad/mm^2 (about half the bound
    10 a b e^{bc}/(1+e^{bc})^2 per mm^2 for |v2| <= v1); starting with an offset, the rate
    prior is the full bound.
    """
    p0 = DEFAULT_P0.copy()
    if abs(delta0_mm) >= 1.0:
        p0[[sm.IPHI_A + 1, sm.IPHI_B + 1]] = MAX_TORSION_RATE ** 2
    return p0


def follow_lag(clock: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """lag ndarray(T): how far back on ``clock`` the front of the needle was at the rear's depth.

    ``clock`` ndarray(T) non-decreasing: the rear's insertion length min(l) for the
    filter (lag in mm of cruise, matching the per-mm torsion derivatives), or ``t``
    (lag in s). From the encoders alone: the front depth max(l) as a running maximum (the
    deepest the needle has reached), c*(d) the first clock value at which it reached
    depth d (linear between rows), lag = clock - c*(min(l)); 0 while the segments are
    aligned.
    """
    t = np.asarray(clock, dtype=float)
    front = np.maximum.accumulate(lengths.max(axis=1))
    rear = lengths.min(axis=1)
    k = np.arange(t.shape[0])
    # front is non-decreasing, so one search over the whole array finds, for every row,
    # the first row at which the front reached the rear's depth; capping at k + 1 keeps
    # the search within rows 0..k as the definition asks.
    j = np.minimum(np.searchsorted(front, rear, side="left"), k + 1)
    inner = (j > 0) & (j <= k)
    jm = np.clip(j - 1, 0, None)
    jj = np.minimum(j, k)
    f0, f1 = front[jm], front[jj]
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(f1 > f0, (rear - f0) / np.where(f1 > f0, f1 - f0, 1.0), 0.0)
    tstar = np.where(inner, t[jm] + w * (t[jj] - t[jm]), np.where(j == 0, t[0], t))
    return np.maximum(t - tstar, 0.0)


#: how the coupling picks the leader: "state" (sign of delta_t of the state, eq. 4.5) or
#: "encoder" (l1 >= l2, the rule before the fix; kept to measure the difference)
LEADER_RULES = ("state", "encoder")


def coupling_lags(lengths: np.ndarray):
    """(lead_a ndarray(T) bool, tau ndarray(T) mm) of the follow-the-leader coupling: whether
    segment A leads by the *encoders* (l1 >= l2, used only by ``leader="encoder"``; the
    default rule takes the leader from the state, :func:`.model.leads_a`), and the lag
    :func:`follow_lag` in mm of cruise (capped)."""
    L = lengths
    lead_a = np.ascontiguousarray(L[:, 0] >= L[:, 1])
    tau = np.minimum(follow_lag(L.min(axis=1), L), MAX_FOLLOW_LAG_MM)
    return lead_a, tau


@njit(cache=True)
def coupling_row(G, lead_a, tau):
    """The follow-the-leader pseudo-measurement 0 = phi_r - phi_l + tau dphi_l as a row:
    writes G ndarray(11) (zeros but +1 at phi_r, -1 at phi_l, tau at dphi_l) and returns the
    state indices (ir, il) of the rear's and the leader's phi."""
    il = sm.IPHI_A if lead_a else sm.IPHI_B
    ir = sm.IPHI_B if lead_a else sm.IPHI_A
    for j in range(G.shape[0]):
        G[j] = 0.0
    G[ir] = 1.0
    G[il] = -1.0
    G[il + 1] = tau
    return ir, il


@njit(cache=True)
def filter_row(first, x, P, Q, R, ds, dd, dt, z, valid, eps, offsets, gate, lead_a_k, tau_k, r_c,
               lead_from_state, G, std_out):
    """One row of the filter, in place on x ndarray(11), P ndarray(11, 11): unless ``first``,
    the prediction over the row's encoder increments (ds, dd, dt); the update with z
    ndarray(6), valid ndarray(6); then, when ``r_c > 0``, the follow-the-leader
    pseudo-measurement with the lag ``tau_k`` (the leader from the state, or ``lead_a_k``
    when ``lead_from_state`` is False). Returns the sensor update's d2; ``std_out[i]`` =
    sqrt(trace(J_i P J_i^T)) of segment i's tip position at the posterior. ``G``
    ndarray(1, 11) scratch. :func:`_run` (batch) and :class:`SpbnOnline` both call it."""
    angle_rows = np.zeros(sm.N_MEAS, dtype=np.bool_)
    if not first:
        F = sm.transition_jacobian(x, ds, dd, dt, eps)
        xn = sm.transition(x, ds, dd, dt, eps)
        predict_step(x, P, xn, F, Q)
    hx, H = sm.measurement_and_jacobian(x, eps, offsets)
    d2 = update_step(x, P, z, hx, H, R, valid, angle_rows, gate)
    if r_c > 0.0:
        # Follow-the-leader (thesis 4.3.1): the rear has the torsion the leader had
        # tau mm of cruise ago, phi_r = phi_l(l - tau) ~ phi_l - tau dphi_l (first order).
        la = sm.leads_a(x, eps) if lead_from_state else lead_a_k
        ir, il = coupling_row(G[0], la, tau_k)
        hc = np.zeros(1)
        hc[0] = x[ir] - x[il] + tau_k * x[il + 1]
        update_step(x, P, np.zeros(1), hc, G, np.full((1, 1), r_c), np.ones(1, dtype=np.bool_),
                    np.ones(1, dtype=np.bool_), 0.0)
    _, J = sm.measurement_and_jacobian(x, eps, np.zeros((2, 3)))
    for i in range(2):
        # trace of J_i P J_i^T for the 3 position rows of segment i
        tr = 0.0
        for r in range(3 * i, 3 * i + 3):
            for a in range(sm.N_STATES):
                if J[r, a] != 0.0:
                    acc = 0.0
                    for b in range(sm.N_STATES):
                        acc += P[a, b] * J[r, b]
                    tr += J[r, a] * acc
        std_out[i] = math.sqrt(max(tr, 0.0))
    return d2


@njit(cache=True)
def _run(x0, P0, Q, R, ds, dd, dt, z, valid, eps, offsets, gate, lead_a, tau, r_c, lead_from_state,
         xs, stds, d2s):
    """The batch filter: :func:`filter_row` over every row (one compiled loop)."""
    T = z.shape[0]
    x = x0.copy()
    P = P0.copy()
    G = np.zeros((1, sm.N_STATES))
    std = np.zeros(2)
    for k in range(T):
        d2s[k] = filter_row(k == 0, x, P, Q, R, ds[k], dd[k], dt[k], z[k], valid[k], eps, offsets, gate,
                            lead_a[k], tau[k], r_c, lead_from_state, G, std)
        for j in range(x.shape[0]):
            xs[k, j] = x[j]
        stds[k, 0] = std[0]
        stds[k, 1] = std[1]


class FollowLag:
    """:func:`coupling_lags` row by row, for the on-line filters: ``push(t, lengths ndarray(2))
    -> (lead_a, tau)`` of the row just pushed, the same arithmetic as :func:`follow_lag`
    (clock = the rear's insertion length) on the rows pushed so far — which is all
    :func:`follow_lag` looks at for that row (it is causal)."""

    def __init__(self):
        self.clock = np.empty(64)
        self.front = np.empty(64)
        self.n = 0

    def push(self, lengths: np.ndarray) -> tuple[bool, float]:
        L = np.asarray(lengths, dtype=float)
        k = self.n
        if k == self.clock.shape[0]:
            self.clock = np.concatenate([self.clock, np.empty(k)])
            self.front = np.concatenate([self.front, np.empty(k)])
        rear = float(L.min())
        self.clock[k] = rear
        self.front[k] = max(float(L.max()), self.front[k - 1]) if k else float(L.max())
        self.n = k + 1
        t, front = self.clock, self.front
        j = min(int(np.searchsorted(front[:k + 1], rear, side="left")), k + 1)
        jm, jj = max(j - 1, 0), min(j, k)
        f0, f1 = front[jm], front[jj]
        w = (rear - f0) / (f1 - f0) if f1 > f0 else 0.0
        if 0 < j <= k:
            tstar = t[jm] + w * (t[jj] - t[jm])
        else:
            tstar = t[0] if j == 0 else t[k]
        lag = max(t[k] - tstar, 0.0)
        return bool(L[0] >= L[1]), min(lag, MAX_FOLLOW_LAG_MM)


class SpbnEKF:
    """The sPBN EKF configured from :class:`EstimationParams`; ``run(log) -> PoseTrack``.

    ``leader``: how the follow-the-leader coupling picks the leading segment,
    ``"state"`` (sign of delta_t, eq. 4.5; default) or ``"encoder"`` (l1 >= l2, the old rule).
    """

    def __init__(self, params: EstimationParams, leader: str = "state"):
        if params.model != "spbn":
            raise BadInputError(f"{params.source}: model {params.model!r} is not 'spbn'")
        if leader not in LEADER_RULES:
            raise ValueError(f"leader must be one of {LEADER_RULES}, got {leader!r}")
        self.leader = leader
        self.params = params
        self.eps = sm.epsilon(params.radius_mm)
        self.offsets = np.ascontiguousarray(params.sensor_offsets_mm, dtype=float)
        qp = params.check_state_vector("Qp", sm.N_STATES)
        self.Q = np.diag(DEFAULT_QP if qp is None else qp)
        p0 = params.check_state_vector("P0", sm.N_STATES)
        self.P0_given = None if p0 is None else np.diag(p0)  # else initial_covariance(log)
        self.M = M = np.asarray(params.insertion_frame, dtype=float)
        Rm = M[:3, :3]
        qm = DEFAULT_QM_MM2 if params.Qm_mm2 is None else params.Qm_mm2
        qm = np.asarray(qm, dtype=float)
        Rs = np.eye(3) * float(qm) if qm.ndim == 0 else Rm @ np.diag(qm) @ Rm.T
        self.R = np.zeros((6, 6))
        self.R[:3, :3] = Rs
        self.R[3:, 3:] = Rs
        self.gate = float(params.gate)
        cdeg = DEFAULT_COUPLING_DEG if params.coupling_deg is None else params.coupling_deg
        self.r_c = math.radians(cdeg) ** 2 if cdeg > 0 else 0.0

    # --- inputs ---------------------------------------------------------------------------
    def inputs(self, log: InsertionLog):
        """(ds, dd, dt, z, valid, x0): encoder increments ndarray(T), insertion-frame
        measurements ndarray(T, 6), row mask ndarray(T, 6), initial state ndarray(11)."""
        if log.n_segments != 2:
            raise BadInputError(f"{log.source}: the spbn model needs a 2-segment log, got {log.n_segments}")
        L = log.lengths
        lr = L.min(axis=1)
        delta = L[:, 0] - L[:, 1]
        ds = np.zeros(len(log))
        dd = np.zeros(len(log))
        dt = np.zeros(len(log))
        ds[1:] = np.diff(lr)
        dd[1:] = np.diff(delta)
        dt[1:] = np.diff(log.t)
        zin = apply_transform(self.M, np.nan_to_num(log.sensors))
        z = np.ascontiguousarray(zin.reshape(len(log), 6))
        valid = np.ascontiguousarray(np.repeat(log.valid, 3, axis=1))
        x0 = np.zeros(sm.N_STATES)
        x0[sm.IDELTA] = delta[0]
        x0[sm.IK1] = self.params.k
        x0[sm.IPHI_A] = x0[sm.IPHI_B] = math.radians(self.params.initial_roll_deg)
        return ds, dd, dt, z, valid, x0

    def initial_covariance(self, log: InsertionLog) -> np.ndarray:
        """P0 ndarray(11, 11): ``[filter] P0`` if given, else :func:`default_p0`."""
        if self.P0_given is not None:
            return self.P0_given
        return np.diag(default_p0(float(log.lengths[0, 0] - log.lengths[0, 1])))

    def run_states(self, log: InsertionLog):
        """Filter the log; returns (states ndarray(T, 11), tip pos std ndarray(T, 2), d2 ndarray(T))."""
        ds, dd, dt, z, valid, x0 = self.inputs(log)
        T = len(log)
        xs = np.empty((T, sm.N_STATES))
        stds = np.empty((T, 2))
        d2s = np.empty(T)
        lead_a, tau = coupling_lags(log.lengths)
        _run(x0, self.initial_covariance(log), self.Q, self.R, ds, dd, dt, z, valid, self.eps, self.offsets,
             self.gate, lead_a, tau, self.r_c, self.leader == "state", xs, stds, d2s)
        return xs, stds, d2s

    def run(self, log: InsertionLog) -> PoseTrack:
        xs, stds, d2s = self.run_states(log)
        return sm.states_to_track(log.t, xs, self.eps, self.params.insertion_frame, stds,
                                  extras={"k1_per_mm2": xs[:, sm.IK1], "nis": d2s})


def make_monitored_ekf(params: EstimationParams, seed: int = 0) -> MonitoredFilter:
    """``needlenav estimate --filter ekf`` for "spbn": :class:`SpbnEKF` on the sensor positions
    with frozen-sample removal and the confidence columns (``seed`` unused: deterministic)."""
    return MonitoredFilter(SpbnEKF(params), gate=params.gate)


def thesis_params(params: EstimationParams) -> EstimationParams:
    """``params`` with the thesis's filter settings of Table 4.1 (:data:`.defaults.THESIS_QP`,
    :data:`.defaults.THESIS_QM_MM2`) and no coupling, no gate. What the file's ``[filter]``
    says about Qp, Qm_mm2, coupling_deg and gate is replaced: the thesis's filter is not
    tuned. ``P0`` and ``initial_roll_deg`` are kept (the thesis gives no initial covariance,
    so without a ``P0`` the filter starts from :func:`default_p0`, our choice; the initial
    roll is the run's starting condition, not a setting of the filter)."""
    return dataclasses.replace(params, Qp=np.array(THESIS_QP), Qm_mm2=np.array(THESIS_QM_MM2),
                               coupling_deg=0.0, gate=0.0)


def make_thesis_ekf(params: EstimationParams, seed: int = 0) -> SpbnEKF:
    """``needlenav estimate --filter ekf-thesis`` for "spbn": the thesis's EKF (4.13)-(4.20) as
    Table 4.1 sets it — Qp = 1e-9 for every state, Qm = 1 mm^2, no follow-the-leader
    coupling, no gate, no monitoring (:func:`thesis_params`). ``seed`` unused."""
    return SpbnEKF(thesis_params(params))


def run_reference(params: EstimationParams, log: InsertionLog) -> np.ndarray:
    """The plain filter (coupling off) through the readable Python EKF class; states ndarray(T, 11).

    Equals :meth:`SpbnEKF.run_states` when ``params.coupling_deg == 0`` (tested).
    """
    f = SpbnEKF(params)
    ds, dd, dt, z, valid, x0 = f.inputs(log)
    ekf = ExtendedKalmanFilter(sm.N_STATES, sm.N_MEAS, x0, f.initial_covariance(log), f.Q, f.R, gate=f.gate)
    out = np.empty((len(log), sm.N_STATES))
    for k in range(len(log)):
        if k > 0:
            u = (ds[k], dd[k], dt[k])
            ekf.predict(u, lambda x, u: sm.transition(x, u[0], u[1], u[2], f.eps),
                        lambda x, u: sm.transition_jacobian(x, u[0], u[1], u[2], f.eps))
        ekf.update(z[k], lambda x: sm.measurement(x, f.eps, f.offsets),
                   lambda x: sm.measurement_and_jacobian(x, f.eps, f.offsets)[1], valid=valid[k])
        out[k] = ekf.x
    return out
