"""Pose tracks as CSV: the estimate ``EST.csv`` and the simulator's ``truth.csv`` (CONTRACTS §4).

EST.csv: ``t``, then per segment i = 1..N: ``{i}_x, {i}_y, {i}_z`` (tip position, mm,
tracker frame), ``{i}_qw, {i}_qx, {i}_qy, {i}_qz`` (tip-frame orientation in the tracker
frame, scalar first), ``{i}_roll_deg`` (torsion phi_i), ``{i}_pos_std_mm`` (sqrt of the
trace of the tip-position covariance); then any extra columns (``extras``).
truth.csv: ``t`` and ``true_{i}_x … true_{i}_roll_deg`` (no std column).
"""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path

import numpy as np

from ..errors import BadInputError
from ..estimation.data import PoseTrack
from .atomic import write_text

_POSE_FIELDS = ["x", "y", "z", "qw", "qx", "qy", "qz", "roll_deg"]
REQUIRED_EST_COLUMNS = ("t", "1_x", "1_qw", "1_roll_deg", "1_pos_std_mm")


def track_columns(n_segments: int, truth: bool = False) -> list[str]:
    prefix = "true_" if truth else ""
    cols = ["t"]
    for i in range(1, n_segments + 1):
        cols += [f"{prefix}{i}_{f}" for f in _POSE_FIELDS]
        if not truth:
            cols.append(f"{i}_pos_std_mm")
    return cols


def _fmt(v: float) -> str:
    return "" if not math.isfinite(v) else f"{v:.10g}"


def format_track(track: PoseTrack, truth: bool = False) -> str:
    N = track.n_segments
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    extra_names = list(track.extras)
    w.writerow(track_columns(N, truth) + extra_names)
    std = track.pos_std_mm if track.pos_std_mm is not None else np.full(track.roll_deg.shape, np.nan)
    for r in range(track.t.shape[0]):
        row = [_fmt(track.t[r])]
        for i in range(N):
            row += [_fmt(v) for v in track.position[r, i]]
            row += [_fmt(v) for v in track.quaternion[r, i]]
            row.append(_fmt(track.roll_deg[r, i]))
            if not truth:
                row.append(_fmt(std[r, i]))
        row += [_fmt(float(track.extras[n][r])) for n in extra_names]
        w.writerow(row)
    return out.getvalue()


def write_track(path: str | os.PathLike, track: PoseTrack, truth: bool = False) -> None:
    """Write ``track`` as EST.csv (``truth=False``) or truth.csv (``truth=True``), atomically."""
    write_text(path, format_track(track, truth))


def looks_like_estimate(path: str | os.PathLike) -> bool:
    """True when the CSV's header has the estimate columns (:data:`REQUIRED_EST_COLUMNS`)."""
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            header = {h.strip() for h in next(csv.reader(fh), [])}
    except UnicodeDecodeError:
        raise BadInputError(f"{path}: not a text CSV file") from None
    except OSError as exc:
        raise BadInputError(f"{path}: cannot read ({exc.strerror or exc})") from None
    return all(c in header for c in REQUIRED_EST_COLUMNS)


def read_track(path: str | os.PathLike, truth: bool | None = None) -> PoseTrack:
    """Read an EST.csv or truth.csv (``truth=None``: decided by the header)."""
    path = Path(path)
    try:
        rows = list(csv.reader(io.StringIO(path.read_text(encoding="utf-8-sig"))))
    except FileNotFoundError:
        raise BadInputError(f"{path}: file not found") from None
    except UnicodeDecodeError:
        raise BadInputError(f"{path}: not a UTF-8 text CSV file") from None
    except OSError as exc:  # a folder, no permission, ...
        raise BadInputError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if not rows or not rows[0]:
        raise BadInputError(f"{path}: empty file")
    header = [h.strip() for h in rows[0]]
    if truth is None:
        truth = any(h.startswith("true_") for h in header)
    prefix = "true_" if truth else ""
    N = 0
    while f"{prefix}{N + 1}_x" in header:
        N += 1
    if N == 0 or "t" not in header:
        raise BadInputError(f"{path}: row 1: not a pose track (needs 't' and '{prefix}1_x' columns)")
    col = {h: j for j, h in enumerate(header)}
    need = track_columns(N, truth)
    for name in need:
        if name not in col:
            raise BadInputError(f"{path}: row 1, column '{name}': missing column")
    data = [r for r in rows[1:] if any(c.strip() for c in r)]
    T = len(data)

    def get(r, name):
        s = data[r][col[name]].strip() if col[name] < len(data[r]) else ""
        if s == "":
            return math.nan
        try:
            return float(s)
        except ValueError:
            raise BadInputError(f"{path}: row {r + 2}, column '{name}': not a number: {s!r}") from None

    t = np.array([get(r, "t") for r in range(T)])
    pos = np.empty((T, N, 3))
    quat = np.empty((T, N, 4))
    roll = np.empty((T, N))
    std = None if truth else np.empty((T, N))
    for r in range(T):
        for i in range(N):
            for a, f in enumerate("xyz"):
                pos[r, i, a] = get(r, f"{prefix}{i + 1}_{f}")
            for a, f in enumerate(["qw", "qx", "qy", "qz"]):
                quat[r, i, a] = get(r, f"{prefix}{i + 1}_{f}")
            roll[r, i] = get(r, f"{prefix}{i + 1}_roll_deg")
            if std is not None:
                std[r, i] = get(r, f"{i + 1}_pos_std_mm")
    extras = {h: np.array([get(r, h) for r in range(T)]) for h in header if h not in set(need)}
    return PoseTrack(t=t, position=pos, quaternion=quat, roll_deg=roll, pos_std_mm=std, extras=extras)
