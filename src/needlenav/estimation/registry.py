"""The needle models and their filters: one table for ``simulate``, ``estimate`` and the benches.

:data:`MODELS` is written out below and not changed afterwards. Each :class:`ModelEntry`
names its profiles (``simulate --profile``), its simulator, its geometric baseline and
its filters, ``name -> (params, seed) -> PoseFilter``:

* ``ekf`` — the model's own compiled EKF (:class:`~.needles.spbn.ekf.SpbnEKF`, k1 in its
  state; :func:`~.needles.pbn4.ekf.make_ekf` with ln k estimated on line) on the sensor positions, with frozen-sample removal
  and the confidence columns of :class:`~.filters.monitoring.MonitoredFilter`; 5-DoF axes
  in the log are not used;
* ``ekf-gated`` — the sequential, per-sensor gated EKF (:class:`~.filters.sequential.GatedEKF`)
  on the same model, with re-acquisition; uses the 5-DoF axes when the log has them;
* ``ekf-thesis`` — the thesis's filter as the thesis sets it, no tuning: for "spbn" Table
  4.1's Qp = 1e-9 (every state) and Qm = 1 mm^2, no follow-the-leader coupling
  (:func:`~.needles.spbn.ekf.make_thesis_ekf`); for "pbn4" the 15-state filter with §4.3.2's
  Qp = 1e-2 and Qm = 1 mm^2, none of our roll fixes (:func:`~.needles.pbn4.ekf.make_thesis_ekf`;
  the thesis has no table for the four-segment filter, these are its in-gel settings).
  It overrides the file's Qp / Qm_mm2 / coupling_deg / gate;
* ``ekf-fixed-k`` (pbn4 only) — ``ekf`` with the steering coefficient fixed at ``[needle] k``
  (the four-segment ``ekf`` estimates ln k on line since issue 15; kept for the comparison
  of docs/estimation_online.md);
* ``ukf``, ``pf`` — the sequential unscented and particle filters (``seed``: ``--seed``);
  they use the 5-DoF axes when the log has them.

``PoseFilter`` is any object with ``run(log: InsertionLog) -> PoseTrack`` (tracker frame,
one row per log row, CONTRACTS §4 columns; extra columns in ``PoseTrack.extras``).

A new model is one more entry (its name must be in :data:`needlenav.estimation.data.N_SEGMENTS`);
a new filter for a model one more line in its ``filters``. The implementations are
imported when first used (:class:`Lazy`), so ``needlenav --help`` does not load numba or
scipy.

Every filter has an on-line form, one row at a time (:func:`needlenav.estimation.online.make_online`).

``make_filter(params, name, seed)`` and ``get_model(name)`` raise ``BadInputError`` for
unknown names; a filter name that another model has but ``params.model`` lacks is bad
input ("not available for model …").
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Callable, Mapping, Protocol

from ..errors import BadInputError
from .data import N_SEGMENTS, EstimationParams, GeometricResult, InsertionLog, PoseTrack, Simulation


class PoseFilter(Protocol):
    def run(self, log: InsertionLog) -> PoseTrack: ...


def _resolve(ref: str) -> Any:
    """``"module:attr"`` of ``needlenav.estimation`` -> the object."""
    module, attr = ref.split(":")
    return getattr(importlib.import_module(f"{__package__}.{module}"), attr)


@dataclass(frozen=True)
class Lazy:
    """A function ``"module:attr"`` of ``needlenav.estimation``, imported on the first call."""

    ref: str

    def __call__(self, *args, **kwargs):
        return _resolve(self.ref)(*args, **kwargs)


@dataclass(frozen=True)
class Sequential:
    """``(params, seed) -> Filter(Adapter(params), seed)``: a filter of
    :mod:`.filters.sequential` on a model's adapter (``"module:attr"``)."""

    filter: str
    adapter: str

    def __call__(self, params: EstimationParams, seed: int = 0) -> PoseFilter:
        return _resolve(f"filters.sequential:{self.filter}")(_resolve(self.adapter)(params), seed)


@dataclass(frozen=True)
class ModelEntry:
    name: str
    n_segments: int
    profiles: tuple
    profile_help: str
    simulate: Callable[[str, float, int], Simulation]
    run_geometric: Callable[[InsertionLog, EstimationParams], GeometricResult]
    filters: Mapping[str, Callable[[EstimationParams, int], PoseFilter]]


MODELS: Mapping[str, ModelEntry] = MappingProxyType({
    "spbn": ModelEntry(
        name="spbn", n_segments=N_SEGMENTS["spbn"], profiles=("p1", "p2", "p3", "p4"),
        profile_help=("spbn: p1..p4 = the thesis's four insertions (k1 = 1.85e-4, 3.7e-4, "
                      "9.25e-4, 1.85e-4 mm^-2; 110 mm at 1 mm/s, 10 Hz)"),
        simulate=Lazy("needles.spbn.simulate:simulate_spbn"),
        run_geometric=Lazy("needles.spbn.geometric:run_geometric_spbn"),
        filters={
            "ekf": Lazy("needles.spbn.ekf:make_monitored_ekf"),
            "ekf-gated": Sequential("GatedEKF", "needles.spbn.adapter:SpbnAdapter"),
            "ukf": Sequential("PoseUKF", "needles.spbn.adapter:SpbnAdapter"),
            "pf": Sequential("PosePF", "needles.spbn.adapter:SpbnAdapter"),
            "ekf-thesis": Lazy("needles.spbn.ekf:make_thesis_ekf"),
        }),
    "pbn4": ModelEntry(
        name="pbn4", n_segments=N_SEGMENTS["pbn4"],
        profiles=("planar-c", "planar-s", "helix", "helix-tight", "paired"),
        profile_help=("pbn4: planar-c (C-curve, delta_H to 8 mm, k = 1.85e-4), planar-s (S-curve, "
                      "delta_H = 8 mm cos, k = 3.7e-4), helix (delta_V, delta_H = 6 mm sin/cos, period "
                      "60 mm, k = 3.7e-4), helix-tight (8 mm, period 40 mm, k = 9.25e-4), paired (2 mm, "
                      "period 80 mm, k = 9.25e-4: segments side by side); default planar-c"),
        simulate=Lazy("needles.pbn4.simulate:simulate"),
        run_geometric=Lazy("needles.pbn4.geometric:run_geometric_pbn4"),
        filters={
            "ekf": Lazy("needles.pbn4.ekf:make_monitored_ekf"),
            "ekf-gated": Sequential("GatedEKF", "needles.pbn4.adapter:Pbn4Adapter"),
            "ukf": Sequential("PoseUKF", "needles.pbn4.adapter:Pbn4Adapter"),
            "pf": Sequential("PosePF", "needles.pbn4.adapter:Pbn4Adapter"),
            "ekf-thesis": Lazy("needles.pbn4.ekf:make_thesis_ekf"),
            "ekf-fixed-k": Lazy("needles.pbn4.ekf:make_monitored_ekf_fixed_k"),
        }),
})

#: every filter name of the table, in its order (``estimate --filter``)
FILTER_NAMES = tuple(dict.fromkeys(f for m in MODELS.values() for f in m.filters))


def get_model(name: str) -> ModelEntry:
    if name not in MODELS:
        raise BadInputError(f"unknown model {name!r} (known: {', '.join(sorted(MODELS))})")
    return MODELS[name]


def make_filter(params: EstimationParams, name: str = "ekf", seed: int = 0) -> PoseFilter:
    """The filter ``name`` for ``params.model``; BadInputError if unknown or not available."""
    if name not in FILTER_NAMES:
        raise BadInputError(f"unknown filter {name!r} (known: {', '.join(FILTER_NAMES)})")
    filters = get_model(params.model).filters
    if name not in filters:
        raise BadInputError(f"filter {name!r} is not available for model {params.model!r} "
                            f"(available: {', '.join(filters) or 'none'})")
    return filters[name](params, seed)
