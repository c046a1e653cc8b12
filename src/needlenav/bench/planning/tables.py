"""The tables of `needlenav bench planning`: results.csv, summary.json, stats.json, table_3_2.csv.

All are functions of the job records (:mod:`.jobs`), in the order of the job list.

- ``results.csv`` / ``summary.json`` (CONTRACTS §5): one row per ``grid`` job; per method
  the medians and quartiles of the metrics over successful entry points, the failure rate FR
  (median over entry areas of the share of entry points without a verified path, as the
  thesis) and pooled, and the median seconds per stage.
- ``stats.json``: Friedman, then post-hoc Wilcoxon KSV vs each curvature-bounded method
  (:mod:`needlenav.bench.stats`), KSV vs A* length, Table 3.2 (A* vs KSV repetitions),
  Table 3.3 (raw-path time, KSV vs ellipsoidal, one trial per entry area centre: see
  :func:`raw_path_seconds`) and the time to the first curvature-feasible path beside OMPL's.
"""

from __future__ import annotations

import csv
import io

import numpy as np

from ...planning.plan import METRIC_KEYS
from .. import stats
from .jobs import OMPL_METHODS

REFERENCES = ("ksv", "ksv-thesis")  # ours and the thesis's planner, each compared with every baseline

CSV_HEAD = ("method", "query", "entry_index", "entry_x", "entry_y", "entry_z", "success") + METRIC_KEYS


def _seconds_columns(records) -> list[str]:
    keys = set()
    for r in records:
        keys.update(r["seconds"].keys())
    ordered = ["total"] + sorted(k for k in keys if k != "total")
    return [f"seconds_{k}" for k in ordered]


def results_csv(records: list[dict]) -> str:
    grid = [r for r in records if r["kind"] == "grid"]
    sec_cols = _seconds_columns(grid)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(list(CSV_HEAD) + sec_cols)
    for r in grid:
        m = r["metrics"] or {}
        row = [r["method"], r["query"], r["entry_index"], *[f"{v:.6f}" for v in r["entry"]],
               "true" if r["success"] else "false"]
        row += [f"{m[k]:.6g}" if m.get(k) is not None else "" for k in METRIC_KEYS]
        row += [f"{r['seconds'][c[8:]]:.6g}" if c[8:] in r["seconds"] else "" for c in sec_cols]
        w.writerow(row)
    return buf.getvalue()


def summarise(records: list[dict], methods: list[str]) -> dict:
    """summary.json (CONTRACTS §5): per method medians, quartiles, FR (median over areas), pooled FR, seconds."""
    grid = [r for r in records if r["kind"] == "grid"]
    out = {}
    for m in methods:
        rows = [r for r in grid if r["method"] == m]
        ok = [r for r in rows if r["success"]]
        per_area = {}
        for r in rows:
            per_area.setdefault(r["query"], []).append(not r["success"])
        med, q25, q75 = {}, {}, {}
        for k in METRIC_KEYS:
            vals = np.array([r["metrics"][k] for r in ok if r["metrics"][k] is not None], float)
            med[k] = float(np.median(vals)) if len(vals) else None
            q25[k] = float(np.percentile(vals, 25)) if len(vals) else None
            q75[k] = float(np.percentile(vals, 75)) if len(vals) else None
        stages = sorted({s for r in rows for s in r["seconds"]})
        secs = {s: float(np.median([r["seconds"][s] for r in rows if s in r["seconds"]])) for s in stages}
        out[m] = {"median": med, "q25": q25, "q75": q75,
                  "failure_rate": float(np.median([np.mean(v) for v in per_area.values()])) if per_area else None,
                  "failure_rate_pooled": float(np.mean([not r["success"] for r in rows])) if rows else None,
                  "straight_chord_share": float(np.mean([bool(r.get("straight_chord")) for r in ok])) if ok else None,
                  "seconds": secs}
    return out


def values(records, method: str, key: str) -> dict:
    """{(query, entry_index): value} for successful grid rows of ``method`` (metrics not judged left out)."""
    return {(r["query"], r["entry_index"]): r["metrics"][key] for r in records
            if r["kind"] == "grid" and r["method"] == method and r["success"] and r["metrics"][key] is not None}


def failure_by_area(records, method: str) -> dict:
    areas = {}
    for r in records:
        if r["kind"] == "grid" and r["method"] == method:
            areas.setdefault(r["query"], []).append(0.0 if r["success"] else 1.0)
    return {q: float(np.mean(v)) for q, v in areas.items()}


def compute_stats(records: list[dict], methods: list[str]) -> dict:
    """Friedman + post-hoc Wilcoxon (KSV vs each) per metric and for FR; A*, Table 3.2/3.3, time ratios."""
    bounded = [m for m in methods if m != "astar"]
    thesis_ksv = "ksv-thesis" if "ksv-thesis" in methods else "ksv"
    thesis_trio = [m for m in (thesis_ksv, "ellipsoidal", "rg-rrt") if m in methods]
    res = {"metrics": {}}
    for key in METRIC_KEYS + ("failure_rate",):
        if key == "failure_rate":
            vals = {m: failure_by_area(records, m) for m in bounded}
        else:
            vals = {m: values(records, m, key) for m in bounded}
        entry = {}
        if len(thesis_trio) >= 3:
            entry["friedman_thesis_methods"] = stats.friedman(vals, thesis_trio).__dict__
        if len(bounded) >= 3:
            entry["friedman_all_curvature_bounded"] = stats.friedman(vals, bounded).__dict__
        for ref in REFERENCES:
            if ref in bounded:
                entry[f"wilcoxon_{ref}_vs"] = [p.__dict__ for p in stats.posthoc_wilcoxon(
                    vals, ref, [m for m in bounded if m not in REFERENCES])]
        res["metrics"][key] = entry
    res["paired_cost"] = {ref: _paired_differences(records, ref, [m for m in bounded if m not in REFERENCES])
                          for ref in REFERENCES if ref in bounded}
    res["ksv_attempts"] = attempt_table(records, "ksv")
    res["astar_vs_ksv"] = _astar_vs_ksv(records)
    res["table_3_2"] = _table_3_2(records)
    res["table_3_3"] = _table_3_3(records)
    res["first_feasible"] = _first_feasible(records, methods)
    return res


def _paired_differences(records, reference: str, others: list[str]) -> dict:
    """F_cost of ``reference`` minus each other method's, on the entry points both solved:
    {other: {"n", "median_difference", "share_reference_lower"}} (negative: the reference is cheaper)."""
    ref = values(records, reference, "cost")
    out = {}
    for o in others:
        other = values(records, o, "cost")
        common = sorted(set(ref) & set(other))
        d = np.array([ref[c] - other[c] for c in common])
        out[o] = {"n": len(common), "median_difference": float(np.median(d)) if len(d) else None,
                  "share_reference_lower": float(np.mean(d < 0)) if len(d) else None}
    return out


# the attempt of the KSV planner (planners/ksv.py) that solved an entry point, by the start of its label
ATTEMPT_GROUPS = (("straight chord", "straight chord"), ("ksv, no margin", "KSV no margin"), ("ksv", "KSV"),
                  ("free-heading arcs", "arcs"), ("cubic", "cubics"), ("ellipsoid", "ellipsoid"),
                  ("pose fallback", "pose fallback"))


def attempt_group(label: str) -> str:
    return next((name for prefix, name in ATTEMPT_GROUPS if label.startswith(prefix)), label)


def attempt_table(records, method: str) -> dict:
    """{query: {attempt group: count}} of ``method``'s grid rows ("none": no verified path)."""
    out: dict = {}
    for r in records:
        if r["kind"] == "grid" and r["method"] == method:
            group = attempt_group(r.get("info", {}).get("attempt", "?")) if r["success"] else "none"
            counts = out.setdefault(r["query"], {})
            counts[group] = counts.get(group, 0) + 1
    return out


def _astar_vs_ksv(records) -> dict:
    ks, st = values(records, "ksv", "length_mm"), values(records, "astar", "length_mm")
    common = sorted(set(ks) & set(st))
    ratio = np.array([ks[c] / st[c] for c in common])
    return {"n": len(common),
            "median_length_ratio_ksv_over_astar": float(np.median(ratio)) if len(ratio) else None,
            "q25": float(np.percentile(ratio, 25)) if len(ratio) else None,
            "q75": float(np.percentile(ratio, 75)) if len(ratio) else None,
            "share_within_1pct": float(np.mean(ratio <= 1.01)) if len(ratio) else None}


def _l_ratio(r) -> float:
    return 1.0 + r["metrics"]["normalized_length_pct"] / 100.0


def _table_3_2(records) -> dict | None:
    reps = [r for r in records if r["kind"] == "t32"]
    astar = [r for r in records if r["kind"] == "grid" and r["method"] == "astar" and r["entry_index"] == 0]
    if not reps:
        return None
    first_query = reps[0]["query"]
    astar = [r for r in astar if r["query"] == first_query]
    ok = [r for r in reps if r["success"]]

    def pct(vals):
        return [float(np.percentile(vals, q)) for q in (25, 50, 75)] if len(vals) else None

    out = {"query": first_query, "repetitions": len(reps), "succeeded": len(ok),
           "ksv": {"l_ratio": pct([_l_ratio(r) for r in ok]),
                   "d_min_mm": pct([r["metrics"]["d_min_mm"] for r in ok]),
                   "d_mean_mm": pct([r["metrics"]["d_mean_mm"] for r in ok]),
                   "seconds": pct([r["seconds"]["total"] for r in reps])},
           "astar": None}
    if astar and astar[0]["success"]:
        a = astar[0]
        out["astar"] = {"l_ratio": _l_ratio(a), "d_min_mm": a["metrics"]["d_min_mm"],
                        "d_mean_mm": a["metrics"]["d_mean_mm"], "seconds": a["seconds"]["total"]}
    return out


def raw_path_seconds(record) -> float | None:
    """A run's raw-path search time for Table 3.3: the first attempt's raw-path search
    (``raw_paths_first_attempt``, the KSV planner) or the planner's ``raw_paths`` stage time when it
    reports one; a planner that fails reports no stage times, so a failed run counts with the
    total time of its planner call as the bench measured it (the search and whatever followed
    it before the planner gave up: an upper bound)."""
    seconds = record["seconds"]
    for stage in ("raw_paths_first_attempt", "raw_paths"):  # the KSV's retries are not Table 3.3's search
        if stage in seconds:
            return seconds[stage]
    return None if record["success"] else seconds["total"]


def table_3_3_runs(records, method: str) -> dict:
    """{query: record} of ``method``'s runs on the entry area centres that have a raw-path time."""
    return {r["query"]: r for r in records if r["kind"] == "grid" and r["method"] == method
            and r["entry_index"] == 0 and raw_path_seconds(r) is not None}


def _table_3_3(records) -> dict:
    def raw_times(method):
        return {q: raw_path_seconds(r) for q, r in table_3_3_runs(records, method).items()}

    # the thesis's KSV (``ksv-thesis``) when it ran: ours returns a chord that keeps the margin
    # without any search, which is not the search Table 3.3 times
    ksv_method = "ksv-thesis" if table_3_3_runs(records, "ksv-thesis") else "ksv"
    ks, el = raw_times(ksv_method), raw_times("ellipsoidal")
    common = sorted(set(ks) & set(el))
    a, b = np.array([el[q] for q in common]), np.array([ks[q] for q in common])
    stat, p = stats.wilcoxon_pair(a, b) if len(common) >= 2 else (float("nan"), float("nan"))

    def pct(v):
        return [float(np.percentile(v, q)) for q in (25, 50, 75)] if len(v) else None

    return {"trials": len(common), "ksv_method": ksv_method, "ellipsoidal": pct(a), "ksv": pct(b), "wilcoxon_p": p,
            "median_ratio_ellipsoidal_over_ksv": float(np.median(a / b)) if len(common) else None,
            "ratio_of_medians": float(np.median(a) / np.median(b)) if len(common) else None}


def _first_feasible(records, methods) -> dict:
    """Time to the first curvature-feasible path: ours (``first`` jobs, else KSV total) vs OMPL."""
    ours_first = {r["query"]: r["seconds"]["total"] for r in records if r["kind"] == "first" and r["success"]}
    source = "ksv stopped at its first verified path (first_path = True)"
    if not ours_first:
        ours_first = {r["query"]: r["seconds"]["total"] for r in records
                      if r["kind"] == "grid" and r["method"] == "ksv" and r["entry_index"] == 0 and r["success"]}
        source = "ksv full planning time (upper bound: all raw paths optimised)"
    out = {"ours_source": source, "ours_median_s": float(np.median(list(ours_first.values()))) if ours_first else None,
           "per_method": {}}
    for m in methods:
        if m not in OMPL_METHODS:
            continue
        t = {r["query"]: r["seconds"].get("to_first_feasible") for r in records
             if r["kind"] == "grid" and r["method"] == m and r["entry_index"] == 0
             and r["seconds"].get("to_first_feasible") is not None}
        common = sorted(set(t) & set(ours_first))
        ratio = [t[q] / ours_first[q] for q in common]
        out["per_method"][m] = {"n": len(common), "median_s": float(np.median([t[q] for q in common])) if common else None,
                                "median_ratio_ompl_over_ours": float(np.median(ratio)) if ratio else None,
                                "reached_feasible": len(t)}
    return out


def table_3_2_csv(records) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["method", "repetition", "success"] + list(METRIC_KEYS) + ["seconds_total"])
    for r in records:
        is_astar_ref = r["kind"] == "grid" and r["method"] == "astar" and r["entry_index"] == 0
        if r["kind"] == "t32" or (is_astar_ref and any(x["kind"] == "t32" and x["query"] == r["query"] for x in records)):
            m = r["metrics"] or {}
            w.writerow([r["method"], r["rep"], "true" if r["success"] else "false"]
                       + [f"{m[k]:.6g}" if m.get(k) is not None else "" for k in METRIC_KEYS] + [f"{r['seconds']['total']:.6g}"])
    return buf.getvalue()

