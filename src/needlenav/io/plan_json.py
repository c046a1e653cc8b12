"""plan.json (CONTRACTS §3): the writer and the one (strict) reader of a ranked plan.

Numbers are written as Python's shortest round-trip floats, so a plan read back has the
same values; everything but the ``timing_s`` objects is a function of the inputs and the
seed. Beside the contract's keys the writer adds ``"notes"`` (top level, a list of
strings: search-region fallbacks and the like), which readers may ignore.
:func:`read_plan_json` gives back the :mod:`needlenav.planning.plan` types; writing what it
read gives the same file.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from ..errors import BadInputError
from ..geometry.nurbs import NurbsCurve
from ..planning.plan import METRIC_KEYS, Candidate, Failure, Plan
from .atomic import write_text

PLAN_VERSION = 1


def _vec(p) -> list[float]:
    return [float(v) for v in np.asarray(p, dtype=float).reshape(-1)]


def plan_to_dict(plan: Plan) -> dict:
    """The plan as the JSON object of CONTRACTS §3."""
    candidates = []
    for c in plan.candidates:
        item = {"entry": _vec(c.entry), "target": _vec(c.target),
                "points": np.asarray(c.points, dtype=float).tolist()}
        if c.curve is not None:
            item["curve"] = c.curve.to_dict()
        item["metrics"] = {k: None if v is None else float(v) for k, v in c.metrics.items()}  # A*: not judged
        item["timing_s"] = {k: float(v) for k, v in c.timing_s.items() if v is not None}
        candidates.append(item)
    return {
        "version": PLAN_VERSION,
        "query": dict(plan.query),
        "needle": dict(plan.needle),
        "scene": dict(plan.scene),
        "candidates": candidates,
        "failures": [{"entry": _vec(f.entry), "reason": str(f.reason)} for f in plan.failures],
        "best": 0 if plan.candidates else None,
        "timing_s": {k: float(v) for k, v in plan.timing_s.items()},
        "notes": list(plan.notes),
    }


def write_plan_json(path: str | os.PathLike, plan: Plan) -> None:
    """Write ``plan`` to ``path`` atomically."""
    write_text(path, json.dumps(plan_to_dict(plan), indent=1) + "\n")


def strip_timing(obj):
    """A copy of a plan dict without its timing fields (what may differ between two runs)."""
    if isinstance(obj, dict):
        return {k: strip_timing(v) for k, v in obj.items() if k != "timing_s"}
    if isinstance(obj, list):
        return [strip_timing(v) for v in obj]
    return obj


def read_plan_json(path: str | os.PathLike) -> Plan:
    """Read and check a plan.json (CONTRACTS §3) into a :class:`Plan`.

    Strict: a file that is not JSON, a missing key or a value of the wrong type or shape is
    a BadInputError naming the file and the key. ``candidates`` must be best first, so
    ``best`` is 0 (null without candidates); a ``curve`` becomes a
    :class:`~needlenav.geometry.nurbs.NurbsCurve`. plan.json keeps no entry-point indices:
    ``entry_index`` of a candidate or failure read back is its position in its list.
    ``notes``, ``timing_s`` and a candidate's ``curve`` may be absent (or the curve null);
    other keys are ignored.
    """
    path = Path(path)
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise BadInputError(f"{path}: no such file") from None
    except OSError as exc:
        raise BadInputError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise BadInputError(f"{path}: not a text file (expected plan.json)") from None
    except json.JSONDecodeError as exc:
        raise BadInputError(f"{path}: malformed JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    except RecursionError:
        raise BadInputError(f"{path}: JSON nested too deeply") from None
    name = str(path)
    if not isinstance(obj, dict):
        raise BadInputError(f"{name}: expected a JSON object, got {type(obj).__name__}")
    version = _get(obj, "version", name)
    if type(version) is not int or version != PLAN_VERSION:
        raise BadInputError(f"{name}: unsupported plan version {version!r} (expected {PLAN_VERSION})")
    query = _object(_get(obj, "query", name), f"{name}: query")
    for key in ("entry", "target"):
        _point(_get(query, key, f"{name}: query"), f"{name}: query.{key}")
    _number(_get(query, "entry_radius_mm", f"{name}: query"), f"{name}: query.entry_radius_mm", minimum=0.0)
    _string(_get(query, "planner", f"{name}: query"), f"{name}: query.planner")
    seed = _get(query, "seed", f"{name}: query")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise BadInputError(f"{name}: query.seed must be an integer, got {seed!r}")
    if "heading" in query:  # a plan from a pose (CONTRACTS §3): the tip is the entry, radius 0
        heading = _point(query["heading"], f"{name}: query.heading")
        if abs(float(np.linalg.norm(heading)) - 1.0) > 1e-6:
            raise BadInputError(f"{name}: query.heading must be a unit vector, got {query['heading']!r}")
        if query["entry_radius_mm"] != 0:
            raise BadInputError(f"{name}: query.entry_radius_mm must be 0 in a plan from a pose (query.heading), "
                                f"got {query['entry_radius_mm']!r}")
    needle = _object(_get(obj, "needle", name), f"{name}: needle")
    for key in ("kmax_per_mm", "diameter_mm"):
        _number(_get(needle, key, f"{name}: needle"), f"{name}: needle.{key}", positive=True)
    scene = _object(_get(obj, "scene", name), f"{name}: scene")
    source = _get(scene, "source", f"{name}: scene")
    if not isinstance(source, str) or not source:
        raise BadInputError(f"{name}: scene.source must be \"mni\" or a path, got {source!r}")
    brain = _get(scene, "brain", f"{name}: scene")
    if brain is not None and not isinstance(brain, str):
        raise BadInputError(f"{name}: scene.brain must be a path or null, got {brain!r}")
    labels = _get(scene, "labels", f"{name}: scene")
    if not isinstance(labels, dict) or not all(isinstance(v, str) for v in labels.values()):
        raise BadInputError(f"{name}: scene.labels must be an object {{\"1\": \"name\"}}, got {labels!r}")
    _array(_get(scene, "voxel_size_mm", f"{name}: scene"), f"{name}: scene.voxel_size_mm",
           "a list of three finite numbers", lambda a: a.shape == (3,))
    candidates = tuple(_candidate(i, c, f"{name}: candidates[{i}]")
                       for i, c in enumerate(_list(_get(obj, "candidates", name), f"{name}: 'candidates'")))
    failures = tuple(_failure(i, f, f"{name}: failures[{i}]")
                     for i, f in enumerate(_list(_get(obj, "failures", name), f"{name}: 'failures'")))
    best = _get(obj, "best", name)
    if not (best is None and not candidates or type(best) is int and best == 0 and candidates):
        raise BadInputError(f"{name}: 'best' must index candidates, which are best first: 0, or null when there "
                            f"are none ({len(candidates)} here); got {best!r}")
    notes = _list(obj.get("notes", []), f"{name}: 'notes'")
    if not all(isinstance(n, str) for n in notes):
        raise BadInputError(f"{name}: 'notes' must be a list of strings")
    timing = _timing(obj, f"{name}: timing_s")
    if "first_verified" in timing and timing["first_verified"] < 0:
        raise BadInputError(f"{name}: timing_s.first_verified must be >= 0 s, got {timing['first_verified']!r}")
    return Plan(query=dict(query), needle=dict(needle), scene=dict(scene), candidates=candidates,
                failures=failures, timing_s=timing, notes=tuple(notes))


def _candidate(index: int, cand, where: str) -> Candidate:
    _object(cand, where)
    points = _array(_get(cand, "points", where), f"{where}.points", "at least two finite [x, y, z]",
                    lambda a: a.ndim == 2 and a.shape[1] == 3 and len(a) >= 2)
    metrics = _object(_get(cand, "metrics", where), f"{where}.metrics")
    for key in METRIC_KEYS:
        _get(metrics, key, f"{where}.metrics")
    return Candidate(entry_index=index, entry=_point(_get(cand, "entry", where), f"{where}.entry"),
                     target=_point(_get(cand, "target", where), f"{where}.target"), points=points,
                     curve=_curve(cand["curve"], f"{where}.curve") if cand.get("curve") is not None else None,
                     metrics={k: _metric(k, v, f"{where}.metrics.{k}") for k, v in metrics.items()},
                     timing_s=_timing(cand, f"{where}.timing_s"))


#: metrics CONTRACTS §3 allows to be null (A*: curvature and cost not judged, as in the thesis)
NULLABLE_METRICS = ("k_max_per_mm", "cost")


def _metric(key: str, value, where: str) -> float | None:
    if value is None and key in NULLABLE_METRICS:
        return None
    return _number(value, where)


def _failure(index: int, fail, where: str) -> Failure:
    _object(fail, where)
    reason = _string(_get(fail, "reason", where), f"{where}.reason")
    return Failure(entry_index=index, entry=_point(_get(fail, "entry", where), f"{where}.entry"), reason=reason)


def _curve(obj, where: str) -> NurbsCurve:
    """A NurbsCurve from the plan.json ``curve`` object, its parts checked for shape and type."""
    if not isinstance(obj, dict) or obj.get("type") != "nurbs":
        raise BadInputError(f"{where} must be a NURBS object with \"type\": \"nurbs\"")
    degree = _get(obj, "degree", where)
    if isinstance(degree, bool) or not isinstance(degree, int) or degree < 1:
        raise BadInputError(f"{where}.degree must be an integer >= 1, got {degree!r}")
    ctrl = _array(_get(obj, "control_points", where), f"{where}.control_points",
                  f"at least {degree + 1} finite [x, y, z] (degree {degree})",
                  lambda a: a.ndim == 2 and a.shape[1] == 3 and len(a) > degree)
    _array(_get(obj, "weights", where), f"{where}.weights",
           f"{len(ctrl)} positive finite numbers (one per control point)",
           lambda a: a.shape == (len(ctrl),) and bool(np.all(a > 0)))
    p = degree + 1  # a clamped knot vector on [0, 1], as the writer makes it (NURBS Book eq. 9.8)
    _array(_get(obj, "knots", where), f"{where}.knots",
           f"{len(ctrl) + p} non-decreasing numbers, the first {p} equal to 0 and the last {p} to 1",
           lambda a: (a.shape == (len(ctrl) + p,) and bool(np.all(np.diff(a) >= 0))
                      and bool(np.all(a[:p] == 0.0)) and bool(np.all(a[-p:] == 1.0))))
    return NurbsCurve.from_dict(obj)


def _timing(obj: dict, where: str) -> dict:
    """The optional ``timing_s`` object of ``obj`` (seconds by stage); ``where`` names it."""
    timing = _object(obj.get("timing_s", {}), where)
    return {k: _number(v, f"{where}.{k}") for k, v in timing.items()}


def _get(obj: dict, key: str, where: str):
    if key not in obj:
        raise BadInputError(f"{where}: missing key {key!r}")
    return obj[key]


def _object(value, where: str) -> dict:
    if not isinstance(value, dict):
        raise BadInputError(f"{where} must be a JSON object, got {_kind(value)}")
    return value


def _list(value, where: str) -> list:
    if not isinstance(value, list):
        raise BadInputError(f"{where} must be a list, got {_kind(value)}")
    return value


def _kind(value) -> str:
    return "null" if value is None else type(value).__name__


def _string(value, where: str) -> str:
    if not isinstance(value, str):
        raise BadInputError(f"{where} must be a string, got {value!r}")
    return value


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _number(value, where: str, *, minimum: float | None = None, positive: bool = False) -> float:
    try:
        v = float(value) if _is_number(value) else math.nan
    except OverflowError:  # an integer beyond float range
        v = math.inf
    if not math.isfinite(v) or (minimum is not None and v < minimum) or (positive and not v > 0):
        bound = " > 0" if positive else f" >= {minimum:g}" if minimum is not None else ""
        raise BadInputError(f"{where} must be a finite number{bound}, got {value!r}")
    return v


def _array(value, where: str, what: str, shape_ok) -> np.ndarray:
    """ndarray(float) of a nested list of finite numbers for which ``shape_ok(array)`` holds."""
    def numbers(v) -> bool:
        return all(numbers(e) for e in v) if isinstance(v, list) else _is_number(v)

    try:
        a = np.array(value, dtype=float) if isinstance(value, list) and numbers(value) else None
    except (ValueError, OverflowError):  # ragged, or an integer beyond float range
        a = None
    if a is None or not shape_ok(a) or not np.all(np.isfinite(a)):
        got = repr(value)
        if len(got) > 60:
            got = f"shape {list(a.shape)}" if a is not None else got[:57] + "..."
        raise BadInputError(f"{where} must be {what}, got {got}")
    return a


def _point(value, where: str) -> np.ndarray:
    return _array(value, where, "three finite numbers [x, y, z]", lambda a: a.shape == (3,))
