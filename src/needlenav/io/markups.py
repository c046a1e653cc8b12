"""3D Slicer markups (``*.mrk.json``) of a plan (CONTRACTS §1, §3).

Slicer's markups JSON (schema v1.0.3): ``{"@schema": ..., "markups": [markup, ...]}``,
each markup with ``type`` ("Curve" or "Fiducial"), ``coordinateSystem`` "LPS",
``coordinateUnits`` "mm" and ``controlPoints`` with ``position`` in LPS
(world RAS with x and y negated) and ``positionStatus`` "defined".

- :func:`write_best_path` -> ``best_path.mrk.json``: the best candidate's centreline as a
  Curve (its dense points, so Slicer's own interpolation adds nothing visible);
- :func:`write_entry_target` -> ``entry_target.mrk.json``: fiducials "entry" (the best
  candidate's entry point, else the query's EP0) and "target";
- :func:`write_candidates` -> every candidate as one Curve markup in a single file,
  named "rank 1", "rank 2", ...
"""

from __future__ import annotations

import json
import os

import numpy as np

from ..geometry.frames import RAS_TO_LPS
from .atomic import write_text

SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/"
          "Schema/markups-schema-v1.0.3.json#")
LPS_SIGNS = RAS_TO_LPS.diagonal()[:3]  # per-axis signs, RAS <-> LPS


def ras_to_lps(points: np.ndarray) -> np.ndarray:
    return np.asarray(points, dtype=float) * LPS_SIGNS


def _control_point(i: int, label: str, ras) -> dict:
    return {"id": str(i + 1), "label": label, "description": "", "associatedNodeID": "",
            "position": [float(v) for v in ras_to_lps(ras)],
            "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
            "selected": True, "locked": True, "visibility": True, "positionStatus": "defined"}


def _markup(kind: str, name: str, labels: list[str], points: np.ndarray, color=(1.0, 0.5, 0.0)) -> dict:
    return {"type": kind, "name": name, "coordinateSystem": "LPS", "coordinateUnits": "mm", "locked": True,
            "fixedNumberOfControlPoints": False, "labelFormat": "%N-%d",
            "controlPoints": [_control_point(i, lab, p) for i, (lab, p) in enumerate(zip(labels, points))],
            "measurements": [],
            "display": {"visibility": True, "opacity": 1.0, "color": list(color), "selectedColor": list(color),
                        "propertiesLabelVisibility": False, "pointLabelsVisibility": kind != "Curve",
                        "textScale": 3.0, "glyphType": "Sphere3D", "glyphScale": 1.0, "lineThickness": 0.5}}


def curve_markup(points: np.ndarray, name: str, color=(1.0, 0.5, 0.0)) -> dict:
    pts = np.asarray(points, dtype=float)
    labels = [f"{name}-{i + 1}" for i in range(len(pts))]
    return _markup("Curve", name, labels, pts, color)


def _write(path, markups: list[dict]) -> None:
    write_text(path, json.dumps({"@schema": SCHEMA, "markups": markups}, indent=1) + "\n")


def write_best_path(path: str | os.PathLike, plan) -> None:
    """The best candidate as a Slicer Curve (an empty Curve when the plan has none)."""
    best = plan.best
    pts = np.zeros((0, 3)) if best is None else best.points
    _write(path, [curve_markup(pts, "best_path")])


def write_entry_target(path: str | os.PathLike, plan) -> None:
    """Fiducials: the best entry point (or the query's EP0) and the target."""
    best = plan.best
    entry = best.entry if best is not None else np.asarray(plan.query["entry"], float)
    target = np.asarray(plan.query["target"], float)
    _write(path, [_markup("Fiducial", "entry_target", ["entry", "target"], np.stack([entry, target]),
                          color=(0.2, 0.8, 0.2))])


def write_candidates(path: str | os.PathLike, plan) -> None:
    """Every candidate as a Curve markup, best first ("rank 1", "rank 2", ...)."""
    _write(path, [curve_markup(c.points, f"rank {i + 1}") for i, c in enumerate(plan.candidates)])


def read_markup_points(path: str | os.PathLike) -> list[np.ndarray]:
    """World RAS points of every markup in a ``.mrk.json`` (LPS converted back)."""
    with open(path, encoding="utf-8") as fh:
        obj = json.load(fh)
    out = []
    for m in obj["markups"]:
        pts = np.array([cp["position"] for cp in m["controlPoints"]], dtype=float).reshape(-1, 3)
        sign = LPS_SIGNS if m.get("coordinateSystem", "LPS") == "LPS" else np.ones(3)
        out.append(pts * sign)
    return out
