"""Insertion logs (``LOG.csv``, CONTRACTS §4): encoder lengths and EM sensor positions.

Columns: ``t`` (s, strictly increasing), ``l1 … lN`` (mm, encoder insertion length of each
segment), ``s{i}_x, s{i}_y, s{i}_z`` (mm, tracker frame, sensor of segment i) and the
optional 5-DoF axis ``s{i}_ux, s{i}_uy, s{i}_uz``. An empty sensor cell is a missing
sample: a sensor whose x, y or z cell is empty in a row counts as missing in that row
(a position with a coordinate missing cannot be used). ``t`` and ``l`` cells must be
present in every row. Further columns are ignored.

Bad input (``BadInputError`` naming file, row and column): a missing column, more
segments (``l{N+1}``) than the model has, duplicate column names, a non-numeric or non-finite cell, a non-increasing ``t``, a sensor with no
sample in the whole log, fewer than two rows, an incomplete set of ``u`` columns.
Rows are numbered as lines of the file (the header is row 1).
"""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path

import numpy as np

from ..errors import BadInputError
from ..estimation.data import InsertionLog
from .atomic import write_text


def log_columns(n_segments: int, with_directions: bool = False) -> list[str]:
    """The column names of a log with ``n_segments`` segments, in file order."""
    cols = ["t"] + [f"l{i}" for i in range(1, n_segments + 1)]
    for i in range(1, n_segments + 1):
        cols += [f"s{i}_x", f"s{i}_y", f"s{i}_z"]
    if with_directions:
        for i in range(1, n_segments + 1):
            cols += [f"s{i}_ux", f"s{i}_uy", f"s{i}_uz"]
    return cols


def _cell(text: str, path, row: int, col: str, allow_empty: bool) -> float:
    s = text.strip()
    if s == "":
        if allow_empty:
            return math.nan
        raise BadInputError(f"{path}: row {row}, column '{col}': empty cell (required in every row)")
    try:
        v = float(s)
    except ValueError:
        raise BadInputError(f"{path}: row {row}, column '{col}': not a number: {s!r}") from None
    if not math.isfinite(v):
        raise BadInputError(f"{path}: row {row}, column '{col}': not a finite number: {s!r}")
    return v


def read_insertion_log(path: str | os.PathLike, n_segments: int) -> InsertionLog:
    """Read and validate ``LOG.csv`` for a needle with ``n_segments`` segments."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise BadInputError(f"{path}: log file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInputError(f"{path}: cannot read log: {exc}") from None
    rows = list(csv.reader(io.StringIO(text)))
    while rows and not any(c.strip() for c in rows[-1]):
        rows.pop()
    if not rows:
        raise BadInputError(f"{path}: empty log (no header row)")
    header = [h.strip() for h in rows[0]]
    seen = set()
    for h in header:
        if h in seen:
            raise BadInputError(f"{path}: row 1, column '{h}': duplicate column name")
        seen.add(h)
    col = {h: j for j, h in enumerate(header)}
    for name in log_columns(n_segments):
        if name not in col:
            raise BadInputError(f"{path}: row 1, column '{name}': missing column "
                                f"(a {n_segments}-segment log needs {', '.join(log_columns(n_segments))})")
    extra = f"l{n_segments + 1}"
    if extra in col:
        n_log = n_segments + 1
        while f"l{n_log + 1}" in col:
            n_log += 1
        raise BadInputError(f"{path}: row 1, column '{extra}': the log has {n_log} segments but the "
                            f"model has {n_segments} (check 'model' in the parameters)")
    with_dir = []
    for i in range(1, n_segments + 1):
        names = [f"s{i}_ux", f"s{i}_uy", f"s{i}_uz"]
        present = [n in col for n in names]
        if any(present) and not all(present):
            missing = names[present.index(False)]
            raise BadInputError(f"{path}: row 1, column '{missing}': missing column "
                                f"(5-DoF direction columns come as s{i}_ux, s{i}_uy, s{i}_uz)")
        with_dir.append(all(present))
    data = rows[1:]
    if len(data) < 2:
        raise BadInputError(f"{path}: row {len(data) + 1}: a log needs at least two sample rows, "
                            f"found {len(data)}")
    T, N = len(data), n_segments
    t = np.empty(T)
    lengths = np.empty((T, N))
    sensors = np.full((T, N, 3), np.nan)
    directions = np.full((T, N, 3), np.nan) if any(with_dir) else None
    ncol = len(header)
    for r, cells in enumerate(data):
        row = r + 2
        if len(cells) < ncol:
            cells = cells + [""] * (ncol - len(cells))
        elif len(cells) > ncol and any(c.strip() for c in cells[ncol:]):
            raise BadInputError(f"{path}: row {row}: {len(cells)} cells but the header has {ncol} columns")
        t[r] = _cell(cells[col["t"]], path, row, "t", False)
        for i in range(N):
            lengths[r, i] = _cell(cells[col[f"l{i + 1}"]], path, row, f"l{i + 1}", False)
            for a, ax in enumerate("xyz"):
                name = f"s{i + 1}_{ax}"
                sensors[r, i, a] = _cell(cells[col[name]], path, row, name, True)
            if directions is not None and with_dir[i]:
                for a, ax in enumerate("xyz"):
                    name = f"s{i + 1}_u{ax}"
                    directions[r, i, a] = _cell(cells[col[name]], path, row, name, True)
        if r > 0 and not t[r] > t[r - 1]:
            raise BadInputError(f"{path}: row {row}, column 't': time must be strictly increasing "
                                f"({t[r]:g} after {t[r - 1]:g})")
    valid = ~np.isnan(sensors).any(axis=2)
    sensors[~valid] = np.nan
    for i in range(N):
        if not valid[:, i].any():
            raise BadInputError(f"{path}: column 's{i + 1}_x': sensor {i + 1} has no sample in the whole log")
    if directions is not None:
        dvalid = ~np.isnan(directions).any(axis=2)
        directions[~dvalid] = np.nan
        norms = np.linalg.norm(np.where(dvalid[..., None], directions, 0.0), axis=2)
        bad = dvalid & (np.abs(norms - 1.0) > 1e-2)
        if bad.any():
            r, i = np.argwhere(bad)[0]
            raise BadInputError(f"{path}: row {r + 2}, column 's{i + 1}_ux': sensor direction is not a "
                                f"unit vector (norm {norms[r, i]:.4g})")
    return InsertionLog(t=t, lengths=lengths, sensors=sensors, valid=valid,
                        directions=directions, source=str(path))


def _fmt(v: float) -> str:
    return "" if not math.isfinite(v) else f"{v:.10g}"


def format_insertion_log(log: InsertionLog) -> str:
    """The CSV text of ``log`` (missing samples as empty cells)."""
    N = log.n_segments
    with_dir = log.directions is not None
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(log_columns(N, with_dir))
    for r in range(len(log)):
        row = [_fmt(log.t[r])] + [_fmt(v) for v in log.lengths[r]]
        for i in range(N):
            row += [_fmt(v) if log.valid[r, i] else "" for v in log.sensors[r, i]]
        if with_dir:
            for i in range(N):
                row += [_fmt(v) for v in log.directions[r, i]]
        w.writerow(row)
    return out.getvalue()


def write_insertion_log(path: str | os.PathLike, log: InsertionLog) -> None:
    """Write ``log`` to ``path`` atomically."""
    write_text(path, format_insertion_log(log))
