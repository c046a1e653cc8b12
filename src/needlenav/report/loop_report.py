"""The closed-loop report: what happened during one ``needlenav loop`` insertion.

``loop_report_html(folder)`` reads the folder's ``summary.json``, ``truth.csv``, ``est.csv``,
``log.csv``, ``commands.csv`` and ``replans.jsonl`` (CONTRACTS §6) and the plan.json it
followed (``summary.json``'s ``plan.plan_json``; the report says so when it has moved), and
returns one self-contained HTML page with

1. the outcome: strategy, mismatch (the drawn values), target error, deviation, the true
   track's minimum surface clearance, the replans and their measured times;
2. a 3D view: the brain surface and the obstacles *near the path* (the label map cropped to
   the box around the paths and the true track, +15 mm), the planned path, every
   replanned path (from its start pose), the true leading tip's track and the estimated
   one (the on-line EKF), and the replans' start poses;
3. along the insertion depth (the true leading tip's arc length, ``truth.csv depth_mm``):
   the true tip's distance from the path being followed, the estimate's tip error
   |p_est - p_true| of the leading segment, the commanded curvature |kappa| against the
   needle's limit k 20 mm, and the estimated torsion against the truth;
4. the replans as a table (time, depth, trigger, outcome, ms, length).

The style follows :mod:`.planning_report` and :mod:`.estimation_report` (plotly, one page).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from .. import __version__
from ..errors import BadInputError
from ..io.estimate_csv import read_track
from ..io.insertion_log import read_insertion_log
from ..io.plan_json import read_plan_json
from ..loop.controller import K_NEEDLE, MAX_OFFSET_MM
from ..loop.outputs import read_numeric_csv, read_replans
from ..loop.path import ReferencePath
from . import figures as F
from .html import Figure, Section, facts, note, render_page, table

TRUE_COLOUR, EST_COLOUR, PLAN_COLOUR, REPLAN_COLOUR = "#111111", "#1f77b4", "#d62ad0", "#ff9500"


def _xyz(p) -> str:
    return "(" + ", ".join(f"{v:.1f}" for v in p) + ")"


def _g(v, spec=".2f") -> str:
    return "—" if v is None else format(v, spec)


def load_loop(folder: Path) -> dict:
    try:
        summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise BadInputError(f"{folder}/summary.json: cannot read ({exc})") from None
    for name in ("truth.csv", "est.csv", "log.csv", "commands.csv"):
        if not (folder / name).is_file():
            raise BadInputError(f"{folder}: no {name} (not a complete needlenav loop folder)")
    data = {"summary": summary, "truth": read_numeric_csv(folder / "truth.csv"), "est": read_track(folder / "est.csv"),
            "log": read_insertion_log(folder / "log.csv", 4), "commands": read_numeric_csv(folder / "commands.csv"),
            "replans": read_replans(folder / "replans.jsonl") if (folder / "replans.jsonl").exists() else []}
    plan_path = Path((summary.get("plan") or {}).get("plan_json", ""))
    data["plan"] = read_plan_json(plan_path) if plan_path.is_file() else None
    data["plan_path"] = plan_path
    return data


def _paths(data) -> list[np.ndarray]:
    out = []
    if data["plan"] is not None and data["plan"].best is not None:
        out.append(np.asarray(data["plan"].best.points, float))
    for r in data["replans"]:
        if r.get("ok") and r.get("points"):
            out.append(np.asarray(r["points"], float))
    return out


def _lead(data) -> tuple[np.ndarray, np.ndarray]:
    """(estimated, true) leading tip ndarray(T,3): the segment with the longest encoder length."""
    lead = np.argmax(data["log"].lengths, axis=1)
    rows = np.arange(len(lead))
    est = data["est"].position[rows, lead]
    tr = data["truth"]
    true = np.stack([tr["tip_x"], tr["tip_y"], tr["tip_z"]], axis=1)
    return est, true


def view3d(data, scene) -> go.Figure:
    est, true = _lead(data)
    paths = _paths(data)
    pts = np.concatenate([true] + paths) if paths else true
    lo, hi = pts.min(axis=0) - 15.0, pts.max(axis=0) + 15.0
    traces = []
    vol = scene.obstacles
    corners = np.array([[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    vox = np.linalg.solve(vol.affine, corners.T).T[:, :3]      # the box's corners in voxel indices
    a = np.clip(np.floor(vox.min(axis=0)).astype(int), 0, np.asarray(vol.shape[:3]) - 1)
    b = np.clip(np.ceil(vox.max(axis=0)).astype(int) + 1, 1, np.asarray(vol.shape[:3]))
    crop = np.asarray(vol.data)[a[0]:b[0], a[1]:b[1], a[2]:b[2]]
    shift = np.eye(4)
    shift[:3, 3] = a
    affine = vol.affine @ shift
    if scene.brain is not None:
        brain = np.asarray(scene.brain.data, bool)[a[0]:b[0], a[1]:b[1], a[2]:b[2]]
        mesh = F.surface_mesh(brain, affine, max_faces=30000)
        if mesh is not None:
            v, f = mesh.vertices, mesh.faces
            traces.append(go.Mesh3d(x=v[:, 0], y=v[:, 1], z=v[:, 2], i=f[:, 0], j=f[:, 1], k=f[:, 2], color="#c8b4a6",
                                    opacity=0.12, name="brain surface (near the path)", showlegend=True,
                                    hoverinfo="skip"))
    values = [int(v) for v in np.unique(crop) if v != 0]
    colours = F.class_colours(scene.labels, values)
    for value in values:
        mesh = F.surface_mesh(crop == value, affine, max_faces=20000, smooth_sigma_vox=0.6)
        if mesh is not None:
            v, f = mesh.vertices, mesh.faces
            name = scene.labels.get(str(value), f"label {value}")
            traces.append(go.Mesh3d(x=v[:, 0], y=v[:, 1], z=v[:, 2], i=f[:, 0], j=f[:, 1], k=f[:, 2],
                                    color=colours[value], opacity=0.5, name=f"{name} (label {value})",
                                    showlegend=True, hoverinfo="text", hovertext=name))
    for i, p in enumerate(paths):
        is_plan = i == 0 and data["plan"] is not None
        traces.append(go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="lines",
                                   line=dict(color=PLAN_COLOUR if is_plan else REPLAN_COLOUR, width=6 if is_plan else 4),
                                   name="planned path" if is_plan else f"replanned path #{i}",
                                   hovertemplate=("planned" if is_plan else f"replan #{i}") + "<extra></extra>"))
    traces.append(go.Scatter3d(x=true[:, 0], y=true[:, 1], z=true[:, 2], mode="lines",
                               line=dict(color=TRUE_COLOUR, width=4), name="true leading tip"))
    traces.append(go.Scatter3d(x=est[:, 0], y=est[:, 1], z=est[:, 2], mode="lines",
                               line=dict(color=EST_COLOUR, width=3, dash="dash"), name="estimated leading tip (EKF)"))
    if data["replans"]:
        tips = np.array([r["tip"] for r in data["replans"]], float)
        traces.append(go.Scatter3d(x=tips[:, 0], y=tips[:, 1], z=tips[:, 2], mode="markers",
                                   marker=dict(size=5, color=[REPLAN_COLOUR if r["ok"] else "#888" for r in data["replans"]],
                                               symbol="diamond"),
                                   text=[f"t = {r['t']:.1f} s: {r.get('trigger', '')} — {'ok' if r['ok'] else 'failed'}"
                                         for r in data["replans"]],
                                   hovertemplate="%{text}<extra></extra>", name="replan start poses"))
    if data["plan"] is not None:
        tg = np.asarray(data["plan"].query["target"], float)
        traces.append(go.Scatter3d(x=[tg[0]], y=[tg[1]], z=[tg[2]], mode="markers", name="target",
                                   marker=dict(size=7, color="#ff3b30", symbol="diamond")))
    fig = go.Figure(traces)
    fig.update_layout(template="plotly_white", height=680, margin=dict(l=0, r=0, t=10, b=0),
                      legend=dict(x=0.0, y=1.0, bgcolor="rgba(255,255,255,0.75)"),
                      scene=dict(aspectmode="data", xaxis_title="x (R) mm", yaxis_title="y (A) mm",
                                 zaxis_title="z (S) mm"))
    return fig


def along_depth(data) -> go.Figure:
    tr = data["truth"]
    depth = tr["depth_mm"]
    est, true = _lead(data)
    paths = [ReferencePath.from_candidate(p) for p in _paths(data)]
    which = data["commands"]["path"].astype(int) if "path" in data["commands"] else np.zeros(len(depth), int)
    dev = np.full(len(depth), np.nan)
    for i, p in enumerate(paths):
        rows = which == i
        if rows.any():
            dev[rows] = p.distance(true[rows])
    e_t = np.linalg.norm(est - true, axis=1)
    kap = np.linalg.norm(np.stack([data["commands"][f"kappa_{a}"] for a in "xyz"], axis=1), axis=1)
    fig = make_subplots(rows=2, cols=2, vertical_spacing=0.16, horizontal_spacing=0.08, subplot_titles=(
        "true tip's distance from the path followed", "estimate's leading-tip error |p̂ − p|",
        "commanded curvature |κ|", "torsion of segment 1: estimate and truth"))
    fig.add_trace(go.Scatter(x=depth, y=dev, mode="lines", line=dict(color=TRUE_COLOUR), name="deviation"), 1, 1)
    fig.add_trace(go.Scatter(x=depth, y=e_t, mode="lines", line=dict(color=EST_COLOUR), name="estimate error"), 1, 2)
    fig.add_trace(go.Scatter(x=depth, y=kap, mode="lines", line=dict(color="#2ca02c"), name="|κ|"), 2, 1)
    fig.add_hline(y=K_NEEDLE * MAX_OFFSET_MM, line=dict(color="#d62728", dash="dash"), row=2, col=1,
                  annotation_text="k · 20 mm", annotation_position="top left")
    fig.add_trace(go.Scatter(x=depth, y=data["est"].roll_deg[:, 0], mode="lines", line=dict(color=EST_COLOUR),
                             name="φ₁ estimated"), 2, 2)
    fig.add_trace(go.Scatter(x=depth, y=tr["true_1_roll_deg"], mode="lines", line=dict(color=TRUE_COLOUR, dash="dot"),
                             name="φ₁ true"), 2, 2)
    for r in data["replans"]:
        d = float(np.interp(r["t"], tr["t"], depth))
        fig.add_vline(x=d, line=dict(color=REPLAN_COLOUR if r["ok"] else "#999", dash="dot"), row=1, col=1)
    fig.update_xaxes(title_text="insertion depth (mm, true leading tip)")
    fig.update_yaxes(title_text="mm", row=1, col=1)
    fig.update_yaxes(title_text="mm", row=1, col=2)
    fig.update_yaxes(title_text="mm⁻¹", row=2, col=1)
    fig.update_yaxes(title_text="deg", row=2, col=2)
    fig.update_layout(template="plotly_white", height=640, margin=dict(l=60, r=20, t=40, b=50), showlegend=False)
    return fig


def loop_report_html(folder: str | Path) -> str:
    from .planning_report import load_plan_scene

    folder = Path(folder)
    data = load_loop(folder)
    s = data["summary"]
    mis = s.get("mismatch_drawn", {})
    rows = [("strategy", s["strategy"]), ("mismatch preset", f"{s['mismatch']} (drawn: " + ", ".join(
                f"{k} {v:.3g}" for k, v in mis.items()) + ")"), ("seed", str(s["seed"])),
            ("target error (final true tip to target)", f"{s['target_error_mm']:.2f} mm"),
            ("max deviation from the path followed", f"{s['max_deviation_mm']:.2f} mm"),
            ("min true surface clearance (every 0.1 mm)", f"{s['min_true_surface_clearance_mm']:.2f} mm"
             + (" — COLLISION" if s["collided"] else "")),
            ("replans", f"{s['replans']} ({s.get('replans_ok', '?')} successful); measured ms median "
                        f"{_g(s['replan_ms']['median'], '.0f')}, p95 {_g(s['replan_ms']['p95'], '.0f')}, "
                        f"max {_g(s['replan_ms']['max'], '.0f')}"),
            ("estimate", f"tip error median {_g(s['estimate']['e_t_median_mm'])} mm, torsion error p95 "
                         f"{_g(s['estimate']['roll_p95_deg'], '.1f')}°"),
            ("stop", f"{s.get('stop_reason', '')} after {s.get('rows', '?')} rows")]
    sections = [Section("Outcome", (facts(rows),))]
    if data["plan"] is not None:
        scene, _ = load_plan_scene(data["plan"], data["plan_path"])
        sections.append(Section("3D view", (Figure("loop3d", view3d(data, scene), height_px=680, caption=(
            "The planned path (magenta), replanned paths (orange) from their start poses (diamonds), the true "
            "leading tip's track (black) and the on-line estimate (blue, dashed); the obstacles and the brain "
            "surface within 15 mm of them. World RAS mm.")),)))
    else:
        sections.append(Section("3D view", (note(f"the plan {data['plan_path']} named in summary.json is not there: "
                                                 "no scene view"),)))
    sections.append(Section("Along the insertion", (Figure("depth", along_depth(data), height_px=640, caption=(
        "Deviation: the true leading tip's distance from the path followed at that row (dotted lines: replans). "
        "The estimate's error is that of the leading segment's tip.")),)))
    if data["replans"]:
        sections.append(Section("Replans", (table(
            ["t s", "depth mm", "trigger", "ok", "ms", "length mm", "from (RAS mm)"],
            [[f"{r['t']:.1f}", _g(r.get("depth_mm"), ".1f"), r.get("trigger", ""), "yes" if r["ok"] else
              "no: " + r.get("reason", ""), f"{r['ms']:.0f}", _g(r.get("length_mm"), ".1f"), _xyz(r["tip"])]
             for r in data["replans"]], left_columns=(2, 3), wrap_columns=(2, 3)),)))
    return render_page(f"needlenav closed-loop report — {folder.resolve().name}",
                       f"{folder}  ·  needlenav {__version__}", sections)
