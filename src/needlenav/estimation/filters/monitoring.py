"""EM tracking faults seen by the filters: gating, frozen sensors, confidence.

Real EM tracking near metal throws outliers, drops samples (one coil or the whole
tracker) and occasionally freezes (a coil that repeats its last reading). This module
gives the filters what they need to survive them and to say when they could not. (Logs
with such faults are made for studies by :mod:`needlenav.bench.estimation.faults`.)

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


class MonitoredFilter:
    """Wraps any pose filter whose ``run`` reports a per-row d2 in ``extras`` (``nis`` or
    ``mahalanobis_d2``) with frozen-sensor removal and the confidence columns; its gate is
    ``params.gate`` on the whole row (0 = off), so ``rejected`` counts the row's samples.

    Used for filters that do their own loop (the models' EKFs, ``--filter ekf``); the filters
    of :mod:`.sequential` gate per sensor and produce the columns themselves.
    """

    def __init__(self, inner, gate: float = 0.0, monitor: MonitorParams = MonitorParams()):
        self.inner = inner
        self.gate = float(gate)
        self.monitor = monitor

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
