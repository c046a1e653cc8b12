"""Estimation parameters (``PARAMS.toml``, CONTRACTS §4): read, validate, write.

::

    model = "spbn"                      # or "pbn4"
    [needle]
    radius_mm = 1.25                    # R_n, mm (> 0)
    k = 1.85e-4                         # steering coefficient mm^-2 (initial value when estimated)
    sensor_offsets_mm = [[-1.0, 0.6, 0.0], [-1.0, -0.6, 0.0]]   # N x 3, per segment, tip frame
    [frame]
    insertion_frame = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]  # M: p_insertion = M p_tracker
    [filter]
    Qp = 1e-9                           # scalar or one per state (filter units: mm, rad, s, mm^-2)
    Qm_mm2 = 1.0                        # scalar or one per axis (3)

Optional ``[filter]`` keys beyond the contract's (documented in docs/estimation.md):
``P0`` (initial covariance diagonal: scalar or one per state), ``initial_roll_deg``
(initial torsion guess of every segment, degrees, default 0), ``gate`` (Mahalanobis
distance-squared gate, 0 = off), ``coupling_deg`` (std of the follow-the-leader torsion
coupling of the two-segment filter, degrees; 0 = off, the thesis's plain filter). ``[frame]`` and ``[filter]`` may be omitted (identity
frame, the model's default filter). Other top-level tables (``[simulation]``) are kept
as raw data and otherwise ignored; an unknown key inside ``[needle]``, ``[frame]`` or
``[filter]`` is bad input, as are an unknown model, a missing required key, a value of
the wrong shape or type, and an ``insertion_frame`` that is not a rigid transform
(rotation orthonormal with det +1 to 1e-6, last row 0 0 0 1) — a scaled or sheared
frame would silently change the needle's geometry.

The number of segments per model is :data:`N_SEGMENTS` (``spbn``: 2, ``pbn4``: 4); the
per-state lengths of ``Qp``/``P0`` are checked by the model's filter, which knows its
state size (see ``needlenav.estimation.registry``).

``[live]`` (live tracking, CONTRACTS §7) is read by :func:`read_live_settings` only, so the
estimation parameters stay what they were: ``sensor_devices = ["…", …]`` names the
OpenIGTLink TRANSFORM device of each segment's sensor (default ``Sensor{i}ToTracker``).
"""

from __future__ import annotations

import math
import os
import tomllib
from pathlib import Path

import numpy as np
import tomli_w

from ..errors import BadInputError
from ..estimation.data import N_SEGMENTS, EstimationParams
from .atomic import write_text

_NEEDLE_KEYS = {"radius_mm", "k", "sensor_offsets_mm"}
_FRAME_KEYS = {"insertion_frame"}
_FILTER_KEYS = {"Qp", "Qm_mm2", "P0", "initial_roll_deg", "gate", "coupling_deg"}


def _number(value, where: str, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise BadInputError(f"{where}: must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise BadInputError(f"{where}: must be finite, got {value!r}")
    if positive and not v > 0:
        raise BadInputError(f"{where}: must be > 0, got {value!r}")
    if nonneg and v < 0:
        raise BadInputError(f"{where}: must be >= 0, got {value!r}")
    return v


def _array(value, where: str, shape: tuple | None = None) -> np.ndarray:
    def flat_ok(v):
        if isinstance(v, list):
            return all(flat_ok(e) for e in v)
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    if not flat_ok(value):
        raise BadInputError(f"{where}: must be numbers (a nested list of numbers), got {value!r}")
    try:
        a = np.array(value, dtype=float)
    except ValueError:
        raise BadInputError(f"{where}: ragged list, expected shape {shape}") from None
    if shape is not None and a.shape != shape:
        raise BadInputError(f"{where}: expected shape {list(shape)}, got {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise BadInputError(f"{where}: must be finite numbers")
    return a


def _scalar_or_vector(value, where: str, sizes: tuple | None = None) -> np.ndarray:
    if isinstance(value, list):
        a = _array(value, where)
        if a.ndim != 1 or (sizes is not None and a.shape[0] not in sizes):
            raise BadInputError(f"{where}: must be a number or a list of {' or '.join(map(str, sizes or ()))}"
                                f" numbers, got shape {list(a.shape)}")
    else:
        a = np.array(_number(value, where))
    if np.any(a < 0):
        raise BadInputError(f"{where}: variances must be >= 0")
    return a


def _table(doc: dict, name: str, allowed: set, source: str, required: bool) -> dict:
    if name not in doc:
        if required:
            raise BadInputError(f"{source}: missing table [{name}]")
        return {}
    tab = doc[name]
    if not isinstance(tab, dict):
        raise BadInputError(f"{source}: '{name}' must be a table [{name}]")
    for key in tab:
        if key not in allowed:
            raise BadInputError(f"{source}: [{name}] unknown key '{key}' (allowed: {', '.join(sorted(allowed))})")
    return tab


def parse_params(doc: dict, source: str = "<memory>") -> EstimationParams:
    """Validate a parsed TOML document into :class:`EstimationParams`."""
    if "model" not in doc:
        raise BadInputError(f"{source}: missing key 'model' (one of {', '.join(N_SEGMENTS)})")
    model = doc["model"]
    if not isinstance(model, str) or model not in N_SEGMENTS:  # a list/table is unhashable: check the type first
        raise BadInputError(f"{source}: model: unknown model {model!r} (known: {', '.join(N_SEGMENTS)})")
    n = N_SEGMENTS[model]
    needle = _table(doc, "needle", _NEEDLE_KEYS, source, required=True)
    for key in ("radius_mm", "k", "sensor_offsets_mm"):
        if key not in needle:
            raise BadInputError(f"{source}: [needle] missing key '{key}'")
    radius = _number(needle["radius_mm"], f"{source}: [needle] radius_mm", positive=True)
    k = _number(needle["k"], f"{source}: [needle] k")
    offsets = _array(needle["sensor_offsets_mm"], f"{source}: [needle] sensor_offsets_mm", (n, 3))
    frame_t = _table(doc, "frame", _FRAME_KEYS, source, required=False)
    M = np.eye(4)
    if "insertion_frame" in frame_t:
        where = f"{source}: [frame] insertion_frame"
        M = _array(frame_t["insertion_frame"], where, (4, 4))
        Rm = M[:3, :3]
        if not np.allclose(M[3], [0, 0, 0, 1], atol=1e-9):
            raise BadInputError(f"{where}: last row must be [0, 0, 0, 1], got {M[3].tolist()}")
        if not np.allclose(Rm @ Rm.T, np.eye(3), atol=1e-6) or np.linalg.det(Rm) < 0:
            raise BadInputError(f"{where}: the 3x3 part must be a rotation (orthonormal, det +1)")
    filt = _table(doc, "filter", _FILTER_KEYS, source, required=False)
    Qp = _scalar_or_vector(filt["Qp"], f"{source}: [filter] Qp") if "Qp" in filt else None
    Qm = _scalar_or_vector(filt["Qm_mm2"], f"{source}: [filter] Qm_mm2", (3,)) if "Qm_mm2" in filt else None
    if Qm is not None and np.any(Qm <= 0):
        raise BadInputError(f"{source}: [filter] Qm_mm2: must be > 0")
    P0 = _scalar_or_vector(filt["P0"], f"{source}: [filter] P0") if "P0" in filt else None
    roll0 = _number(filt.get("initial_roll_deg", 0.0), f"{source}: [filter] initial_roll_deg")
    gate = _number(filt.get("gate", 0.0), f"{source}: [filter] gate", nonneg=True)
    coupling = (_number(filt["coupling_deg"], f"{source}: [filter] coupling_deg", nonneg=True)
                if "coupling_deg" in filt else None)
    sim = doc.get("simulation", {})
    return EstimationParams(model=model, radius_mm=radius, k=k, sensor_offsets_mm=offsets,
                            insertion_frame=M, Qp=Qp, Qm_mm2=Qm, P0=P0, initial_roll_deg=roll0,
                            gate=gate, coupling_deg=coupling, simulation=sim if isinstance(sim, dict) else {}, source=source)


def read_params(path: str | os.PathLike) -> EstimationParams:
    """Read and validate ``PARAMS.toml``."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise BadInputError(f"{path}: parameter file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise BadInputError(f"{path}: not valid TOML: {' '.join(str(exc).split())}") from None
    except OSError as exc:
        raise BadInputError(f"{path}: cannot read: {exc}") from None
    return parse_params(doc, str(path))


def params_to_dict(p: EstimationParams) -> dict:
    """The TOML document of ``p`` (inverse of :func:`parse_params`)."""
    def lst(a):
        a = np.asarray(a, dtype=float)
        return float(a) if a.ndim == 0 else a.tolist()

    doc: dict = {"model": p.model,
                 "needle": {"radius_mm": float(p.radius_mm), "k": float(p.k),
                            "sensor_offsets_mm": lst(p.sensor_offsets_mm)},
                 "frame": {"insertion_frame": lst(p.insertion_frame)}}
    filt: dict = {}
    if p.Qp is not None:
        filt["Qp"] = lst(p.Qp)
    if p.Qm_mm2 is not None:
        filt["Qm_mm2"] = lst(p.Qm_mm2)
    if p.P0 is not None:
        filt["P0"] = lst(p.P0)
    if p.initial_roll_deg:
        filt["initial_roll_deg"] = float(p.initial_roll_deg)
    if p.gate:
        filt["gate"] = float(p.gate)
    if p.coupling_deg is not None:
        filt["coupling_deg"] = float(p.coupling_deg)
    if filt:
        doc["filter"] = filt
    if p.simulation:
        doc["simulation"] = p.simulation
    return doc


def format_params(p: EstimationParams) -> str:
    return tomli_w.dumps(params_to_dict(p))


def write_params(path: str | os.PathLike, p: EstimationParams) -> None:
    """Write ``p`` as TOML atomically."""
    write_text(path, format_params(p))


_LIVE_KEYS = {"sensor_devices"}
# the STRING devices of CONTRACTS §7 (needlenav.live.protocol; io sits below live)
_RESERVED_DEVICES = {"Encoders", "EndOfLog"}


def parse_live_settings(doc: dict, n_segments: int, source: str = "<memory>") -> list[str] | None:
    """The ``[live] sensor_devices`` of a parsed PARAMS.toml (None when absent).

    Bad input: ``[live]`` not a table, an unknown key in it, a value that is not a list of
    ``n_segments`` distinct strings of 1-20 bytes (the OpenIGTLink device-name field), a
    reserved name (``Encoders``, ``EndOfLog``)."""
    live = _table(doc, "live", _LIVE_KEYS, source, required=False)
    if "sensor_devices" not in live:
        return None
    names = live["sensor_devices"]
    where = f"{source}: [live] sensor_devices"
    if not isinstance(names, list) or not all(isinstance(s, str) for s in names):
        raise BadInputError(f"{where}: must be a list of {n_segments} device names (strings), got {names!r}")
    if len(names) != n_segments:
        raise BadInputError(f"{where}: must name {n_segments} devices (one per segment), got {len(names)}")
    for s in names:
        if not s.strip() or len(s.encode("utf-8")) > 20:
            raise BadInputError(f"{where}: device name {s!r} must be 1 to 20 bytes (OpenIGTLink)")
        if s in _RESERVED_DEVICES:
            raise BadInputError(f"{where}: {s!r} is reserved for the STRING messages")
    if len(set(names)) != len(names):
        raise BadInputError(f"{where}: device names must be distinct, got {names}")
    return list(names)


def read_live_settings(path: str | os.PathLike, n_segments: int) -> list[str] | None:
    """``[live] sensor_devices`` of ``PARAMS.toml`` (call after :func:`read_params`, which
    reports a missing or invalid file first)."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise BadInputError(f"{path}: cannot read: {' '.join(str(exc).split())}") from None
    return parse_live_settings(doc, n_segments, str(path))
