"""Registry of needle models and filters for pose estimation (``simulate``, ``estimate``, bench).

API — how to add a model (the four-segment ``pbn4`` goes here the same way)::

    MODELS["pbn4"] = ModelEntry(
        name="pbn4", n_segments=4,
        profiles=("planar", "helix", ...),             # names for `simulate --profile`
        profile_help="planar: ..., helix: ...",        # shown by `simulate --help`
        simulate=my_simulate,      # (profile: str, sigma_mm: float, seed: int) -> Simulation
        run_geometric=my_geom,     # (log: InsertionLog, params: EstimationParams) -> GeometricResult
    )
    FILTERS[("pbn4", "ekf")] = my_make_ekf   # (params: EstimationParams, seed: int) -> PoseFilter

and a new filter for an existing model is one line, e.g. ``FILTERS[("spbn", "ukf")] = f``.
``PoseFilter`` is any object with ``run(log: InsertionLog) -> PoseTrack`` (tracker frame,
one row per log row, CONTRACTS §4 columns; extra columns in ``PoseTrack.extras``).
Entries are callables that import their module lazily, so the CLI starts fast.
The model name must also be in ``needlenav.io.params.N_SEGMENTS`` (it is, for both).

``make_filter(params, name)`` and ``get_model(name)`` raise ``BadInputError`` for unknown
names; a registered filter name with no implementation for a model is bad input
"not available yet" (ekf, ukf and pf exist for both models).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

from ..errors import BadInputError
from .data import EstimationParams, GeometricResult, InsertionLog, PoseTrack, Simulation

FILTER_NAMES = ("ekf", "ukf", "pf")


class PoseFilter(Protocol):
    def run(self, log: InsertionLog) -> PoseTrack: ...


@dataclass(frozen=True)
class ModelEntry:
    name: str
    n_segments: int
    profiles: tuple
    profile_help: str
    simulate: Callable[[str, float, int], Simulation]
    run_geometric: Callable[[InsertionLog, EstimationParams], GeometricResult]


def _spbn_simulate(profile: str, sigma_mm: float, seed: int) -> Simulation:
    from .needles.spbn.simulate import simulate_spbn
    return simulate_spbn(profile, sigma_mm, seed)


def _spbn_geometric(log: InsertionLog, params: EstimationParams) -> GeometricResult:
    from .needles.spbn.geometric import run_geometric_spbn
    return run_geometric_spbn(log, params)


def _spbn_ekf(params: EstimationParams, seed: int = 0) -> PoseFilter:
    from .needles.spbn.ekf import SpbnEKF
    return SpbnEKF(params)


MODELS: dict[str, ModelEntry] = {
    "spbn": ModelEntry(
        name="spbn", n_segments=2, profiles=("p1", "p2", "p3", "p4"),
        profile_help=("spbn: p1..p4 = the thesis's four insertions (k1 = 1.85e-4, 3.7e-4, "
                      "9.25e-4, 1.85e-4 mm^-2; 110 mm at 1 mm/s, 10 Hz)"),
        simulate=_spbn_simulate, run_geometric=_spbn_geometric),
}

FILTERS: dict[tuple[str, str], Callable[[EstimationParams, int], PoseFilter]] = {
    ("spbn", "ekf"): _spbn_ekf,
}


# --- four-segment PBN (pbn4_*.py; issue 6) -------------------------------------------------
def _pbn4_simulate(profile: str, sigma_mm: float, seed: int) -> Simulation:
    from .needles.pbn4.simulate import simulate
    return simulate(profile, sigma_mm, seed)


def _pbn4_geometric(log: InsertionLog, params: EstimationParams) -> GeometricResult:
    from .needles.pbn4.geometric import run_geometric_pbn4
    return run_geometric_pbn4(log, params)


def _pbn4_ekf(params: EstimationParams, seed: int = 0) -> PoseFilter:
    from .needles.pbn4.ekf import make_ekf
    return make_ekf(params)


MODELS["pbn4"] = ModelEntry(
    name="pbn4", n_segments=4, profiles=("planar-c", "planar-s", "helix", "helix-tight", "paired"),
    profile_help=("pbn4: planar-c (C-curve, delta_H to 8 mm, k = 1.85e-4), planar-s (S-curve, "
                  "delta_H = 8 mm cos, k = 3.7e-4), helix (delta_V, delta_H = 6 mm sin/cos, period "
                  "60 mm, k = 3.7e-4), helix-tight (8 mm, period 40 mm, k = 9.25e-4), paired (2 mm, "
                  "period 80 mm, k = 9.25e-4: segments side by side); default planar-c"),
    simulate=_pbn4_simulate, run_geometric=_pbn4_geometric)
FILTERS[("pbn4", "ekf")] = _pbn4_ekf


# Issue 7 (estimation/pose_filters.py): the UKF and the particle filter for both models, and
# the models' EKFs made 5-DoF aware (a log with s{i}_ux.. goes through the gated sequential
# EKF on the same model) with the confidence columns of estimation/faults.py.
def _ukf(params: EstimationParams, seed: int = 0) -> PoseFilter:
    from .filters.sequential import PoseUKF
    return PoseUKF(params, seed)


def _pf(params: EstimationParams, seed: int = 0) -> PoseFilter:
    from .filters.sequential import PosePF
    return PosePF(params, seed)


def _direction_aware(make_ekf):
    def make(params: EstimationParams, seed: int = 0) -> PoseFilter:
        from .filters.sequential import DirectionAwareEKF
        return DirectionAwareEKF(make_ekf(params, seed), params, seed)
    return make


for _m in ("spbn", "pbn4"):
    FILTERS[(_m, "ukf")] = _ukf
    FILTERS[(_m, "pf")] = _pf
    if (_m, "ekf") in FILTERS:
        FILTERS[(_m, "ekf")] = _direction_aware(FILTERS[(_m, "ekf")])


def get_model(name: str) -> ModelEntry:
    if name not in MODELS:
        raise BadInputError(f"unknown model {name!r} (known: {', '.join(sorted(MODELS))})")
    return MODELS[name]


def make_filter(params: EstimationParams, name: str = "ekf", seed: int = 0) -> PoseFilter:
    """The filter ``name`` for ``params.model``; BadInputError if unknown or not available."""
    if name not in FILTER_NAMES:
        raise BadInputError(f"--filter: unknown filter {name!r} (known: {', '.join(FILTER_NAMES)})")
    get_model(params.model)
    key = (params.model, name)
    if key not in FILTERS:
        have = sorted(f for (m, f) in FILTERS if m == params.model)
        raise BadInputError(f"--filter {name}: not available yet for model {params.model!r} "
                            f"(available: {', '.join(have) or 'none'})")
    return FILTERS[key](params, seed)
