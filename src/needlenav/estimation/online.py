"""On-line (step-by-step) pose estimation: one log row in, one tip-pose estimate out.

``est = make_online(params, name, seed)``; ``est.step(t, lengths, sensors, directions=None)
-> StepEstimate`` for each row as it arrives (the closed loop, CONTRACTS §6; live tracking,
§7). ``name`` is any filter :func:`needlenav.estimation.registry.make_filter` accepts for
``params.model``, or ``"geometric"`` (the thesis's geometric pose made causal, below).

Contract: for any :class:`~needlenav.estimation.data.InsertionLog`,
``[est.step(*row) for row in log]`` equals ``make_filter(params, name, seed).run(log)`` row for
row (position, quaternion up to sign, roll, pos_std; tests/test_online_estimation.py checks
it to 1e-9 for every filter, both needles, missing samples and 5-DoF axes), so ``needlenav
estimate`` on a recorded log reproduces what was estimated on line. How each filter is
shared between the two:

* ``ekf`` / ``ekf-thesis`` / ``ekf-fixed-k`` (the models' compiled EKFs): the batch is one
  compiled loop over the model's ``filter_row`` (``needles/*/ekf.py``); on line the same
  compiled ``filter_row`` is called once per step with the row's inputs (the encoder
  increments against the previous row, the sensors mapped into the insertion frame, the
  two-segment follow-the-leader lag from :class:`~.needles.spbn.ekf.FollowLag`);
* ``ekf-gated`` / ``ukf`` / ``pf``: the batch ``run`` is a loop over the filters' ``row``
  (:mod:`.filters.sequential`), and on line the adapters append each row's inputs
  (``extend``) instead of preparing the whole log;
* the frozen-sample removal and the confidence columns (:mod:`.filters.monitoring`) are
  causal: :class:`~.filters.monitoring.FrozenDetector` and
  :class:`~.filters.monitoring.ConfidenceMonitor` compute them row by row.

The start, on line: every filter initialises from the first row alone — which is what the
batch filters already do (the four-segment EKF's common roll fit and its prior use the
first row's sensors only; the two-segment EKF's P0 the first row's offset; the PF draws its
cloud from the seed), so no filter had to change its batch rule to be causal, and the
batch accuracy is unchanged. Each call returns the estimate of its own row.

5-DoF axes: whether a filter uses them is decided at the first step (``directions`` given
or not), as the batch decides it by the log having the columns; a later ``None`` is a row
of missing axes, axes arriving after a first step without them are bad input (the
filter's measurement layout is fixed), and filters that do not use them (``ekf``,
``ekf-thesis``) ignore them.

``geometric``: the thesis's method (4.42)-(4.47) looks ahead 12.5 mm of insertion for the
insertion direction and, for the two-segment needle, at the other sensor's *future* trace;
on line only the past exists, so :mod:`.needles.pbn4.geometric` and
:mod:`.needles.spbn.geometric` give causal variants (direction from the past 12.5 mm;
crossings from the past trace — for the four-segment needle, the current sample projected
on the plane where a trace has not crossed it yet; the two-segment leader's pose is
undefined while the rear has not reached its plane) — their batch twins
``run_geometric_online`` are the loops over the step; the offline method stays the
benches' ``geometric``.

Bad input (one-line :class:`~needlenav.errors.BadInputError`): a non-finite or
non-increasing ``t``, ``lengths`` not (N,) finite numbers, ``sensors`` not (N, 3) or a sensor
with some but not all coordinates missing, ``directions`` not (N, 3), an unknown name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ..errors import BadInputError
from .data import EstimationParams, InsertionLog, PoseTrack
from .filters import monitoring
from .filters.monitoring import ConfidenceMonitor, FrozenDetector, MonitoredFilter


@dataclass(frozen=True)
class StepEstimate:
    """One row's estimate: position ndarray(N, 3) segment tip positions (tracker frame, mm);
    quaternion ndarray(N, 4) tip orientation (w, x, y, z, torsion included); roll_deg
    ndarray(N) torsion phi_i; pos_std_mm ndarray(N) sqrt(trace) of the tip position
    covariance (NaN without one); k the filter's current steering coefficient (mm^-2) or None
    when it is not estimated; extras the row's further EST.csv columns (floats)."""

    t: float
    position: np.ndarray
    quaternion: np.ndarray
    roll_deg: np.ndarray
    pos_std_mm: np.ndarray
    k: float | None
    extras: dict = field(default_factory=dict)


class OnlineEstimator(Protocol):
    def step(self, t: float, lengths: np.ndarray, sensors: np.ndarray,
             directions: np.ndarray | None = None) -> StepEstimate: ...


def track_of(steps: list[StepEstimate]) -> PoseTrack:
    """The :class:`PoseTrack` (EST.csv) of a list of step estimates; extras as columns."""
    if not steps:
        raise BadInputError("no estimates: the log has no rows")
    keys = list(steps[0].extras)
    return PoseTrack(t=np.array([s.t for s in steps]), position=np.stack([s.position for s in steps]),
                     quaternion=np.stack([s.quaternion for s in steps]),
                     roll_deg=np.stack([s.roll_deg for s in steps]),
                     pos_std_mm=np.stack([s.pos_std_mm for s in steps]),
                     extras={k: np.array([s.extras.get(k, np.nan) for s in steps], dtype=float) for k in keys})


def run_online(est: OnlineEstimator, log: InsertionLog) -> list[StepEstimate]:
    """Feed every row of ``log`` to ``est``; the list of its estimates."""
    out = []
    for r in range(len(log)):
        d = None if log.directions is None else log.directions[r]
        out.append(est.step(float(log.t[r]), log.lengths[r], log.sensors[r], d))
    return out


class RowChecker:
    """Validates the rows of one insertion and turns each into a one-row InsertionLog."""

    def __init__(self, n_seg: int, source: str = "online"):
        self.n = n_seg
        self.source = source
        self.t_last = -math.inf
        self.rows = 0

    def row(self, t, lengths, sensors, directions=None) -> InsertionLog:
        where = f"{self.source}: row {self.rows}"
        try:
            t = float(t)
        except (TypeError, ValueError):
            raise BadInputError(f"{where}: t must be a number, got {t!r}") from None
        if not math.isfinite(t) or t <= self.t_last:
            raise BadInputError(f"{where}: t must be finite and strictly increasing "
                                f"(previous {self.t_last}, got {t})")
        L = self._array(lengths, (self.n,), where, "lengths")
        if not np.isfinite(L).all():
            raise BadInputError(f"{where}: lengths must be finite (encoder mm)")
        S = self._array(sensors, (self.n, 3), where, "sensors")
        fin = np.isfinite(S)
        valid = fin.all(axis=1)
        partial = fin.any(axis=1) & ~valid
        if partial.any():
            i = int(np.flatnonzero(partial)[0]) + 1
            raise BadInputError(f"{where}: sensor {i} is partly missing (a missing sample is a row of NaN)")
        S = np.where(valid[:, None], S, np.nan)
        D = None
        if directions is not None:
            D = self._array(directions, (self.n, 3), where, "directions")
            D = np.where(np.isfinite(D).all(axis=1)[:, None], D, np.nan)
        self.t_last = t
        self.rows += 1
        return InsertionLog(t=np.array([t]), lengths=L[None], sensors=S[None], valid=valid[None],
                            directions=None if D is None else D[None], source=self.source)

    @staticmethod
    def _array(a, shape, where, name) -> np.ndarray:
        try:
            a = np.asarray(a, dtype=float)
        except (TypeError, ValueError):
            raise BadInputError(f"{where}: {name} must be numbers") from None
        if a.shape != shape:
            raise BadInputError(f"{where}: {name} must have shape {shape}, got {a.shape}")
        return a


def _step_of(track: PoseTrack, k: float | None) -> StepEstimate:
    """Row 0 of a one-row track as a StepEstimate."""
    pos_std = (np.full(track.n_segments, np.nan) if track.pos_std_mm is None
               else np.asarray(track.pos_std_mm[0], dtype=float))
    return StepEstimate(t=float(track.t[0]), position=track.position[0], quaternion=track.quaternion[0],
                        roll_deg=track.roll_deg[0], pos_std_mm=pos_std, k=k,
                        extras={c: float(np.asarray(v)[0]) for c, v in track.extras.items()})


class _Base:
    """Row checking and the 5-DoF decision shared by the on-line estimators."""

    uses_directions = False

    def __init__(self, params: EstimationParams):
        self.params = params
        self.rows = RowChecker(params.n_segments)
        self.with_dir: bool | None = None

    def _row(self, t, lengths, sensors, directions) -> InsertionLog:
        row = self.rows.row(t, lengths, sensors, directions)
        if not self.uses_directions:
            return row if row.directions is None else InsertionLog(row.t, row.lengths, row.sensors, row.valid)
        if self.with_dir is None:
            self.with_dir = row.directions is not None
        elif row.directions is None and self.with_dir:
            row = InsertionLog(row.t, row.lengths, row.sensors, row.valid, np.full_like(row.sensors, np.nan))
        elif row.directions is not None and not self.with_dir:
            raise BadInputError(f"online: row {self.rows.rows - 1}: 5-DoF directions arrived after a first "
                                "row without them (start the estimator with directions, NaN where missing)")
        return row

    def step(self, t, lengths, sensors, directions=None) -> StepEstimate:
        return self.step_row(self._row(t, lengths, sensors, directions))


class Pbn4Online(_Base):
    """The four-segment EKF (:class:`~.needles.pbn4.ekf.Pbn4EKF`) one row at a time: its
    compiled ``filter_row`` with the row's inputs."""

    def __init__(self, filt):
        super().__init__(filt.params)
        from .needles.pbn4 import ekf as pe
        self.pe = pe
        self.f = filt
        self.Qs, self.Qc = filt.split_q()
        self.Q = self.Qc.copy()
        n = filt.n_state
        self.H = np.zeros((12, n))
        self.G = np.zeros((12, n))
        self.angle_rows = np.zeros(12, dtype=np.bool_)
        self.std = np.zeros(4)
        self.L_prev = None

    def step_row(self, row: InsertionLog) -> StepEstimate:
        f = self.f
        L, _, z, valid = f.inputs(row)
        first = self.L_prev is None
        if first:
            x0, P0, skip = f.initial(L, z, valid)
            self.x, self.P = x0.copy(), P0.copy()
            dlr, L_old = 0.0, L[0]
        else:
            skip = False
            dlr, L_old = float(L[0].min() - self.L_prev.min()), self.L_prev
        d2 = self.pe.filter_row(first, self.x, self.P, self.Q, self.Qs, self.Qc, f.R, dlr, L[0], L_old,
                                z[0], valid[0], f.k, f.eps, f.offsets, f.gate, skip, f.irate, f.ik,
                                self.H, self.G, self.angle_rows, self.std)
        self.L_prev = L[0]
        track = f.to_track(row.t, self.x[None].copy(), self.std[None].copy(), np.array([d2]))
        return _step_of(track, math.exp(self.x[f.ik]) if f.estimate_k else None)


class SpbnOnline(_Base):
    """The two-segment EKF (:class:`~.needles.spbn.ekf.SpbnEKF`) one row at a time: its
    compiled ``filter_row``, the lag of the coupling from :class:`~.needles.spbn.ekf.FollowLag`."""

    def __init__(self, filt):
        super().__init__(filt.params)
        from .needles.spbn import ekf as se
        from .needles.spbn import model as sm
        self.se, self.sm = se, sm
        self.f = filt
        self.G = np.zeros((1, sm.N_STATES))
        self.std = np.zeros(2)
        self.prev = None

    def step_row(self, row: InsertionLog) -> StepEstimate:
        f, se, sm = self.f, self.se, self.sm
        ds, dd, dt, z, valid, x0 = f.inputs(row)
        L = row.lengths[0]
        first = self.prev is None
        if first:
            self.x, self.P = x0.copy(), f.initial_covariance(row).copy()
            self.lag = se.FollowLag()
            ds = dd = dt = 0.0
        else:
            t_prev, L_prev = self.prev
            ds = float(L.min() - L_prev.min())
            dd = float((L[0] - L[1]) - (L_prev[0] - L_prev[1]))
            dt = float(row.t[0] - t_prev)
        lead_a, tau = self.lag.push(L)
        d2 = se.filter_row(first, self.x, self.P, f.Q, f.R, ds, dd, dt, z[0], valid[0], f.eps, f.offsets, f.gate,
                           lead_a, tau, f.r_c, f.leader == "state", self.G, self.std)
        self.prev = (float(row.t[0]), L.copy())
        xs = self.x[None].copy()
        track = sm.states_to_track(row.t, xs, f.eps, f.params.insertion_frame, self.std[None].copy(),
                                   extras={"k1_per_mm2": xs[:, sm.IK1], "nis": np.array([d2])})
        return _step_of(track, float(self.x[sm.IK1]))


class MonitoredOnline(_Base):
    """:class:`~.filters.monitoring.MonitoredFilter` one row at a time: frozen samples dropped
    before the inner filter sees them, the confidence columns from the row's d2."""

    def __init__(self, mf: MonitoredFilter, inner):
        super().__init__(inner.params)
        self.mf = mf
        self.inner = inner
        n = inner.params.n_segments
        self.frozen = FrozenDetector(n)
        self.monitor = ConfidenceMonitor(n, mf.monitor)

    def step_row(self, row: InsertionLog) -> StepEstimate:
        fr = self.frozen.row(row.lengths[0], row.sensors[0], row.valid[0])
        if fr.any():
            row = monitoring.without_samples(row, fr[None])
        est = self.inner.step_row(row)
        ex = dict(est.extras)
        d2row = ex.get("nis", ex.get("mahalanobis_d2"))
        if d2row is None:
            return est
        share, dof, acc = self.mf.row_inputs(float(d2row), row.valid[0])
        cols = self.monitor.row(float(row.lengths[0].min()), share, dof, acc, est.pos_std_mm, fr)
        cols.pop("nis")
        ex.update(cols)
        return StepEstimate(est.t, est.position, est.quaternion, est.roll_deg, est.pos_std_mm, est.k, ex)


class SequentialOnline(_Base):
    """A filter of :mod:`.filters.sequential` (gated EKF, UKF, PF) one row at a time: the
    adapter appends each row's inputs (``start`` / ``extend``), the filter's ``row`` runs it."""

    def __init__(self, filt):
        super().__init__(filt.params)
        self.filt = filt
        self.uses_directions = bool(filt.use_directions)
        n = filt.adapter.n_seg
        self.frozen = FrozenDetector(n)
        self.monitor = ConfidenceMonitor(n, filt.monitor)
        self.k = 0
        self._k_state = None
        from .needles.spbn.adapter import SpbnAdapter
        if isinstance(filt.adapter, SpbnAdapter):
            from .needles.spbn import model as sm
            self._k_state = sm.IK1

    def step_row(self, row: InsertionLog) -> StepEstimate:
        fr = self.frozen.row(row.lengths[0], row.sensors[0], row.valid[0])
        if fr.any():
            row = monitoring.without_samples(row, fr[None])
        ad, filt = self.filt.adapter, self.filt
        if self.k == 0:
            prep = ad.start(row)
            filt.begin(prep)
            z, valid, depth = prep.z[0], prep.valid[0], float(prep.depth[0])
        else:
            z, valid, depth = ad.extend(row)
        x, std, d2, dof, acc = filt.row(self.k, z, valid)
        self.k += 1
        cols = self.monitor.row(depth, d2, dof, acc, std, fr)
        track = ad.to_track(row.t, x[None], std[None], {c: np.array([v]) for c, v in cols.items()})
        return _step_of(track, None if self._k_state is None else float(x[self._k_state]))


def online_for(filt) -> OnlineEstimator:
    """The on-line form of a filter built by :func:`~.registry.make_filter`."""
    from .filters.sequential import _PoseFilterBase
    from .needles.pbn4.ekf import Pbn4EKF
    from .needles.spbn.ekf import SpbnEKF

    if isinstance(filt, MonitoredFilter):
        return MonitoredOnline(filt, online_for(filt.inner))
    if isinstance(filt, Pbn4EKF):
        return Pbn4Online(filt)
    if isinstance(filt, SpbnEKF):
        return SpbnOnline(filt)
    if isinstance(filt, _PoseFilterBase):
        return SequentialOnline(filt)
    raise BadInputError(f"no on-line form for {type(filt).__name__}")


def make_online(params: EstimationParams, name: str = "ekf", seed: int = 0) -> OnlineEstimator:
    """The on-line estimator ``name`` for ``params.model``: a filter of the registry (the same
    names as ``needlenav estimate --filter``) or ``"geometric"`` (the causal geometric pose)."""
    from .registry import get_model, make_filter

    if name == "geometric":
        model = get_model(params.model)
        if model.name == "pbn4":
            from .needles.pbn4.geometric import OnlineGeometricPbn4
            return OnlineGeometricPbn4(params)
        from .needles.spbn.geometric import OnlineGeometricSpbn
        return OnlineGeometricSpbn(params)
    return online_for(make_filter(params, name, seed))
