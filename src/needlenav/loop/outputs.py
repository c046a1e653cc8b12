"""The files of a closed-loop run (CONTRACTS §6), written into a folder, and read back.

``write_loop_outputs(folder, result, plan_ref)`` writes

* ``log.csv`` (:func:`needlenav.io.insertion_log.write_insertion_log`), ``params.toml``
  (:func:`needlenav.io.params.write_params`, with ``[simulation]`` = the drawn mismatch and
  the run's settings), ``est.csv`` (:func:`needlenav.io.estimate_csv.write_track`);
* ``truth.csv``: ``t``, ``depth_mm`` (the true leading tip's arc length along the centre
  line), ``tip_x, tip_y, tip_z`` (the true leading tip, world RAS mm), then CONTRACTS §4's
  ``true_{i}_x … true_{i}_roll_deg`` (world);
* ``commands.csv``: ``t``, ``l1 … l4`` (mm), ``kappa_x, kappa_y, kappa_z`` (desired curvature,
  world mm^-1; empty on the stopping row, which holds the needle), then ``path`` (the index
  of the path followed: 0 the plan, i the i-th successful replan);
* ``replans.jsonl``: one object per replan — CONTRACTS §6's ``t, tip, heading, ok, ms,
  length_mm`` and, beside them, ``depth_mm``, ``switch_depth_mm``, ``trigger``,
  ``predicted_error_mm``, ``margin_mm``, ``reason`` and the new path's ``points``;
* ``summary.json``: CONTRACTS §6's fields, then ``stop_reason``, ``rows``, ``depth_mm``,
  ``replans_ok``, ``mismatch_drawn`` and ``plan`` (the plan.json followed and its scene),
  which the report uses.

Numbers in the CSVs are written with 10 significant digits, as the other CSVs of the
package; every file goes through :mod:`needlenav.io.atomic`.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from ..io.atomic import json_safe, write_json, write_text
from ..io.estimate_csv import track_columns, write_track
from ..io.insertion_log import write_insertion_log
from ..io.params import write_params

FILES = ("log.csv", "params.toml", "est.csv", "truth.csv", "commands.csv", "replans.jsonl", "summary.json")
COMMAND_COLUMNS = ["t", "l1", "l2", "l3", "l4", "kappa_x", "kappa_y", "kappa_z", "path"]


def _f(v) -> str:
    v = float(v)
    return "" if not math.isfinite(v) else f"{v:.10g}"


def _csv(columns, rows) -> str:
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(columns)
    w.writerows(rows)
    return out.getvalue()


def truth_csv(result) -> str:
    tr = result.truth
    cols = ["t", "depth_mm", "tip_x", "tip_y", "tip_z"] + track_columns(4, truth=True)[1:]
    rows = []
    for r in range(len(tr.t)):
        row = [_f(tr.t[r]), _f(result.depth_mm[r])] + [_f(v) for v in result.tip[r]]
        for i in range(4):
            row += [_f(v) for v in tr.position[r, i]] + [_f(v) for v in tr.quaternion[r, i]] + [_f(tr.roll_deg[r, i])]
        rows.append(row)
    return _csv(cols, rows)


def commands_csv(result) -> str:
    rows = [[_f(result.log.t[r])] + [_f(v) for v in result.commands[r]] + [_f(v) for v in result.kappa[r]]
            + [str(int(result.path_index[r]))] for r in range(len(result.log.t))]
    return _csv(COMMAND_COLUMNS, rows)


def write_loop_outputs(folder, result, plan_ref: dict) -> None:
    """Write the seven files of the module docstring into ``folder`` (each atomically)."""
    folder = Path(folder)
    write_insertion_log(folder / "log.csv", result.log)
    write_params(folder / "params.toml", result.params)
    write_track(folder / "est.csv", result.estimate)
    write_text(folder / "truth.csv", truth_csv(result))
    write_text(folder / "commands.csv", commands_csv(result))
    write_text(folder / "replans.jsonl", "".join(json.dumps(json_safe(e.to_json())) + "\n" for e in result.replans))
    write_json(folder / "summary.json", json_safe({**result.summary, "plan": plan_ref}))


# ---------------------------------------------------------------------- reading back


def read_numeric_csv(path) -> dict:
    """``{column: ndarray}`` of a CSV of numbers (empty cells NaN)."""
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    head, body = rows[0], rows[1:]
    data = np.array([[float(c) if c != "" else np.nan for c in r] for r in body], dtype=float).reshape(len(body),
                                                                                                     len(head))
    return {h: data[:, j] for j, h in enumerate(head)}


def read_replans(path) -> list[dict]:
    text = Path(path).read_text(encoding="utf-8")
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def is_loop_folder(path) -> bool:
    """True when ``path`` is a folder written by ``needlenav loop`` (summary.json with a strategy
    beside commands.csv)."""
    p = Path(path)
    if not (p.is_dir() and (p / "summary.json").is_file() and (p / "commands.csv").is_file()):
        return False
    try:
        return "strategy" in json.loads((p / "summary.json").read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError, OSError):
        return False
