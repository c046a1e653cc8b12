"""report.md and fig_3_7.png of `needlenav bench planning`: our tables beside the thesis's.

Fig. 3.7 (medians [quartiles], FR, statistics), KSV vs A*, Table 3.2, Table 3.3, the time to
the first curvature-feasible path beside OMPL's, the entry points KSV failed on, the median
seconds per stage and the failure reasons — from the summary, the statistics and the job
records (:mod:`.tables`).
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import numpy as np

from ...io.atomic import atomic_path
from .tables import ATTEMPT_GROUPS, failure_by_area, table_3_3_runs, values

# Thesis values (Fig. 3.7 medians; Tables 3.2, 3.3).
THESIS_FIG_3_7 = {  # the thesis's KSV is our ksv-thesis row; ksv is ours (KSV + chord + fallbacks)
    "ksv-thesis": {"normalized_length_pct": 1.19, "d_min_mm": 0.19, "d_mean_mm": 9.1, "k_max_per_mm": 6e-4,
            "cost": 0.017, "failure_rate": 0.052},
    "rg-rrt": {"normalized_length_pct": 2.92, "d_min_mm": 0.63, "d_mean_mm": 6.06, "k_max_per_mm": 0.01,
               "cost": 0.35, "failure_rate": 0.337},
    "ellipsoidal": {"normalized_length_pct": 2.35, "d_min_mm": 0.34, "d_mean_mm": 7.26, "k_max_per_mm": 6.2e-3,
                    "cost": 0.215, "failure_rate": 0.211},
}
THESIS_TABLE_3_2 = {  # A*, then KSV 25th / 50th / 75th percentiles
    "l_ratio": (1.017, (1.0005, 1.0015, 1.0029)),
    "d_min_mm": (1.04, (0.028, 0.25, 0.39)),
    "d_mean_mm": (4.89, (5.43, 5.94, 6.17)),
    "seconds": (126.0, (34.0226, 45.2476, 55.5795)),
}
THESIS_TABLE_3_3 = {"ellipsoidal": (89.58, 96.75, 107.95), "ksv": (4.19, 4.28, 5.29)}


def write_figure(path: Path, records, methods) -> None:
    """fig_3_7.png: box plots of the metrics and FR per curvature-bounded method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bounded = [m for m in methods if m != "astar"]
    panels = [("k_max_per_mm", "a) k_max [mm⁻¹]"), ("d_min_mm", "b) d_min [mm]"), ("d_mean_mm", "c) d̄ [mm]"),
              ("normalized_length_pct", "d) l̂ [%]"), ("cost", "e) F_cost"), ("failure_rate", "f) FR per entry area")]
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    for ax, (key, title) in zip(axes.ravel(), panels):
        if key == "failure_rate":
            data = [list(failure_by_area(records, m).values()) for m in bounded]
        else:
            data = [list(values(records, m, key).values()) for m in bounded]
        shown = [d if len(d) else [np.nan] for d in data]
        ax.boxplot(shown, showfliers=True)
        ax.set_xticks(range(1, len(bounded) + 1), bounded, rotation=35, ha="right", fontsize=8)
        ax.set_title(title)
        ax.grid(alpha=0.3)
    fig.suptitle("Fig. 3.7 reproduction: curvature-bounded planners on the built-in brain (successful paths)")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


# ---------------------------------------------------------------- report.md


def _verdicts(st, ref: str, others: list[str]) -> list[str]:
    """One line per baseline: Wilcoxon on F_cost (entry points) and FR (areas), and the paired F_cost difference."""
    lines = []
    for o in others:
        verdicts = []
        for key in ("cost", "failure_rate"):
            pr = next((x for x in st["metrics"][key].get(f"wilcoxon_{ref}_vs", []) if x["other"] == o), None)
            if pr is None or pr["n"] < 2 or pr["p_bonferroni"] is None:
                verdicts.append(f"{LABELS[key]}: not testable (n = {pr['n'] if pr else 0})")
                continue
            lower, higher = pr["median_reference"] < pr["median_other"], pr["median_reference"] > pr["median_other"]
            sig = pr["p_bonferroni"] < 0.05
            word = ("yes" if lower and sig else "lower but not significant" if lower
                    else f"no — {o} is lower" + (" (significant)" if sig else "") if higher else "no difference")
            verdicts.append(f"{LABELS[key]}: {word} ({ref} {_f(pr['median_reference'])} vs {_f(pr['median_other'])}, "
                            f"p_bonf {_p(pr['p_bonferroni'])}, n = {pr['n']})")
        pd = (st.get("paired_cost") or {}).get(ref, {}).get(o)
        if pd and pd["n"]:
            verdicts.append(f"paired F_cost difference {ref} − {o}: median {_f(pd['median_difference'])} "
                            f"({'≤ 0: no worse' if pd['median_difference'] <= 0 else '> 0: worse'}), {ref} cheaper "
                            f"on {_f(100 * pd['share_reference_lower'])} % of {pd['n']} shared points")
        lines.append(f"- **{o}** — " + "; ".join(verdicts))
    return lines


def _attempt_table(attempts: dict, queries) -> list[str]:
    """Which attempt of ``ksv`` solved each entry point, per entry area (tables.attempt_table)."""
    if not attempts:
        return []
    groups = [g for _, g in ATTEMPT_GROUPS] + ["none"]
    seen = [g for g in groups if any(g in c for c in attempts.values())]
    seen += sorted({g for c in attempts.values() for g in c} - set(seen))
    L = ["## Which attempt of `ksv` solved each entry point\n",
         "KSV = Fig. 3.2's volume with margin (what `ksv-thesis` does first), KSV no margin (its retry), then ours: "
         "straight chord (chosen on F_cost over the KSV's path, or when the KSV found none), free-heading arcs, "
         "cubic C/S-curves, the ellipsoid, then planning from the entry pose with headings in the reachable cone "
         "(pose fallback); none = no verified path. Without the pose fallback its points would be failures, so "
         "FR before/after it is read off this table.\n",
         "| entry area | " + " | ".join(seen) + " |", "|" + "---|" * (1 + len(seen))]
    names = [q["name"] for q in queries if q["name"] in attempts]
    for q in names:
        L.append(f"| {q} | " + " | ".join(str(attempts[q].get(g, 0)) for g in seen) + " |")
    L.append("| **all** | " + " | ".join(str(sum(attempts[q].get(g, 0) for q in names)) for g in seen) + " |")
    L.append("")
    return L


def _f(v, digits=3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, (int, np.integer)):
        return str(v)
    av = abs(v)
    if av != 0 and (av < 1e-2 or av >= 1e4):
        return f"{v:.2e}"
    return f"{v:.{digits}g}" if av < 1 else f"{v:.{digits}f}".rstrip("0").rstrip(".") if av < 100 else f"{v:.1f}"


def _p(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v:.1e}" if v < 1e-3 else f"{v:.3f}"


LABELS = {"normalized_length_pct": "l̂ [%]", "d_min_mm": "d_min [mm]", "d_mean_mm": "d̄ [mm]",
          "k_max_per_mm": "k_max [mm⁻¹]", "cost": "F_cost", "failure_rate": "FR", "length_mm": "length [mm]"}
FIG_KEYS = ("k_max_per_mm", "d_min_mm", "d_mean_mm", "normalized_length_pct", "cost")


def display_order(methods) -> list[str]:
    """The report's method order: ours, the thesis's KSV, then the rest in bench order."""
    first = [m for m in ("ksv", "ksv-thesis") if m in methods]
    return first + [m for m in methods if m not in first]


def render_report(config, queries, entries, summary, st, records) -> str:
    methods = display_order(list(summary))
    bounded = [m for m in methods if m != "astar"]
    wall = st.get("wall_time", {})
    n_entries = {q: len(v) for q, v in entries.items()}
    L = []
    L.append("# Planning benchmark — thesis chapter 3 reproduced on the built-in brain\n")
    kind = "`--quick`" if config.quick else ("full" if config.max_entries >= 20 else
                                             f"medium (`--max-entries {config.max_entries} "
                                             f"--ompl-budget {config.ompl_budget_s:g}`)")
    L.append(f"Run: {kind}; {len(queries)} entry areas × up to {config.max_entries} "
             f"entry points ({sum(n_entries.values())} points: " + ", ".join(f"{q} {n}" for q, n in n_entries.items())
             + f"); seed {config.seed}; OMPL budget {config.ompl_budget_s:g} s per entry point; needle k_max 0.014 mm⁻¹, "
             "diameter 2.5 mm.")
    L.append(f"Wall time: {_f(wall.get('all_runs_s'))} s over {wall.get('invocations', 1)} invocation(s) "
             f"(this invocation {_f(wall.get('this_run_s'))} s), {os.cpu_count()} cores.\n")
    L.append("Every path is verified (CONTRACTS §2: surface clearance ≥ 0 every 0.1 mm, curvature ≤ k_max for "
             "curvature-bounded planners) before its metrics count; metrics are medians over successful entry points "
             "[25th–75th percentile]. FR = median over entry areas of the share of entry points without a verified path "
             "(the thesis's FR); pooled = share over all points. F_cost uses our weights (a = 0.3 mm, b = 1, c = 0.1, "
             "planning/metrics.py): it ranks methods within this run; the thesis's F_cost values are context, not a target.\n")
    L.append("## Fig. 3.7 — comparison of the curvature-bounded planners (and A* for reference)\n")
    L.append("`ksv-thesis` is the thesis's planner (Fig. 3.2's volume with and without margin, nothing else) and "
             "carries the thesis's row; `ksv` is ours: the same KSV, the exact straight chord as a candidate when it "
             "is free, and the fallbacks of planning/planners/ksv.py when the KSV finds nothing. \"chord\" = share "
             "of a method's paths that are the straight segment EP–TP (within 1e-3 mm).\n")
    head = "| method | ok / points | FR | FR pooled | chord | " + " | ".join(LABELS[k] for k in FIG_KEYS) + " |"
    L.append(head)
    L.append("|" + "---|" * (5 + len(FIG_KEYS)))
    for m in methods:
        s = summary[m]
        rows = [r for r in records if r["kind"] == "grid" and r["method"] == m]
        ok = sum(r["success"] for r in rows)
        cells = []
        for k in FIG_KEYS:
            med, a, b = s["median"][k], s["q25"][k], s["q75"][k]
            cells.append(f"{_f(med)} [{_f(a)}–{_f(b)}]" if med is not None else "–")
        fr = _f(100 * s["failure_rate"]) + " %" if s["failure_rate"] is not None else "–"
        frp = _f(100 * s["failure_rate_pooled"]) + " %" if s["failure_rate_pooled"] is not None else "–"
        chord = s.get("straight_chord_share")
        chord = _f(100 * chord) + " %" if chord is not None else "–"
        if m == "astar":  # k_max and F_cost are not judged for A* (CONTRACTS §3)
            cells = ["not judged" if k in ("k_max_per_mm", "cost") else c for k, c in zip(FIG_KEYS, cells)]
        note = " (not judged on curvature or F_cost; no FR comparison)" if m == "astar" else ""
        L.append(f"| **{m}**{note} | {ok} / {len(rows)} | {fr} | {frp} | {chord} | " + " | ".join(cells) + " |")
        if m in THESIS_FIG_3_7:
            t = THESIS_FIG_3_7[m]
            L.append(f"| {m} — thesis | | {_f(100 * t['failure_rate'])} % | | | "
                     + " | ".join(_f(t[k]) for k in FIG_KEYS) + " |")
    L.append("")
    L.append("![Fig. 3.7 box plots](fig_3_7.png)\n")
    L.append("### Statistics (thesis: Friedman p < 0.05, then Wilcoxon matched pairs, Bonferroni)\n")
    L.append("Friedman over the thesis's three methods (`ksv-thesis`, ellipsoidal, RG-RRT) and over all curvature-bounded "
             "methods, on the entry points where every method in the test has a path (FR: on entry areas); post-hoc "
             "two-sided Wilcoxon KSV vs each method on the points both solved, p × (number of comparisons).\n")
    refs = [m for m in ("ksv", "ksv-thesis") if m in bounded]
    others = [m for m in bounded if m not in refs]
    for r in refs:  # one table per reference: ours, then the thesis's KSV
        L.append(f"Post-hoc Wilcoxon, `{r}` vs each baseline: p_bonf [n].\n")
        L.append("| metric | Friedman (thesis 3) p [n] | Friedman (all) p [n] | "
                 + " | ".join(f"vs {o}" for o in others) + " |")
        L.append("|" + "---|" * (3 + len(others)))
        for key in FIG_KEYS + ("failure_rate",):
            e = st["metrics"].get(key, {})
            ft, fa = e.get("friedman_thesis_methods"), e.get("friedman_all_curvature_bounded")
            cells = [f"{_p(ft['p'])} [{ft['n']}]" if ft else "–", f"{_p(fa['p'])} [{fa['n']}]" if fa else "–"]
            for o in others:
                pr = next((x for x in e.get(f"wilcoxon_{r}_vs", []) if x["other"] == o), None)
                cells.append(f"{_p(pr['p_bonferroni'])} [{pr['n']}]" if pr else "–")
            L.append(f"| {LABELS[key]} | " + " | ".join(cells) + " |")
        L.append("")
    for r in refs:
        whose = "the thesis's KSV" if r == "ksv-thesis" else "ours"
        L.append(f"### Does `{r}` ({whose}) beat every curvature-bounded baseline on F_cost and FR (p_bonf < 0.05)?\n")
        L.extend(_verdicts(st, r, others))
        L.append("")
    L.extend(_attempt_table(st.get("ksv_attempts") or {}, queries))
    a = st["astar_vs_ksv"]
    L.append("## KSV vs A* length (all entry points both solved)\n")
    L.append(f"Median length ratio KSV / A* = {_f(a['median_length_ratio_ksv_over_astar'], 4)} "
             f"[{_f(a['q25'], 4)}–{_f(a['q75'], 4)}], n = {a['n']}; share of points with KSV within 1 % of A*: "
             f"{_f(100 * a['share_within_1pct']) if a['share_within_1pct'] is not None else '–'} %. A* keeps the margin "
             "d_min ≥ needle radius (thesis: nominal catheter thickness), so it detours more than a path allowed to "
             "graze at d_min ≥ 0.\n")
    L.append("## Table 3.2 — A* vs 5 KSV repetitions on entry area 1's centre\n")
    t = st.get("table_3_2")
    if not t:
        L.append("Left to the full run (`--quick`).\n")
    else:
        L.append(f"Entry area {t['query']}, centre entry point; KSV succeeded {t['succeeded']} / {t['repetitions']}.\n")
        L.append("| | A* (ours) | A* (thesis) | KSV 25th / 50th / 75th (ours) | KSV 25th / 50th / 75th (thesis) |")
        L.append("|---|---|---|---|---|")
        for key, label in (("l_ratio", "l / l_min"), ("d_min_mm", "d_min [mm]"), ("d_mean_mm", "d̄ [mm]"),
                           ("seconds", "comp. time [s]")):
            ours_a = _f(t["astar"][key], 4) if t["astar"] else "–"
            th_a, th_k = THESIS_TABLE_3_2[key]
            ours_k = " / ".join(_f(v, 4) for v in t["ksv"][key]) if t["ksv"][key] else "–"
            L.append(f"| {label} | {ours_a} | {_f(th_a, 4)} | {ours_k} | {' / '.join(_f(v, 4) for v in th_k)} |")
        L.append("")
    L.append("## Table 3.3 — raw-path search time, ellipsoidal vs KSV (one trial per entry area centre)\n")
    t3 = st["table_3_3"]
    if not t3["trials"]:
        L.append("No matched trials.\n")
    else:
        L.append(f"{t3['trials']} trials{' (quick run: fewer than the thesis’s 10)' if t3['trials'] < 10 else ''}; "
                 f"Wilcoxon p = {_p(t3['wilcoxon_p'])}.\n")
        L.append("| | 25th | median | 75th | thesis 25th / median / 75th |")
        L.append("|---|---|---|---|---|")
        for m in ("ellipsoidal", "ksv"):
            v = t3[m]
            label = t3.get("ksv_method", "ksv") if m == "ksv" else m
            L.append(f"| {label} [s] | {_f(v[0])} | {_f(v[1])} | {_f(v[2])} | "
                     f"{' / '.join(_f(x) for x in THESIS_TABLE_3_3[m])} |")
        L.append("")
        L.append(f"Raw-path time ratio ellipsoidal / KSV: median of per-trial ratios {_f(t3['median_ratio_ellipsoidal_over_ksv'])}×, "
                 f"ratio of medians {_f(t3['ratio_of_medians'])}× (thesis: 96.75 / 4.28 ≈ 22.6×).\n")
        ksv_method = t3.get("ksv_method", "ksv")
        runs = {m: table_3_3_runs(records, m) for m in ("ellipsoidal", ksv_method)}
        failed = [f"{m} {q}" for m, by_q in runs.items() for q, r in by_q.items()
                  if not r["success"] and q in runs["ellipsoidal"] and q in runs[ksv_method]]
        L.append("Times are measured by the bench around each planner call; the raw-path time is the planner's "
                 "stage time. A planner that fails reports no stage times, so a failed trial counts with the total "
                 "time of its planner call (its search and whatever followed before it gave up: an upper bound)"
                 + (f": {', '.join(failed)}.\n" if failed else "; no trial here failed.\n"))
    ff = st["first_feasible"]
    L.append("## Time to the first curvature-feasible path: OMPL vs ours (entry area centres)\n")
    L.append(f"Ours: {ff['ours_source']}, median {_f(ff['ours_median_s'])} s. OMPL ℝ³ planners: time to OMPL's first "
             "solution + our EOP on it (only when that yields a verified path); OMPL Vana: its first solution.\n")
    L.append("| method | reached / centres | median time [s] | median ratio OMPL / ours |")
    L.append("|---|---|---|---|")
    for m, v in ff["per_method"].items():
        L.append(f"| {m} | {v['reached_feasible']} / {len(queries)} | {_f(v['median_s'])} | {_f(v['median_ratio_ompl_over_ours'])} |")
    L.append("")
    by_point = {}
    for r in records:
        if r["kind"] == "grid":
            by_point.setdefault((r["query"], r["entry_index"]), {})[r["method"]] = r["success"]
    ksv_missed = {k: [m for m, ok in d.items() if ok and m not in ("ksv", "ksv-thesis", "astar")]
                  for k, d in by_point.items() if d.get("ksv") is False}
    if ksv_missed:
        found = {k: v for k, v in ksv_missed.items() if v}
        L.append("## Entry points KSV failed on\n")
        L.append(f"KSV found no verified path at {len(ksv_missed)} entry points; a curvature-bounded baseline "
                 f"found and verified one at {len(found)} of them"
                 + (": " + "; ".join(f"{q} #{e} ({', '.join(ms)})" for (q, e), ms in sorted(found.items())) if found
                    else "") + ".\n")
    L.append("## Median seconds per stage and method\n")
    for m in methods:
        secs = summary[m]["seconds"]
        L.append(f"- {m}: " + ", ".join(f"{k} {_f(v)}" for k, v in secs.items()))
    L.append("")
    fails = {}
    for r in records:
        if r["kind"] == "grid" and not r["success"]:
            first = r["reason"].split(";")[0]  # the KSV planner lists every attempt: show the first
            generic = re.sub(r"\(.*?\)", "", re.sub(r"-?\d+(\.\d+)?", "N", first)).strip()
            key = (r["method"], generic[:110])
            fails[key] = fails.get(key, 0) + 1
    if fails:
        L.append("## Failure reasons (grid jobs; numbers replaced by N, first attempt's reason)\n")
        for (m, why), n in sorted(fails.items()):
            L.append(f"- {m} × {n}: {why}")
        L.append("")
    return "\n".join(L) + "\n"

