"""What a needle model offers the generic sequential filters of
:mod:`needlenav.estimation.filters.sequential` (gated EKF, UKF, particle filter).

A model's *adapter* (``needles/spbn/adapter.py``, ``needles/pbn4/adapter.py``) takes the
validated :class:`~needlenav.estimation.data.EstimationParams`, turns a log into per-row
inputs (:meth:`NeedleAdapter.prepare`), and gives the filters the model's process and
measurement functions, one state at a time for the EKF and in compiled batches over many
states (sigma points, particles). Measurements are the sensor positions in the insertion
frame, followed — when the log has them — by the 5-DoF sensor axes of
:mod:`needlenav.estimation.needles.five_dof` (``with_dir``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..data import EstimationParams, InsertionLog, PoseTrack


@dataclass
class Prepared:
    """Per-log arrays of an adapter: z ndarray(T, m) measurements (insertion frame), valid
    ndarray(T, m) bool, x0 ndarray(n), P0 ndarray(n, n), with_dir (the rows after the
    positions are 5-DoF axes), skip_first (the first row's update is already in x0, P0),
    depth ndarray(T) mm (insertion depth for the confidence columns)."""

    z: np.ndarray
    valid: np.ndarray
    x0: np.ndarray
    P0: np.ndarray
    with_dir: bool
    skip_first: bool
    depth: np.ndarray


class NeedleAdapter(Protocol):
    """The model side of the sequential filters. ``k`` is a row of the prepared log;
    ``f``/``F``/``propagate``/``Q_at`` predict *into* row k (k >= 1)."""

    params: EstimationParams
    n_seg: int                    # segments (sensors), N
    n: int                        # states
    angle_states: np.ndarray      # ndarray(n) bool: states wrapped to (-pi, pi]
    position_states: np.ndarray   # int ndarray: states freed on re-acquisition
    Q: np.ndarray                 # ndarray(n, n) process noise (nominal)
    R: np.ndarray                 # ndarray(m, m) measurement noise, set by ``prepare``
    constant_q: bool              # Q_at(k) is Q for every k
    default_particles: int        # the particle filter's default cloud size

    def prepare(self, log: InsertionLog) -> Prepared: ...
    def sensor_rows(self, j: int, with_dir: bool) -> np.ndarray: ...
    def Q_at(self, k: int) -> np.ndarray: ...
    def Q_sqrt_at(self, k: int) -> np.ndarray: ...
    def f(self, x: np.ndarray, k: int) -> np.ndarray: ...
    def F(self, x: np.ndarray, k: int) -> np.ndarray: ...
    def propagate(self, X: np.ndarray, k: int) -> np.ndarray: ...
    def measure(self, X: np.ndarray, with_dir: bool) -> np.ndarray: ...
    def h_jac(self, x: np.ndarray, with_dir: bool) -> tuple[np.ndarray, np.ndarray]: ...
    def tips(self, X: np.ndarray) -> np.ndarray: ...
    def tip_jacobian(self, x: np.ndarray) -> np.ndarray: ...
    def coupling(self, k: int, x: np.ndarray) -> tuple[np.ndarray, float] | None: ...  # x: current estimate
    def to_track(self, t: np.ndarray, xs: np.ndarray, stds: np.ndarray, extras: dict) -> PoseTrack: ...
