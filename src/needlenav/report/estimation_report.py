"""The estimation report: what a researcher looks at to judge a pose filter.

``estimation_report_html(est_csv)`` reads an estimate (``EST.csv``, CONTRACTS §4) and,
when they sit in the same folder, ``truth.csv`` (the simulator's true poses) and
``log.csv`` (the insertion log the estimate was made from), and returns one
self-contained HTML page with

1. a summary table per segment: position error e = |p̂ − p| (median, 95th percentile,
   final), orientation error, torsion error, and the share of rows whose error lies
   within the 2σ band;
2. tip position x, y, z over insertion depth, estimate against truth, with a ±2σ band,
   σ = ``{i}_pos_std_mm`` = √trace(P_pos). The file keeps only the trace, not the
   per-axis variances, so the per-axis band uses σ_axis ≤ √trace — conservative (wider
   than the true per-axis band). The error-norm plot is the exact counterpart:
   E|e|² = trace(P), so |e| is set against 2·√trace(P);
3. orientation over depth: the heading of the tip frame's x axis (direction of travel,
   CONTRACTS §4) as yaw = atan2(x_y, x_x) and pitch = asin(x_z) in the tracker frame, and
   the geodesic angle between estimated and true tip frames, 2·acos|⟨q̂, q⟩|;
4. torsion φ_i (``{i}_roll_deg``) over depth against the truth, and its error wrapped
   to (−180°, 180°];
5. a 3D view of the reconstructed needle: each segment's estimated tip track (the body
   of a follow-the-leader needle lies along the path its tip traced), the truth dashed,
   the EM sensor samples of the log, and the final tip frames as short axes.

Insertion depth is the rear segment's encoder insertion since the first row,
min_i l_i(t) − min_i l_i(t₀) (CONTRACTS §4: the cruise speed is the rear segment's
rate) when log.csv has the estimate's rows; without a matching log, the arc length along
the true tip track of segment 1 when truth.csv is there; otherwise time (s).
truth.csv must have the estimate's times (one row per log row); a truth with other
rows is bad input rather than silently interpolated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from .. import __version__
from ..errors import BadInputError
from ..estimation.data import InsertionLog, PoseTrack
from ..estimation.metrics import position_error
from ..geometry import polyline
from ..geometry.rotations import orientation_error_deg, quaternion_to_matrix, wrap_deg
from ..io.estimate_csv import read_track
from ..io.insertion_log import read_insertion_log
from . import figures as F
from .html import Figure, Section, facts, note, render_page, table

SEGMENT_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2")


@dataclass(frozen=True, eq=False)
class EstimationData:
    est: PoseTrack
    truth: PoseTrack | None
    log: InsertionLog | None
    depth: np.ndarray  # ndarray(T): the x axis of every plot
    depth_label: str
    path: Path


def _read_track(path: Path, truth: bool) -> PoseTrack:
    track = read_track(path, truth=truth)
    if len(track.t) < 2:
        raise BadInputError(f"{path}: fewer than two rows")
    if not np.all(np.isfinite(track.t)) or np.any(np.diff(track.t) <= 0):
        bad = int(np.argmax(~np.isfinite(track.t) | np.r_[False, np.diff(track.t) <= 0]))
        raise BadInputError(f"{path}: row {bad + 2}, column 't': times must be finite and strictly increasing")
    return track


def _same_rows(a: np.ndarray, b: np.ndarray) -> bool:
    return len(a) == len(b) and np.allclose(a, b, rtol=0, atol=1e-6 * max(1.0, float(np.max(np.abs(a)))))


def load_estimation(est_path: str | Path) -> EstimationData:
    """Read EST.csv and, beside it, truth.csv and log.csv (see the module docstring)."""
    est_path = Path(est_path)
    est = _read_track(est_path, truth=False)
    folder = est_path.parent
    truth = None
    truth_path = folder / "truth.csv"
    if truth_path.is_file() and truth_path.resolve() != est_path.resolve():
        truth = _read_track(truth_path, truth=True)
        if truth.n_segments != est.n_segments:
            raise BadInputError(f"{truth_path}: {truth.n_segments} segments but {est_path.name} has {est.n_segments}")
        if not _same_rows(truth.t, est.t):
            raise BadInputError(f"{truth_path}: column 't' does not match the rows of {est_path.name} "
                                f"({len(truth.t)} vs {len(est.t)} rows); the truth must have the estimate's times")
    log, log_rows_match = None, False
    log_path = folder / "log.csv"
    if log_path.is_file():
        log = read_insertion_log(log_path, est.n_segments)
        log_rows_match = _same_rows(log.t, est.t)  # a log of other rows still shows its sensor samples
    if log_rows_match:
        rear = np.min(log.lengths, axis=1)
        depth, label = rear - rear[0], "insertion depth (mm, rear segment encoder)"
    elif truth is not None:
        depth, label = polyline.cumulative_length(truth.position[:, 0]), "insertion depth (mm, along the true tip track)"
    else:
        depth, label = est.t - est.t[0], "time (s)"
    return EstimationData(est=est, truth=truth, log=log, depth=depth, depth_label=label, path=est_path)


# ------------------------------------------------------------------------ quantities


def heading_deg(quaternion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(yaw, pitch) in degrees of the tip frame's x axis (the direction of travel)."""
    axis = quaternion_to_matrix(quaternion)[..., :, 0]
    yaw = np.degrees(np.arctan2(axis[..., 1], axis[..., 0]))
    pitch = np.degrees(np.arcsin(np.clip(axis[..., 2], -1, 1)))
    return yaw, pitch


def _nan_stat(fn, values):
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    return float(fn(values)) if values.size else math.nan


def summary_rows(data: EstimationData) -> list[list[str]]:
    est, truth = data.est, data.truth
    rows = []
    for i in range(est.n_segments):
        std = est.pos_std_mm[:, i]
        row = [f"segment {i + 1}", f"{_nan_stat(np.median, std):.3g}"]
        if truth is not None:
            err = position_error(est.position[:, i], truth.position[:, i])
            ori = orientation_error_deg(est.quaternion[:, i], truth.quaternion[:, i])
            roll = np.abs(wrap_deg(est.roll_deg[:, i] - truth.roll_deg[:, i]))
            finite = np.isfinite(err) & np.isfinite(std)
            inside = float(np.mean(err[finite] <= 2 * std[finite])) * 100 if finite.any() else math.nan
            last = err[np.isfinite(err)][-1] if np.isfinite(err).any() else math.nan
            row += [f"{_nan_stat(np.median, err):.3g}", f"{_nan_stat(lambda v: np.percentile(v, 95), err):.3g}",
                    f"{last:.3g}", f"{_nan_stat(np.median, ori):.3g}", f"{_nan_stat(np.median, roll):.3g}",
                    f"{_nan_stat(lambda v: np.percentile(v, 95), roll):.3g}", f"{inside:.0f} %"]
        rows.append(row)
    return rows


# ------------------------------------------------------------------------ figures


def _band(fig, x, lo, hi, colour, row, col, name, show):
    rgb = (F.hex_to_rgb(colour) * 255).astype(int)
    fill = f"rgba({rgb[0]},{rgb[1]},{rgb[2]},0.18)"
    fig.add_trace(go.Scatter(x=x, y=hi, mode="lines", line=dict(width=0), hoverinfo="skip", showlegend=False,
                             legendgroup=name), row=row, col=col)
    fig.add_trace(go.Scatter(x=x, y=lo, mode="lines", line=dict(width=0), fill="tonexty", fillcolor=fill,
                             hoverinfo="skip", name=name, legendgroup=name, showlegend=show), row=row, col=col)


def position_figure(data: EstimationData):
    est, truth, x = data.est, data.truth, data.depth
    n = est.n_segments
    fig = make_subplots(rows=n, cols=3, shared_xaxes=True, vertical_spacing=0.06 if n <= 2 else 0.035,
                        horizontal_spacing=0.06,
                        subplot_titles=[f"segment {i + 1}: {a}" for i in range(n) for a in "xyz"])
    for i in range(n):
        colour = SEGMENT_COLOURS[i % len(SEGMENT_COLOURS)]
        std = est.pos_std_mm[:, i]
        for a in range(3):
            row, col = i + 1, a + 1
            first = i == 0 and a == 0
            p = est.position[:, i, a]
            _band(fig, x, p - 2 * std, p + 2 * std, colour, row, col, "±2σ (σ = pos_std_mm)", first)
            fig.add_trace(go.Scatter(x=x, y=p, mode="lines", line=dict(color=colour, width=1.6), name="estimate",
                                     legendgroup="est", showlegend=first,
                                     hovertemplate="%{y:.2f} mm<extra>estimate</extra>"), row=row, col=col)
            if truth is not None:
                fig.add_trace(go.Scatter(x=x, y=truth.position[:, i, a], mode="lines",
                                         line=dict(color="#111", width=1.2, dash="dash"), name="truth",
                                         legendgroup="truth", showlegend=first,
                                         hovertemplate="%{y:.2f} mm<extra>truth</extra>"), row=row, col=col)
            fig.update_yaxes(title_text="mm" if a == 0 else None, row=row, col=col)
    fig.update_xaxes(title_text=data.depth_label, row=n)
    fig.update_layout(template="plotly_white", height=250 * n + 90, margin=dict(l=60, r=20, t=70, b=50),
                      legend=dict(orientation="h", yref="container", y=0.995, yanchor="top", x=0))
    return fig


def error_figure(data: EstimationData):
    """|e| and 2 sqrt(trace P) per segment; orientation and torsion errors (truth only)."""
    est, truth, x = data.est, data.truth, data.depth
    fig = make_subplots(rows=1, cols=3, horizontal_spacing=0.07, subplot_titles=(
        "position error |p̂ − p| and 2σ", "orientation error (geodesic)", "torsion error φ̂ − φ"))
    for i in range(est.n_segments):
        colour = SEGMENT_COLOURS[i % len(SEGMENT_COLOURS)]
        err = position_error(est.position[:, i], truth.position[:, i])
        fig.add_trace(go.Scatter(x=x, y=err, mode="lines", line=dict(color=colour, width=1.6),
                                 name=f"segment {i + 1}", legendgroup=f"s{i}",
                                 hovertemplate="%{y:.3f} mm<extra>|e|</extra>"), row=1, col=1)
        fig.add_trace(go.Scatter(x=x, y=2 * est.pos_std_mm[:, i], mode="lines",
                                 line=dict(color=colour, width=1.2, dash="dot"), name=f"2σ segment {i + 1}",
                                 legendgroup=f"s{i}", showlegend=False,
                                 hovertemplate="%{y:.3f} mm<extra>2σ</extra>"), row=1, col=1)
        ori = orientation_error_deg(est.quaternion[:, i], truth.quaternion[:, i])
        fig.add_trace(go.Scatter(x=x, y=ori, mode="lines", line=dict(color=colour, width=1.6), showlegend=False,
                                 legendgroup=f"s{i}", hovertemplate="%{y:.2f}°<extra>orientation</extra>"),
                      row=1, col=2)
        roll = wrap_deg(est.roll_deg[:, i] - truth.roll_deg[:, i])
        fig.add_trace(go.Scatter(x=x, y=roll, mode="lines", line=dict(color=colour, width=1.6), showlegend=False,
                                 legendgroup=f"s{i}", hovertemplate="%{y:.2f}°<extra>torsion</extra>"),
                      row=1, col=3)
    fig.update_yaxes(title_text="mm", row=1, col=1, rangemode="tozero")
    fig.update_yaxes(title_text="degrees", row=1, col=2, rangemode="tozero")
    fig.update_yaxes(title_text="degrees", row=1, col=3)
    fig.update_xaxes(title_text=data.depth_label)
    fig.update_layout(template="plotly_white", height=380, margin=dict(l=60, r=20, t=70, b=50),
                      legend=dict(orientation="h", yref="container", y=0.995, yanchor="top", x=0))
    return fig


def orientation_figure(data: EstimationData):
    """Heading (yaw, pitch) and torsion per segment over depth, estimate against truth."""
    est, truth, x = data.est, data.truth, data.depth
    n = est.n_segments
    fig = make_subplots(rows=n, cols=3, shared_xaxes=True, vertical_spacing=0.06 if n <= 2 else 0.035,
                        horizontal_spacing=0.06,
                        subplot_titles=[f"segment {i + 1}: {a}" for i in range(n)
                                        for a in ("yaw of the tip axis", "pitch of the tip axis", "torsion φ")])
    yaw, pitch = heading_deg(est.quaternion)
    if truth is not None:
        tyaw, tpitch = heading_deg(truth.quaternion)
    for i in range(n):
        colour = SEGMENT_COLOURS[i % len(SEGMENT_COLOURS)]
        series = [(np.degrees(np.unwrap(np.radians(yaw[:, i]))), None if truth is None else
                   np.degrees(np.unwrap(np.radians(tyaw[:, i])))),
                  (pitch[:, i], None if truth is None else tpitch[:, i]),
                  (est.roll_deg[:, i], None if truth is None else truth.roll_deg[:, i])]
        for a, (e, t) in enumerate(series):
            first = i == 0 and a == 0
            fig.add_trace(go.Scatter(x=x, y=e, mode="lines", line=dict(color=colour, width=1.6), name="estimate",
                                     legendgroup="est", showlegend=first,
                                     hovertemplate="%{y:.2f}°<extra>estimate</extra>"), row=i + 1, col=a + 1)
            if t is not None:
                fig.add_trace(go.Scatter(x=x, y=t, mode="lines", line=dict(color="#111", width=1.2, dash="dash"),
                                         name="truth", legendgroup="truth", showlegend=first,
                                         hovertemplate="%{y:.2f}°<extra>truth</extra>"), row=i + 1, col=a + 1)
            fig.update_yaxes(title_text="degrees" if a == 0 else None, row=i + 1, col=a + 1)
    fig.update_xaxes(title_text=data.depth_label, row=n)
    fig.update_layout(template="plotly_white", height=250 * n + 90, margin=dict(l=60, r=20, t=70, b=50),
                      legend=dict(orientation="h", yref="container", y=0.995, yanchor="top", x=0))
    return fig


def needle_figure(data: EstimationData, frame_mm: float = 4.0):
    """The reconstructed needle in 3D (tracker frame, mm)."""
    est, truth, log = data.est, data.truth, data.log
    aspect, stretch = _aspect(est.position)
    traces = []
    for i in range(est.n_segments):
        colour = SEGMENT_COLOURS[i % len(SEGMENT_COLOURS)]
        p = est.position[:, i]
        traces.append(go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="lines",
                                   line=dict(color=colour, width=7), name=f"segment {i + 1}: estimated tip track",
                                   customdata=np.stack([data.depth, est.pos_std_mm[:, i]], axis=1),
                                   hovertemplate=("depth %{customdata[0]:.1f}<br>σ %{customdata[1]:.2f} mm<br>"
                                                  "(%{x:.1f}, %{y:.1f}, %{z:.1f})<extra>segment " + str(i + 1)
                                                  + "</extra>")))
        if truth is not None:
            q = truth.position[:, i]
            traces.append(go.Scatter3d(x=q[:, 0], y=q[:, 1], z=q[:, 2], mode="lines",
                                       line=dict(color="#111", width=3, dash="dash"),
                                       name=f"segment {i + 1}: true tip track", legendgroup="truth",
                                       showlegend=i == 0, hoverinfo="skip"))
        if log is not None:
            s = log.sensors[:, i]
            ok = np.all(np.isfinite(s), axis=1)
            traces.append(go.Scatter3d(x=s[ok, 0], y=s[ok, 1], z=s[ok, 2], mode="markers",
                                       marker=dict(size=1.5, color=colour, opacity=0.35),
                                       name=f"segment {i + 1}: EM sensor samples",
                                       hovertemplate="sensor (%{x:.2f}, %{y:.2f}, %{z:.2f})<extra></extra>"))
        # final tip frame: x (direction of travel) red, y green, z blue; drawn divided by the
        # axis stretch so that on screen it shows the true angles of the frame
        last = np.flatnonzero(np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(est.quaternion[:, i]), axis=1))
        if last.size:
            r = last[-1]
            R = quaternion_to_matrix(est.quaternion[r, i])
            for a, axis_colour in enumerate(("#e41a1c", "#4daf4a", "#377eb8")):
                end = p[r] + frame_mm * R[:, a] / stretch
                traces.append(go.Scatter3d(x=[p[r, 0], end[0]], y=[p[r, 1], end[1]], z=[p[r, 2], end[2]],
                                           mode="lines", line=dict(color=axis_colour, width=6),
                                           name="final tip frames (x red, y green, z blue)",
                                           legendgroup="frames", showlegend=i == 0 and a == 0, hoverinfo="skip"))
    titles = [f"{a} mm" + (f" (×{stretch[k]:.3g})" if stretch[k] > 1.01 else "") for k, a in enumerate("xyz")]
    fig = go.Figure(traces)
    fig.update_layout(template="plotly_white", height=620, margin=dict(l=0, r=0, t=10, b=0),
                      legend=dict(x=0, y=1, bgcolor="rgba(255,255,255,0.75)"),
                      scene=dict(domain=dict(x=[0.18, 1.0], y=[0.0, 1.0]), aspectmode="manual", aspectratio=dict(x=aspect[0], y=aspect[1], z=aspect[2]),
                                 xaxis_title=titles[0], yaxis_title=titles[1], zaxis_title=titles[2],
                                 camera=dict(eye=dict(x=0.3, y=-0.85, z=0.5))))
    return fig, stretch


def _aspect(position: np.ndarray, floor: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Scene aspect ratios and the stretch of each axis.

    A needle track is long and nearly straight: drawn to scale, its bends vanish. Each
    axis gets at least ``floor`` of the longest axis's length on screen; ``stretch`` says
    by how much an axis is then magnified against true scale (1 = to scale).
    """
    pts = np.asarray(position, dtype=float).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    ranges = np.ptp(pts, axis=0) if len(pts) else np.ones(3)
    ranges = np.maximum(ranges, 1e-6)
    true = ranges / ranges.max()
    aspect = np.maximum(true, floor)
    return aspect, aspect / true


def estimation_report_html(est_path: str | Path) -> str:
    """The estimation report of an EST.csv as one HTML string."""
    data = load_estimation(est_path)
    est = data.est
    info = [
        ("estimate", f"{data.path} ({len(est.t)} rows, {est.n_segments} segments, t {est.t[0]:g}–{est.t[-1]:g} s)"),
        ("truth", "truth.csv beside it" if data.truth is not None else "none (no truth.csv beside the estimate)"),
        ("insertion log", "log.csv beside it" if data.log is not None else "none"),
        ("x axis", data.depth_label),
    ]
    cols = ["segment", "median σ mm"]
    if data.truth is not None:
        cols += ["median |e| mm", "95 % |e| mm", "final |e| mm", "median orient. °", "median |torsion err| °",
                 "95 % |torsion err| °", "|e| ≤ 2σ"]
    sections = [Section("Estimate", (facts(info), table(cols, summary_rows(data), left_columns=(0,))))]
    if data.truth is not None:
        sections.append(Section("Errors against the truth", (Figure("errors", error_figure(data), height_px=380, caption=(
            "Position error against 2σ = 2·√trace(P_pos) (dotted), the band a consistent filter's error stays in most "
            "of the time; orientation error is the angle of the rotation between estimated and true tip frames; "
            "torsion error is wrapped to (−180°, 180°].")),)))
    sections.append(Section("Tip position over insertion depth", (Figure(
        "position", position_figure(data), height_px=250 * est.n_segments + 90, caption=(
            "Shaded: ±2σ with σ = pos_std_mm = √trace(P_pos); the file keeps the trace only, so this per-axis band "
            "is conservative (wider than the per-axis 2σ).")),)))
    sections.append(Section("Orientation and torsion over insertion depth", (Figure(
        "orientation", orientation_figure(data), height_px=250 * est.n_segments + 90, caption=(
            "Yaw and pitch of the tip frame's x axis (direction of travel) in the tracker frame; torsion φ is the roll "
            "about that axis (CONTRACTS §4).")),)))
    fig3d, stretch = needle_figure(data)
    stretched = ", ".join(f"{a} ×{stretch[k]:.3g}" for k, a in enumerate("xyz") if stretch[k] > 1.01)
    sections.append(Section("Reconstructed needle (3D)", (Figure("needle3d", fig3d, height_px=620, caption=(
        "Each segment's estimated tip track — the body of a follow-the-leader needle lies along it — with the truth "
        "dashed, the EM sensor samples of the log as dots and the final estimated tip frames as axes. "
        "Tracker frame, mm" + (f"; axes stretched for visibility: {stretched} (the tip frames are drawn "
                                "unstretched, at their true angles)." if stretched else ", to scale."))),)))
    if data.truth is None:
        sections.append(Section("Note", (note("No truth.csv beside the estimate: errors are not shown."),)))
    return render_page(f"needlenav estimation report — {data.path.name}",
                       f"{data.path}  ·  needlenav {__version__}", sections)
