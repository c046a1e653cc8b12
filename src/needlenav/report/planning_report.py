"""The planning report: what a surgeon looks at to choose among the candidate paths.

``planning_report_html(plan_dir)`` reads ``plan_dir/plan.json`` (CONTRACTS §3) with the
one plan.json reader, :func:`needlenav.io.plan_json.read_plan_json`, reloads the scene it
names (``"scene": {"source": "mni" | path, "brain": path | null}``) and returns one
self-contained HTML page with

1. the query, the needle and the outcome (candidates, failures, time);
2. an interactive 3D view: the workspace surface (brain mask; the volume's box without
   one), each obstacle class in its colour (thesis Fig. 3.6b: ventricles blue, thalamus
   yellow, globus pallidus green, vessels — here the sulcal-CSF proxy — red), the entry
   area (the surface within ``entry_radius_mm`` of the query's entry point, green) with
   its entry points (feasible ones coloured by the cost of their path, failed ones as
   grey crosses with the reason on hover), every candidate coloured by its cost
   F_cost (thesis eq. 3.6) and the best one highlighted; hovering a path shows its metrics;
3. the candidate table (best first, as plan.json orders them) and the failures;
4. for the best path, the surface clearance (clearance − needle radius, CONTRACTS §2) and
   the curvature along the arc length, against their limits (0 mm and ``kmax``). The
   clearance is sampled every 0.1 mm along the polyline through ``points`` — the
   contract's own collision rule — so its minimum is the verifier's d_min. The curvature
   is the NURBS's true curvature |C' × C''| / |C'|³ when plan.json carries the curve,
   and otherwise (piece-wise linear planners such as A*) the discrete Menger curvature of
   the polyline (see :func:`needlenav.geometry.polyline.windowed_curvature`);
5. three orthogonal slices through the target (axial, coronal, sagittal) with the
   obstacle classes over the T1 (``mni``) or over the brain mask, and the best path's
   trace: its projection onto the plane dotted, the part within ±2 mm of the plane solid.

A plan from a pose (plan.json's ``query`` holds ``heading``; CONTRACTS §3) shows, in
the summary, the tip, the heading and where the target lies in the pose's reachable set
(:mod:`needlenav.planning.reachability`), and, in the 3D view, the tip, a 15 mm arrow
along the heading and the dead zone beside it (the horn torus swept by the k_max circles
tangent to the heading), instead of an entry area.

Relative scene paths in plan.json are looked up first as given (relative to the current
folder, as ``needlenav plan`` received them), then relative to the plan's folder.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import plotly.graph_objects as go
from plotly.colors import sample_colorscale
from plotly.subplots import make_subplots

from .. import __version__
from ..errors import BadInputError
from ..geometry import polyline
from ..io.plan_json import read_plan_json
from ..planning.plan import Candidate, Plan
from ..scene.loading import load_scene
from ..scene.mni import mni_t1
from . import figures as F
from .html import Figure, Html, Section, esc, facts, note, render_page, table

TRACE_SLAB_MM = 2.0


def _query_point(plan: Plan, key: str) -> np.ndarray:
    """The query's ``entry`` (EP0) or ``target`` (TP), world RAS mm."""
    return np.asarray(plan.query[key], dtype=float)


# ------------------------------------------------------------------------ the scene


def _resolve(path_text: str, plan_path: Path, what: str) -> Path:
    p = Path(path_text).expanduser()
    for candidate in ([p] if p.is_absolute() else [p, plan_path.parent / p]):
        if candidate.exists():
            return candidate
    raise BadInputError(f"{plan_path}: the {what} {path_text!r} named in scene does not exist")


def load_plan_scene(plan: Plan, plan_path: Path):
    """(scene, background Volume or None): the scene that ``plan`` (read from ``plan_path``)
    names, and an image to show under it."""
    source, brain = plan.scene["source"], plan.scene["brain"]
    if source == "mni":
        scene = load_scene(builtin="mni")
        background = mni_t1()
    else:
        obstacles = _resolve(source, plan_path, "obstacle label map")
        brain = _resolve(brain, plan_path, "brain mask") if brain else None
        scene = load_scene(obstacles=obstacles, brain=brain)
        background = None
    if plan.scene["labels"]:
        scene = replace(scene, labels=dict(plan.scene["labels"]))
    return scene, background


# ------------------------------------------------------------------------ figures


def _xyz(p) -> str:
    return "(" + ", ".join(f"{v:.1f}" for v in p) + ")"


def _g(value, spec: str = ".4g") -> str:
    """A metric for display; CONTRACTS §3 lets A* leave k_max and cost null (not judged)."""
    return "not judged" if value is None else format(value, spec)


def _colour_by(cands) -> tuple[np.ndarray, str, str]:
    """What the paths are coloured by: cost F, or the length where a planner leaves the cost
    null (A*); (values, colour-bar title, legend word)."""
    if all(c.metrics["cost"] is not None for c in cands):
        return np.array([c.metrics["cost"] for c in cands], float), "cost F", "cost"
    return np.array([c.metrics["length_mm"] for c in cands], float), "length mm", "length"


def _hover(rank: int, c: Candidate, best: bool) -> str:
    m = c.metrics
    head = f"<b>{'best path' if best else 'candidate'} #{rank}</b>"
    return (f"{head}<br>cost F = {_g(m['cost'])}<br>length = {m['length_mm']:.1f} mm"
            f" (l̂ = {m['normalized_length_pct']:.2f} %)<br>d_min = {m['d_min_mm']:.2f} mm,"
            f" d̄ = {m['d_mean_mm']:.2f} mm<br>k_max = {_g(m['k_max_per_mm'])} mm⁻¹"
            f"<br>entry {_xyz(c.entry)}<extra></extra>")


def _cost_colours(costs: np.ndarray) -> tuple[list[str], float, float]:
    lo, hi = float(np.min(costs)), float(np.max(costs))
    span = hi - lo if hi > lo else 1.0
    return sample_colorscale("Viridis", list((costs - lo) / span)), lo, hi


def _mesh_trace(mesh: F.Mesh, colour: str, name: str, opacity: float, hover: str | None = None):
    v, f = mesh.vertices, mesh.faces
    return go.Mesh3d(x=v[:, 0], y=v[:, 1], z=v[:, 2], i=f[:, 0], j=f[:, 1], k=f[:, 2],
                     color=colour, opacity=opacity, name=name, showlegend=True, flatshading=False,
                     lighting=dict(ambient=0.55, diffuse=0.7, specular=0.15, roughness=0.6, fresnel=0.1),
                     lightposition=dict(x=1000, y=1000, z=2000),
                     hoverinfo="skip" if hover is None else "text", hovertext=hover)


def _side_view(outward: np.ndarray, along: np.ndarray, distance: float = 1.5) -> np.ndarray:
    """Plotly camera eye (scene units) looking at the centre from the side of ``outward``,
    perpendicular to ``along``, raised by 25 degrees."""
    d = along / (np.linalg.norm(along) or 1.0)
    v = outward - np.dot(outward, d) * d
    if np.linalg.norm(v[:2]) < 1e-6:
        v = np.array([1.0, -1.0, 0.0]) - np.dot([1.0, -1.0, 0.0], d) * d
    horizontal = np.array([v[0], v[1], 0.0])
    horizontal /= np.linalg.norm(horizontal) or 1.0
    elevation = np.radians(25.0)
    return distance * (np.cos(elevation) * horizontal + np.array([0.0, 0.0, np.sin(elevation)]))


def view3d_figure(plan: Plan, scene, face_budget: int = 60000):
    """The interactive 3D scene (see the module docstring, item 2)."""
    entry, target, radius = _query_point(plan, "entry"), _query_point(plan, "target"), plan.query["entry_radius_mm"]
    traces = []
    workspace = scene.workspace_mask
    surface = F.surface_mesh(workspace, scene.obstacles.affine, max_faces=face_budget)
    if surface is not None:
        label = "brain surface (workspace mask)" if scene.brain is not None else "volume box (no brain mask)"
        traces.append(_mesh_trace(surface, "#c8b4a6", label, 0.13))
    labels_data = np.asarray(scene.obstacles.data)
    values = [int(v) for v in np.unique(labels_data) if v != 0]
    colours = F.class_colours(scene.labels, values)
    for value in values:
        name = scene.labels.get(str(value), f"label {value}")
        mesh = F.surface_mesh(labels_data == value, scene.obstacles.affine, max_faces=face_budget // 2,
                              smooth_sigma_vox=0.6)
        if mesh is not None:
            superficial = any(key in name.lower() for key in ("vessel", "csf"))
            traces.append(_mesh_trace(mesh, colours[value], f"{name} (label {value})",
                                      0.25 if superficial else 0.9, hover=name))
    if surface is not None and radius > 0:
        patch = F.patch_within(surface, entry, radius)
        if patch is not None:
            traces.append(_mesh_trace(patch, "#35c759", f"entry area (r = {radius:g} mm)", 0.6))
    cands = plan.candidates
    if cands:
        costs, colour_title, colour_word = _colour_by(cands)
        line_colours, lo, hi = _cost_colours(costs)
        order = list(range(1, len(cands))) + [0]  # the best (first) drawn last, on top
        for i in order:
            c = cands[i]
            is_best = i == 0
            pts = c.points
            traces.append(go.Scatter3d(
                x=pts[:, 0], y=pts[:, 1], z=pts[:, 2], mode="lines",
                line=dict(color=F.BEST_COLOUR if is_best else line_colours[i], width=11 if is_best else 4),
                name=(f"best path #{i + 1} (cost {_g(c.metrics['cost'], '.3g')})" if is_best
                      else f"candidates (coloured by {colour_word})"),
                legendgroup="best" if is_best else "candidates", showlegend=is_best or i == order[0],
                hovertemplate=_hover(i + 1, c, is_best)))
        entries = np.array([c.entry for c in cands])
        traces.append(go.Scatter3d(
            x=entries[:, 0], y=entries[:, 1], z=entries[:, 2], mode="markers", name="entry points (feasible)",
            marker=dict(size=5, color=costs, colorscale="Viridis", cmin=lo, cmax=hi if hi > lo else lo + 1,
                        colorbar=dict(title=dict(text=colour_title), len=0.55, x=1.0, thickness=14),
                        line=dict(color="#222", width=1)),
            text=[f"#{i + 1}" for i in range(len(cands))],
            hovertemplate="entry point %{text}<br>(%{x:.1f}, %{y:.1f}, %{z:.1f})<extra></extra>"))
    if plan.failures:
        fe = np.array([f.entry for f in plan.failures])
        traces.append(go.Scatter3d(
            x=fe[:, 0], y=fe[:, 1], z=fe[:, 2], mode="markers", name="entry points (no feasible path)",
            marker=dict(size=4, color="#555555", symbol="x"),
            text=[esc(f.reason) for f in plan.failures],
            hovertemplate="no feasible path: %{text}<br>(%{x:.1f}, %{y:.1f}, %{z:.1f})<extra></extra>"))
    traces.append(go.Scatter3d(
        x=[target[0]], y=[target[1]], z=[target[2]], mode="markers", name="target (TP)",
        marker=dict(size=7, color="#ff3b30", symbol="diamond", line=dict(color="#000", width=1)),
        hovertemplate="target (%{x:.1f}, %{y:.1f}, %{z:.1f})<extra></extra>"))
    traces += pose_traces(plan)
    traces.append(go.Scatter3d(
        x=[entry[0]], y=[entry[1]], z=[entry[2]], mode="markers",
        name="needle tip (start pose)" if "heading" in plan.query else "query entry (EP₀)",
        marker=dict(size=6, color="#35c759", symbol="circle-open", line=dict(width=3)),
        hovertemplate="query entry EP₀ (%{x:.1f}, %{y:.1f}, %{z:.1f})<extra></extra>"))
    # look at the paths side on: from the side of the entry point, perpendicular to the
    # entry-target line, a little from above
    lo_b, hi_b = F.world_bounds(scene.obstacles)
    centre = 0.5 * (lo_b + hi_b)
    eye = _side_view(entry - centre, target - entry)
    fig = go.Figure(traces)
    fig.update_layout(
        template="plotly_white", height=720, margin=dict(l=0, r=0, t=10, b=0),
        legend=dict(x=0.0, y=1.0, bgcolor="rgba(255,255,255,0.75)", font=dict(size=12)),
        scene=dict(domain=dict(x=[0.17, 0.95], y=[0.0, 1.0]), aspectmode="data", xaxis_title="x (R) mm", yaxis_title="y (A) mm", zaxis_title="z (S) mm",
                   camera=dict(eye=dict(x=float(eye[0]), y=float(eye[1]), z=float(eye[2])),
                               up=dict(x=0, y=0, z=1))),
        uirevision="keep")
    return fig, colours


def pose_traces(plan: Plan, arrow_mm: float = 15.0) -> list:
    """A pose plan's heading arrow and dead zone (empty for an entry-area plan)."""
    if "heading" not in plan.query:
        return []
    from ..planning.reachability import PoseReach

    tip, h = _query_point(plan, "entry"), np.asarray(plan.query["heading"], float)
    reach = PoseReach.build(tip, h, float(plan.needle["kmax_per_mm"]))
    surf = reach.dead_zone_surface(40, 40)
    end = tip + arrow_mm * reach.heading
    return [go.Surface(x=surf[..., 0], y=surf[..., 1], z=surf[..., 2], opacity=0.12, showscale=False,
                       colorscale=[[0, "#ff9500"], [1, "#ff9500"]], name="dead zone (k_max circles tangent "
                       "to the heading)", showlegend=True, hoverinfo="skip"),
            go.Scatter3d(x=[tip[0], end[0]], y=[tip[1], end[1]], z=[tip[2], end[2]], mode="lines",
                         line=dict(color="#ff9500", width=8), name=f"heading ({arrow_mm:g} mm)",
                         hovertemplate="heading<extra></extra>"),
            go.Cone(x=[end[0]], y=[end[1]], z=[end[2]], u=[h[0]], v=[h[1]], w=[h[2]], sizemode="absolute",
                    sizeref=4.0, anchor="tip", showscale=False, colorscale=[[0, "#ff9500"], [1, "#ff9500"]],
                    hoverinfo="skip", name="heading", showlegend=False)]


def pose_summary(plan: Plan) -> list[tuple[str, str]]:
    """Summary rows of a pose plan: tip, heading, where the target lies for the pose."""
    from ..planning.reachability import PoseReach

    tip, h = _query_point(plan, "entry"), np.asarray(plan.query["heading"], float)
    target = _query_point(plan, "target")
    reach = PoseReach.build(tip, h, float(plan.needle["kmax_per_mm"]))
    why = reach.certificate(target)
    angle = np.degrees(np.arccos(np.clip((target - tip) @ reach.heading / np.linalg.norm(target - tip), -1, 1)))
    first = plan.timing_s.get("first_verified")
    return [("start pose: tip (RAS mm)", _xyz(tip) + " (used as given, not snapped)"),
            ("heading (unit vector)", "(" + ", ".join(f"{v:.3f}" for v in reach.heading) + ")"
             + f", {angle:.1f}° from the tip→target direction"),
            ("target for this pose", why or "in the reachable set (outside the dead zone of the k_max circles "
             "tangent to the heading)"),
            ("time to the first verified path", f"{1000 * first:.0f} ms" if first is not None else "—")]


def best_path_profiles(plan: Plan, scene) -> dict:
    """Clearance and curvature along the best path's arc length (see item 4 of the module docstring).

    Returns ``{"s_clear", "surface_clearance", "s_curv", "curvature", "curvature_source"}``.
    """
    best = plan.best
    s, pts = polyline.resample(best.points, 0.1)
    clearance = scene.surface_clearance(pts, float(plan.needle["diameter_mm"]) / 2.0)  # exact, as d_min
    if best.curve is not None:
        curve = best.curve
        u = curve.arc_length_parameters(0.25)
        s_curv = polyline.cumulative_length(curve.evaluate(u))
        kappa = curve.curvature(u)
        source = "curvature of the NURBS curve |C′×C″|/|C′|³"
    else:
        s_curv, kappa = polyline.windowed_curvature(best.points)
        source = "discrete (Menger) curvature of the polyline, ±2 mm window (no curve in plan.json)"
    return {"s_clear": s, "surface_clearance": clearance, "s_curv": s_curv, "curvature": kappa,
            "curvature_source": source}


def profiles_figure(plan: Plan, profiles: dict):
    kmax = float(plan.needle["kmax_per_mm"])
    fig = make_subplots(rows=1, cols=2, horizontal_spacing=0.08, subplot_titles=(
        "surface clearance (clearance − needle radius)", "curvature"))
    s, c = profiles["s_clear"], profiles["surface_clearance"]
    fig.add_trace(go.Scatter(x=s, y=c, mode="lines", line=dict(color=F.BEST_COLOUR, width=2),
                             name="surface clearance", hovertemplate="s = %{x:.1f} mm<br>clearance %{y:.2f} mm<extra></extra>"),
                  row=1, col=1)
    imin = int(np.argmin(c))
    fig.add_trace(go.Scatter(x=[s[imin]], y=[c[imin]], mode="markers+text", marker=dict(size=8, color="#000"),
                             text=[f"min {c[imin]:.2f} mm"], textposition="top right", name="minimum clearance",
                             hovertemplate="minimum %{y:.2f} mm at s = %{x:.1f} mm<extra></extra>"), row=1, col=1)
    fig.add_hline(y=0.0, line=dict(color="#d62728", dash="dash"), row=1, col=1,
                  annotation_text="limit 0 mm (collision)", annotation_position="bottom right")
    sk, k = profiles["s_curv"], profiles["curvature"]
    fig.add_trace(go.Scatter(x=sk, y=k, mode="lines", line=dict(color="#1f77b4", width=2), name="curvature",
                             hovertemplate="s = %{x:.1f} mm<br>κ %{y:.4g} mm⁻¹<extra></extra>"), row=1, col=2)
    fig.add_hline(y=kmax, line=dict(color="#d62728", dash="dash"), row=1, col=2,
                  annotation_text=f"k_max = {kmax:g} mm⁻¹ (needle)", annotation_position="top left")
    top = max(1.15 * kmax, 1.05 * float(np.max(k)) if len(k) else 0.0)
    fig.update_yaxes(title_text="mm", row=1, col=1, zeroline=True)
    fig.update_yaxes(title_text="mm⁻¹", range=[0, top], row=1, col=2)
    fig.update_xaxes(title_text="arc length from the entry point (mm)")
    fig.update_layout(template="plotly_white", height=380, margin=dict(l=60, r=20, t=40, b=50), showlegend=False)
    return fig


def slices_figure(plan: Plan, scene, background, colours: dict, max_pixels: int = 256):
    """Axial, coronal and sagittal planes through the target with the best path's trace."""
    target = _query_point(plan, "target")
    names = ("axial", "coronal", "sagittal")
    titles = tuple(f"{n} {'xyz'[F.PLANES[n][0]]} = {target[F.PLANES[n][0]]:.1f} mm" for n in names)
    fig = make_subplots(rows=1, cols=3, horizontal_spacing=0.05, subplot_titles=titles)
    bounds = F.world_bounds(scene.obstacles)
    if scene.brain is not None:  # show the brain, not the empty margin of the volume
        pts = scene.brain.world_coordinates(np.asarray(scene.brain.data, dtype=bool))
        bounds = (np.maximum(pts.min(axis=0) - 5.0, bounds[0]), np.minimum(pts.max(axis=0) + 5.0, bounds[1]))
    best = plan.best
    for col, name in enumerate(names, start=1):
        fixed, ha, va = F.PLANES[name]
        value = float(target[fixed])
        lab = F.sample_slice(scene.obstacles, name, value, order=0, max_pixels=max_pixels, bounds=bounds)
        brain = (F.sample_slice(scene.brain, name, value, order=0, max_pixels=max_pixels, bounds=bounds).values != 0
                 if scene.brain is not None else None)
        bg = (F.sample_slice(background, name, value, order=1, max_pixels=max_pixels, bounds=bounds).values
              if background is not None else None)
        rgb = F.compose_rgb(bg, lab.values, colours, brain=brain)
        fig.add_trace(go.Image(source=F.png_data_uri(rgb), x0=lab.h0, dx=lab.spacing, y0=lab.v0, dy=lab.spacing,
                               hoverinfo="skip", name=name), row=1, col=col)
        if best is not None:
            pts = best.points
            fig.add_trace(go.Scatter(x=pts[:, ha], y=pts[:, va], mode="lines",
                                     line=dict(color=F.BEST_COLOUR, width=1.5, dash="dot"), name="path (projected)",
                                     hoverinfo="skip", showlegend=col == 1, legendgroup="proj"), row=1, col=col)
            near = np.abs(pts[:, fixed] - value) <= TRACE_SLAB_MM
            hx = np.where(near, pts[:, ha], np.nan)
            hy = np.where(near, pts[:, va], np.nan)
            fig.add_trace(go.Scatter(x=hx, y=hy, mode="lines", line=dict(color=F.BEST_COLOUR, width=4),
                                     name=f"path within ±{TRACE_SLAB_MM:g} mm of the plane", hoverinfo="skip",
                                     showlegend=col == 1, legendgroup="near"), row=1, col=col)
            fig.add_trace(go.Scatter(x=[best.entry[ha]], y=[best.entry[va]], mode="markers",
                                     marker=dict(size=8, color="#35c759", line=dict(color="#000", width=1)),
                                     name="entry point (projected)", showlegend=col == 1, legendgroup="ep",
                                     hovertemplate="entry (projected)<extra></extra>"), row=1, col=col)
        fig.add_trace(go.Scatter(x=[target[ha]], y=[target[va]], mode="markers",
                                 marker=dict(size=10, color="#ff3b30", symbol="x", line=dict(color="#fff", width=1)),
                                 name="target", showlegend=col == 1, legendgroup="tp",
                                 hovertemplate="target<extra></extra>"), row=1, col=col)
        axis = "" if col == 1 else str(col)
        fig.update_xaxes(title_text=F.AXIS_NAMES[ha], range=[bounds[0][ha], bounds[1][ha]], row=1, col=col,
                         showgrid=False, zeroline=False)
        fig.update_yaxes(title_text=F.AXIS_NAMES[va], range=[bounds[0][va], bounds[1][va]], autorange=False,
                         scaleanchor=f"x{axis}", scaleratio=1, row=1, col=col, showgrid=False, zeroline=False)
    # legend entries for the obstacle classes (the image itself has none)
    for value, colour in colours.items():
        fig.add_trace(go.Scatter(x=[None], y=[None], mode="markers", marker=dict(size=10, color=colour, symbol="square"),
                                 name=scene.labels.get(str(value), f"label {value}"), showlegend=True), row=1, col=1)
    fig.update_layout(template="plotly_white", height=470, margin=dict(l=50, r=10, t=40, b=40),
                      legend=dict(orientation="h", y=-0.18, x=0.0))
    return fig


# ------------------------------------------------------------------------ the page


def candidate_rows(plan: Plan) -> list[list[str]]:
    rows = []
    for i, c in enumerate(plan.candidates):
        m = c.metrics
        total = c.timing_s.get("total")
        rows.append([f"#{i + 1}" + (" (best)" if i == 0 else ""), _xyz(c.entry),
                     f"{m['length_mm']:.1f}", f"{m['normalized_length_pct']:.2f}", f"{m['d_min_mm']:.2f}",
                     f"{m['d_mean_mm']:.2f}", _g(m['k_max_per_mm']), _g(m['cost']),
                     f"{total:.2f}" if total is not None else "—"])
    return rows


def planning_report_html(plan_dir: str | Path) -> str:
    """The planning report of ``plan_dir`` (a folder with plan.json) as one HTML string."""
    plan_dir = Path(plan_dir)
    plan_path = plan_dir / "plan.json"
    plan = read_plan_json(plan_path)
    scene, background = load_plan_scene(plan, plan_path)
    n_entries = len(plan.candidates) + len(plan.failures)
    query, kmax = plan.query, float(plan.needle["kmax_per_mm"])
    source, brain = plan.scene["source"], plan.scene["brain"]
    total = plan.timing_s.get("total")
    summary = [
        ("entry point EP₀ (RAS mm)", _xyz(_query_point(plan, "entry"))),
        ("entry area radius", f"{query['entry_radius_mm']:g} mm"),
        ("target TP (RAS mm)", _xyz(_query_point(plan, "target"))),
        ("planner, seed", f"{query['planner']}, {query['seed']}"),
        ("needle", f"k_max {kmax:g} mm⁻¹ (bend radius ≥ {1 / kmax:.0f} mm), "
                   f"diameter {plan.needle['diameter_mm']:g} mm"),
        ("scene", ("built-in MNI152 brain (mni)" if source == "mni" else source)
         + (f", brain mask {brain}" if brain and source != "mni" else "")
         + f", voxels {' × '.join(f'{v:g}' for v in plan.scene['voxel_size_mm'])} mm"),
        ("obstacles", ", ".join(f"{k}: {v}" for k, v in sorted(scene.labels.items(), key=lambda kv: int(kv[0])
                                                                 if kv[0].isdigit() else 0)) or "unnamed labels"),
        ("entry points", f"{n_entries} tried, {len(plan.candidates)} with a feasible path, "
                         f"{len(plan.failures)} without"),
        ("planning time", f"{total:.1f} s" if total is not None else "—"),
    ]
    if "heading" in query:  # a plan from a pose: the tip replaces the entry area
        summary = [row for row in summary if row[0] not in ("entry point EP₀ (RAS mm)", "entry area radius",
                                                            "entry points")]
        summary[:0] = pose_summary(plan)
    if plan.best is not None:
        b = plan.best.metrics
        summary.append(("best path", f"#1: length {b['length_mm']:.1f} mm, d_min {b['d_min_mm']:.2f} mm, "
                                     f"k_max {_g(b['k_max_per_mm'])} mm⁻¹, cost {_g(b['cost'])}"))
    sections = [Section("Query and outcome", (facts(summary),))]
    fig3d, colours = view3d_figure(plan, scene)
    sections.append(Section("3D view", (Figure("view3d", fig3d, height_px=720, caption=(
        "Drag to rotate, scroll to zoom, click a legend entry to hide it. Paths are coloured by their cost F "
        "(thesis eq. 3.6; dark = low); the best path is magenta and thicker. Hover a path for its metrics, "
        "a grey cross for why that entry point has no path. Coordinates are world RAS mm.")),)))
    if plan.candidates:
        sections.append(Section("Candidates (best first)", (
            table(["rank", "entry point (RAS mm)", "length mm", "l̂ %", "d_min mm", "d̄ mm", "k_max mm⁻¹",
                   "cost F", "time s"], candidate_rows(plan), highlight=0, left_columns=(0, 1)),
            note("d_min and d̄ are surface clearances (clearance − needle radius) over the path's points; "
                 "l̂ = 100·(length − |TP − EP|)/|TP − EP|."))))
    else:
        sections.append(Section("Candidates", (Html('<p class="error">No feasible path: every entry point failed '
                                                    '(reasons below).</p>'),)))
    if plan.failures:
        sections.append(Section("Entry points without a feasible path", (
            table(["entry point (RAS mm)", "reason"], [[_xyz(f.entry), f.reason] for f in plan.failures], left_columns=(0,),
                  wrap_columns=(1,)),)))
    if plan.best is not None:
        prof = best_path_profiles(plan, scene)
        sections.append(Section("Best path along its length", (
            Figure("profiles", profiles_figure(plan, prof), height_px=380, caption=(
                f"Left: surface clearance sampled every 0.1 mm along the path (minimum "
                f"{float(np.min(prof['surface_clearance'])):.2f} mm; plan.json d_min "
                f"{plan.best.metrics['d_min_mm']:.2f} mm). Right: {prof['curvature_source']}, "
                f"maximum {float(np.max(prof['curvature'])):.4g} mm⁻¹.")),)))
    sections.append(Section("Slices through the target", (
        Figure("slices", slices_figure(plan, scene, background, colours), height_px=470, caption=(
            "Neurological convention (patient right on the right; sagittal: anterior on the right). "
            + ("Obstacles over the MNI152 T1. " if background is not None else "Obstacles over the brain mask. ")
            + f"The best path dotted where projected, solid within ±{TRACE_SLAB_MM:g} mm of the plane.")),)))
    return render_page(f"needlenav planning report — {plan_dir.resolve().name}",
                       f"{plan_path}  ·  needlenav {__version__}", sections)
