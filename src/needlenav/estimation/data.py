"""The estimation's data types: what a filter reads, what it returns, and its settings.

``InsertionLog`` (the tracker's samples, CONTRACTS §4 LOG.csv), ``PoseTrack`` (tip poses,
EST.csv and truth.csv), ``EstimationParams`` (PARAMS.toml, validated), ``Simulation`` and
``GeometricResult``. The file formats that read and write them live in ``needlenav.io``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import BadInputError

N_SEGMENTS = {"spbn": 2, "pbn4": 4}


@dataclass(frozen=True)
class EstimationParams:
    """Validated ``PARAMS.toml``.

    sensor_offsets_mm ndarray(N, 3); insertion_frame ndarray(4, 4) (tracker -> insertion);
    Qp, P0: ndarray(()) scalar or ndarray(n_states) (P0 None = model default);
    Qm_mm2: ndarray(()) or ndarray(3); initial_roll_deg float; gate float.
    """

    model: str
    radius_mm: float
    k: float
    sensor_offsets_mm: np.ndarray
    insertion_frame: np.ndarray = field(default_factory=lambda: np.eye(4))
    Qp: np.ndarray | None = None
    Qm_mm2: np.ndarray | None = None
    P0: np.ndarray | None = None
    initial_roll_deg: float = 0.0
    gate: float = 0.0
    coupling_deg: float | None = None
    simulation: dict = field(default_factory=dict)
    source: str = "<memory>"

    @property
    def n_segments(self) -> int:
        return N_SEGMENTS[self.model]

    def check_state_vector(self, name: str, n_states: int) -> np.ndarray | None:
        """``Qp`` or ``P0`` expanded to ndarray(n_states); BadInputError if of the wrong length."""
        v = getattr(self, name)
        if v is None:
            return None
        v = np.asarray(v, dtype=float)
        if v.ndim == 0:
            return np.full(n_states, float(v))
        if v.shape != (n_states,):
            raise BadInputError(f"{self.source}: [filter] {name}: must be a number or a list of "
                                f"{n_states} numbers (one per state of the {self.model} filter), "
                                f"got {v.shape[0]}")
        return v


@dataclass(frozen=True)
class InsertionLog:
    """One insertion: T rows, N segments.

    t ndarray(T) s; lengths ndarray(T, N) mm; sensors ndarray(T, N, 3) mm (tracker frame,
    NaN where missing); valid ndarray(T, N) bool; directions ndarray(T, N, 3) or None
    (unit sensor axes, NaN where missing).
    """

    t: np.ndarray
    lengths: np.ndarray
    sensors: np.ndarray
    valid: np.ndarray
    directions: np.ndarray | None = None
    source: str = "<memory>"

    @property
    def n_segments(self) -> int:
        return int(self.lengths.shape[1])

    def __len__(self) -> int:
        return int(self.t.shape[0])


@dataclass(frozen=True)
class PoseTrack:
    """Tip poses over time: t ndarray(T); position ndarray(T, N, 3) mm; quaternion
    ndarray(T, N, 4) (w, x, y, z); roll_deg ndarray(T, N); pos_std_mm ndarray(T, N) or None;
    extras: name -> ndarray(T) written after the contract's columns."""

    t: np.ndarray
    position: np.ndarray
    quaternion: np.ndarray
    roll_deg: np.ndarray
    pos_std_mm: np.ndarray | None = None
    extras: dict = field(default_factory=dict)

    @property
    def n_segments(self) -> int:
        return int(self.position.shape[1])


@dataclass(frozen=True)
class Simulation:
    """A simulated insertion: the log a tracker would give, the truth, and the parameters
    that reproduce it (``params.simulation`` holds the simulator's own settings)."""

    log: InsertionLog
    truth: PoseTrack
    params: EstimationParams


@dataclass(frozen=True)
class GeometricResult:
    """The geometric baseline's poses: ``track`` (tracker frame, NaN where undefined) and
    ``defined`` ndarray(T, N) bool (False where the method cannot define a pose)."""

    track: PoseTrack
    defined: np.ndarray
