"""EM tracking faults seen by the filters: gating, frozen sensors, confidence.

Real EM tracking near metal throws outliers, drops samples (one coil or the whole
tracker) and occasionally freezes (a coil that repeats its last reading). This module
gives the filters what they need to survive them and to say when they could not. (Logs
with such faults are made for studies by :mod:`needlenav.estimation.faults`.)

Detection:

* Gating: each sensor sample's Mahalanobis distance squared d2 = y^T S^-1 y against the
  filter's predictive distribution is compared with the chi-square quantile
  ``chi2.ppf(1 - p_false, dof)`` (dof = the sample's rows: 3 for a position, 6 with a
  5-DoF direction); above it the sample is rejected (:func:`gate_threshold`). Per sensor,
  not per row, so one bad coil does not discard the good one's sample.
* Re-acquisition: a sensor rejected ``reacquire_after`` times in a row means the filter,
  not the sensor, is probably wrong (or the tracker frame moved); the position states'
  variance is increased by the mean square of the sample's position residual and the
  sample is accepted (the filters in :mod:`.sequential` do this; heading, k1 and torsion
  keep their covariance so one jump cannot corrupt them), and the rows are flagged — the
  filter cannot diverge silently behind its own gate.
* Frozen sensor (:func:`detect_frozen`): a reading identical to the previous one (to
  ``1e-9`` mm) while the encoders advance is a frozen coil, not a needle standing still;
  such samples are treated as missing.
* Confidence (:func:`confidence_columns`): a row is flagged low-confidence when any of
  (a) a sensor was rejected ``reacquire_after`` times in a row, (b) no sensor sample has
  been accepted over the last ``max_blind_mm`` of insertion (dead reckoning on the
  encoders only), (c) the windowed normalised innovation squared is inconsistent (its
  mean over the last ``window`` accepted samples above the chi-square 99.9 % bound:
  model mismatch, the usual early sign of divergence), (d) the tip position std exceeds
  ``max_pos_std_mm``.

The extra EST.csv columns (CONTRACTS §4 allows them after the fixed ones):
``rejected`` (sensor samples rejected in the row), ``frozen`` (samples dropped as frozen),
``nis`` (sum of d2 of the row's accepted samples), ``low_confidence`` (0/1).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.stats import chi2

from ..data import InsertionLog

DEFAULT_P_FALSE = 1e-3


@dataclass(frozen=True)
class MonitorParams:
    """Detection settings (module docstring); p_false: false-rejection probability of the gate."""

    p_false: float = DEFAULT_P_FALSE
    reacquire_after: int = 10
    max_blind_mm: float = 2.0
    window: int = 50
    max_pos_std_mm: float = 1.0


def gate_threshold(dof: int, p_false: float = DEFAULT_P_FALSE) -> float:
    """chi2 quantile: the d2 above which a sample with ``dof`` rows is rejected (0 = off)."""
    if p_false <= 0:
        return 0.0
    return float(chi2.ppf(1.0 - p_false, dof))


def detect_frozen(log: InsertionLog, tol_mm: float = 1e-9, min_advance_mm: float = 1e-6) -> np.ndarray:
    """ndarray(T, N) bool: samples equal to the sensor's previous present reading (to
    ``tol_mm`` per axis) while that segment's encoder advanced by more than ``min_advance_mm``
    (a frozen stretch repeats one value, so comparing with the previous present sample —
    frozen or not — finds all of it)."""
    T, N = log.valid.shape
    frozen = np.zeros((T, N), dtype=bool)
    for i in range(N):
        rows = np.flatnonzero(log.valid[:, i])
        if rows.size < 2:
            continue
        p = log.sensors[rows, i]
        same = np.all(np.abs(np.diff(p, axis=0)) <= tol_mm, axis=1)
        moved = np.abs(np.diff(log.lengths[rows, i])) > min_advance_mm
        frozen[rows[1:][same & moved], i] = True
    return frozen


def without_samples(log: InsertionLog, mask: np.ndarray) -> InsertionLog:
    """``log`` with the samples in ``mask`` ndarray(T, N) (a subset of ``log.valid``) missing."""
    sensors = log.sensors.copy()
    sensors[mask] = np.nan
    directions = None
    if log.directions is not None:
        directions = log.directions.copy()
        directions[mask] = np.nan
    return replace(log, sensors=sensors, valid=log.valid & ~mask, directions=directions)


def drop_samples(log: InsertionLog, mask: np.ndarray) -> InsertionLog:
    """``log`` with the samples in ``mask`` ndarray(T, N) made missing (a sensor keeps at least
    its first present sample so the log stays valid)."""
    mask = np.asarray(mask, dtype=bool) & log.valid
    for i in range(log.n_segments):
        if mask[:, i].sum() == log.valid[:, i].sum():
            mask[np.flatnonzero(log.valid[:, i])[0], i] = False
    return without_samples(log, mask)


def confidence_columns(depth_mm: np.ndarray, d2: np.ndarray, dof: np.ndarray, accepted: np.ndarray,
                       pos_std_mm: np.ndarray | None, frozen: np.ndarray | None = None,
                       params: MonitorParams = MonitorParams()) -> dict:
    """The extra EST.csv columns (module docstring) from per-sample gating results.

    depth_mm ndarray(T) insertion depth; d2, dof ndarray(T, N) Mahalanobis distance squared
    and rows of each sensor sample (dof 0 = no sample); accepted ndarray(T, N) bool;
    pos_std_mm ndarray(T, N) or None; frozen ndarray(T, N) bool or None.
    Returns {"rejected", "frozen", "nis", "low_confidence"} -> ndarray(T).
    """
    d2 = np.asarray(d2, dtype=float)
    dof = np.asarray(dof, dtype=int)
    present = dof > 0
    accepted = np.asarray(accepted, dtype=bool) & present
    rejected = present & ~accepted
    T, N = d2.shape
    low = np.zeros(T, dtype=bool)
    # (a) runs of consecutive rejections of one sensor (a row without that sensor's sample
    # neither extends nor ends its run)
    idx = np.arange(T)
    for i in range(N):
        rows = np.flatnonzero(present[:, i])
        if rows.size == 0:
            continue
        rej = rejected[rows, i]
        last_ok = np.maximum.accumulate(np.where(~rej, np.arange(rows.size), -1))
        run = np.where(rej, np.arange(rows.size) - last_ok, 0)
        hit = np.zeros(T, dtype=int)
        hit[rows] = run
        # carry the run over rows without a sample of this sensor
        filled = np.maximum.accumulate(np.where(present[:, i], idx, -1))
        run_row = np.where(filled >= 0, hit[np.maximum(filled, 0)], 0)
        low |= run_row >= params.reacquire_after
    # (b) blind stretches: depth since the last row with an accepted sample
    any_ok = accepted.any(axis=1)
    last = np.maximum.accumulate(np.where(any_ok, idx, -1))
    ref = np.where(last >= 0, depth_mm[np.maximum(last, 0)], depth_mm[0])
    low |= (depth_mm - ref) > params.max_blind_mm
    # (c) windowed NIS consistency over the accepted samples
    nis_row = np.where(accepted, d2, 0.0).sum(axis=1)
    dof_row = np.where(accepted, dof, 0).sum(axis=1)
    W = params.window
    cs_n = np.concatenate([[0.0], np.cumsum(nis_row)])
    cs_d = np.concatenate([[0], np.cumsum(dof_row)])
    if T >= W:
        tot_d = cs_d[W:] - cs_d[:-W]
        tot_n = cs_n[W:] - cs_n[:-W]
        bound = np.full(tot_d.shape, np.inf)
        has = tot_d > 0
        if has.any():
            u, inv = np.unique(tot_d[has], return_inverse=True)
            bound[has] = chi2.ppf(0.999, u)[inv]
        low[W - 1:] |= tot_n > bound
    # (d) the filter's own uncertainty
    if pos_std_mm is not None:
        low |= np.nan_to_num(np.asarray(pos_std_mm, dtype=float), nan=np.inf).max(axis=1) > params.max_pos_std_mm
    fr = np.zeros(T) if frozen is None else np.asarray(frozen, dtype=bool).sum(axis=1).astype(float)
    return {"rejected": rejected.sum(axis=1).astype(float), "frozen": fr,
            "nis": nis_row, "low_confidence": low.astype(float)}


class FrozenDetector:
    """:func:`detect_frozen` row by row (it is causal): ``row(lengths ndarray(N), sensors
    ndarray(N, 3), valid ndarray(N)) -> frozen ndarray(N) bool`` against each sensor's previous
    present reading (frozen or not) and the encoder length it was read at."""

    def __init__(self, n_seg: int, tol_mm: float = 1e-9, min_advance_mm: float = 1e-6):
        self.last_p = np.full((n_seg, 3), np.nan)
        self.last_l = np.full(n_seg, np.nan)
        self.seen = np.zeros(n_seg, dtype=bool)
        self.tol, self.min_adv = float(tol_mm), float(min_advance_mm)

    def row(self, lengths: np.ndarray, sensors: np.ndarray, valid: np.ndarray) -> np.ndarray:
        same = np.all(np.abs(sensors - self.last_p) <= self.tol, axis=1)
        moved = np.abs(lengths - self.last_l) > self.min_adv
        frozen = valid & self.seen & same & moved
        self.last_p[valid] = sensors[valid]
        self.last_l[valid] = lengths[valid]
        self.seen |= valid
        return frozen


class ConfidenceMonitor:
    """:func:`confidence_columns` row by row (every rule of it is causal; tests check the two
    agree): ``row(depth, d2, dof, accepted, pos_std, frozen) -> {"rejected", "frozen", "nis",
    "low_confidence"}`` (floats) for one row, d2/dof/accepted/pos_std/frozen ndarray(N). The
    windowed NIS keeps running sums in the same order as the batch's ``cumsum``, so the
    comparison with the chi-square bound sees the same numbers."""

    def __init__(self, n_seg: int, params: MonitorParams = MonitorParams()):
        self.params = params
        self.k = 0
        self.run = np.zeros(n_seg, dtype=int)
        self.depth0 = None
        self.ref_depth = None
        W = params.window
        self.cs_n = [0.0] * (W + 1)     # ring of the last W + 1 running sums (cumsum order)
        self.cs_d = [0] * (W + 1)
        self.bounds: dict = {}

    def _bound(self, dof: int) -> float:
        if dof not in self.bounds:
            self.bounds[dof] = float(chi2.ppf(0.999, dof))
        return self.bounds[dof]

    def row(self, depth: float, d2, dof, accepted, pos_std=None, frozen=None) -> dict:
        p = self.params
        d2 = np.asarray(d2, dtype=float)
        dof = np.asarray(dof, dtype=int)
        present = dof > 0
        accepted = np.asarray(accepted, dtype=bool) & present
        rejected = present & ~accepted
        if self.depth0 is None:
            self.depth0 = float(depth)
        # (a) runs of consecutive rejections, carried over rows without the sensor's sample
        self.run = np.where(present, np.where(rejected, self.run + 1, 0), self.run)
        low = bool((self.run >= p.reacquire_after).any())
        # (b) blind stretch since the last row with an accepted sample
        if accepted.any():
            self.ref_depth = float(depth)
        ref = self.depth0 if self.ref_depth is None else self.ref_depth
        low |= (depth - ref) > p.max_blind_mm
        # (c) windowed NIS over the accepted samples
        nis_row = float(np.where(accepted, d2, 0.0).sum())
        dof_row = int(np.where(accepted, dof, 0).sum())
        W = p.window
        k = self.k
        self.cs_n[(k + 1) % (W + 1)] = self.cs_n[k % (W + 1)] + nis_row
        self.cs_d[(k + 1) % (W + 1)] = self.cs_d[k % (W + 1)] + dof_row
        if k >= W - 1:
            tot_d = self.cs_d[(k + 1) % (W + 1)] - self.cs_d[(k + 1 - W) % (W + 1)]
            tot_n = self.cs_n[(k + 1) % (W + 1)] - self.cs_n[(k + 1 - W) % (W + 1)]
            if tot_d > 0:
                low |= tot_n > self._bound(tot_d)
        # (d) the filter's own uncertainty
        if pos_std is not None:
            low |= bool(np.nan_to_num(np.asarray(pos_std, dtype=float), nan=np.inf).max() > p.max_pos_std_mm)
        self.k = k + 1
        fr = 0.0 if frozen is None else float(np.asarray(frozen, dtype=bool).sum())
        return {"rejected": float(rejected.sum()), "frozen": fr, "nis": nis_row, "low_confidence": float(low)}


class MonitoredFilter:
    """Wraps any pose filter whose ``run`` reports a per-row d2 in ``extras`` (``nis`` or
    ``mahalanobis_d2``) with frozen-sensor removal and the confidence columns; its gate is
    ``params.gate`` on the whole row (0 = off), so ``rejected`` counts the row's samples.

    Used for filters that do their own loop (the models' EKFs, ``--filter ekf``); the filters
    of :mod:`.sequential` gate per sensor and produce the columns themselves. On line, the
    same per row: :meth:`row_columns` (with :class:`FrozenDetector` and
    :class:`ConfidenceMonitor`; ``needlenav.estimation.online``).
    """

    def __init__(self, inner, gate: float = 0.0, monitor: MonitorParams = MonitorParams()):
        self.inner = inner
        self.gate = float(gate)
        self.monitor = monitor

    def row_inputs(self, d2row: float, present: np.ndarray):
        """(d2 share ndarray(N), dof ndarray(N), accepted ndarray(N)) of one row, as :meth:`run`."""
        dof = np.where(present, 3, 0)
        row_rej = (self.gate > 0) & (d2row > self.gate)
        accepted = present & ~row_rej
        share = np.where(present, d2row / max(int(present.sum()), 1), 0.0)
        return share, dof, accepted

    def run(self, log: InsertionLog):
        frozen = detect_frozen(log)
        clean = drop_samples(log, frozen) if frozen.any() else log
        track = self.inner.run(clean)
        ex = dict(track.extras)
        d2row = ex.get("nis", ex.get("mahalanobis_d2"))
        if d2row is None:
            return track
        d2row = np.asarray(d2row, dtype=float)
        present = clean.valid
        dof = np.where(present, 3, 0)
        row_rej = (self.gate > 0) & (d2row > self.gate)
        accepted = present & ~row_rej[:, None]
        # the row's d2 is shared among its samples in proportion to their rows
        share = np.where(present, d2row[:, None] / np.maximum(present.sum(axis=1, keepdims=True), 1), 0.0)
        cols = confidence_columns(clean.lengths.min(axis=1), share, dof, accepted, track.pos_std_mm,
                                  frozen, self.monitor)
        cols.pop("nis")  # the inner filter's own per-row d2 column stays as it is
        ex.update(cols)
        return replace(track, extras=ex)
