"""The result of planning an entry area: candidates (one per entry point with a path) and failures.

plan.json (CONTRACTS §3) is this written out, by :mod:`needlenav.io.plan_json`, which also
reads it back into these types. It keeps neither ``entry_index`` nor ``info`` nor a
failure's ``timing_s``: in a plan read back, ``entry_index`` is the position in its list and
``info`` is empty.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: the metrics of every candidate (CONTRACTS §3), computed by :mod:`needlenav.planning.metrics`
METRIC_KEYS = ("length_mm", "normalized_length_pct", "d_min_mm", "d_mean_mm", "k_max_per_mm", "cost")


@dataclass(frozen=True, eq=False)
class Candidate:
    """The verified best path of one entry point; ``metrics`` has the keys of
    :data:`METRIC_KEYS`."""

    entry_index: int
    entry: np.ndarray  # ndarray(3)
    target: np.ndarray  # ndarray(3)
    points: np.ndarray  # ndarray(N,3), spacing <= 0.5 mm
    curve: object | None  # NurbsCurve or None
    metrics: dict
    timing_s: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class Failure:
    entry_index: int
    entry: np.ndarray
    reason: str
    timing_s: dict = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class Plan:
    """A ranked plan (CONTRACTS §3): ``candidates`` best first (lowest F_cost)."""

    query: dict  # entry (EP0), entry_radius_mm, target, planner, seed
    needle: dict  # kmax_per_mm, diameter_mm
    scene: dict  # source, brain, labels, voxel_size_mm
    candidates: tuple = ()
    failures: tuple = ()
    timing_s: dict = field(default_factory=dict)
    notes: tuple = ()

    @property
    def best(self) -> Candidate | None:
        return self.candidates[0] if self.candidates else None

    @property
    def feasible(self) -> bool:
        return bool(self.candidates)
