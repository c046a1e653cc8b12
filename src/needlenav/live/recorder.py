"""What arrived during live tracking, as CONTRACTS §4 files: ``log.csv``, ``est.csv``, ``track.json``.

``--record DIR`` (CONTRACTS §7): ``DIR/log.csv`` holds every row that arrived (missing
samples as empty cells), ``DIR/est.csv`` the estimate computed on line for each of those
rows, so ``needlenav estimate --params … --log DIR/log.csv`` reproduces it:

* the values are stored as the log writer prints them (``%.10g``,
  :mod:`needlenav.io.insertion_log`), and :meth:`Recorder.canonical` gives the filter these
  same values *before* it steps, so the offline run reads exactly the numbers the live
  filter used (measured: the live and offline estimates are identical, not merely within 1e-6);
* the 5-DoF axis columns ``s{i}_u*`` are written when the first row that arrived has an
  axis — the same first-row rule by which the on-line filters decide whether they use
  axes (:mod:`needlenav.estimation.online`); a stream whose first row has none records
  none (later axes are not used either, so live and offline stay equal).

``est.csv`` has one further column, ``gap``: 1 on the first row after a reconnect (the
filter kept its state across the outage; the rows the tracker sent meanwhile never
arrived), else 0. ``track.json`` holds the counters (rows, reconnects, gaps with their
times, dropped messages) and the latency statistics (the only timing fields).

The files are written once, at the end (``EndOfLog``, Ctrl-C, or an error), through a
staging folder: a crash mid-write leaves ``DIR`` as it was.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..estimation.data import InsertionLog, PoseTrack
from ..estimation.online import StepEstimate, track_of
from ..io.atomic import staged_directory, write_json
from ..io.estimate_csv import write_track
from ..io.insertion_log import write_insertion_log


def _canon(a: np.ndarray) -> np.ndarray:
    """``a`` as the log writer's ``%.10g`` cells read back (NaN stays NaN)."""
    flat = [float(f"{v:.10g}") if math.isfinite(v) else math.nan for v in np.ravel(a)]
    return np.array(flat, dtype=float).reshape(np.shape(a))


class Recorder:
    """Rows and their estimates, in arrival order. ``n_segments`` N."""

    def __init__(self, n_segments: int):
        self.n = n_segments
        # one tuple per row, appended in one step: a Ctrl-C between two appends of separate
        # lists would leave the log and the estimate with different lengths
        self.rows: list[tuple] = []
        self.with_axes: bool | None = None

    @staticmethod
    def canonical(t: float, lengths, sensors, directions):
        """The row's values as they will be read back from log.csv."""
        return (float(_canon(np.array([t]))[0]), _canon(lengths), _canon(sensors), _canon(directions))

    def add(self, t, lengths, sensors, directions, step: StepEstimate, gap: bool) -> None:
        """One row (already :meth:`canonical`) and its estimate."""
        if self.with_axes is None:
            self.with_axes = bool(np.isfinite(directions).all(axis=1).any())
        self.rows.append((float(t), np.asarray(lengths, dtype=float), np.asarray(sensors, dtype=float),
                          np.asarray(directions, dtype=float), step, int(bool(gap))))

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def t(self) -> list[float]:
        return [r[0] for r in self.rows]

    @property
    def steps(self) -> list[StepEstimate]:
        return [r[4] for r in self.rows]

    def log(self) -> InsertionLog:
        rows = list(self.rows)
        S = np.stack([r[2] for r in rows])
        valid = np.isfinite(S).all(axis=2)
        D = np.stack([r[3] for r in rows]) if self.with_axes else None
        return InsertionLog(t=np.array([r[0] for r in rows]), lengths=np.stack([r[1] for r in rows]), sensors=S,
                            valid=valid, directions=D, source="live")

    def track(self) -> PoseTrack:
        rows = list(self.rows)
        tr = track_of([r[4] for r in rows])
        extras = dict(tr.extras)
        extras["gap"] = np.array([r[5] for r in rows], dtype=float)
        return PoseTrack(tr.t, tr.position, tr.quaternion, tr.roll_deg, tr.pos_std_mm, extras)

    def write(self, out_dir: str | Path, summary: dict) -> list[str]:
        """Write ``log.csv``, ``est.csv`` (when a row arrived) and ``track.json`` into
        ``out_dir``; the names written."""
        with staged_directory(out_dir) as stage:
            names = []
            if len(self):
                write_insertion_log(stage / "log.csv", self.log())
                write_track(stage / "est.csv", self.track())
                names += ["log.csv", "est.csv"]
            write_json(stage / "track.json", summary)
            names.append("track.json")
        return names
