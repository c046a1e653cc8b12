"""Planning speed before/after a change, side by side in one run (issue 17), with the quality check.

    python benchmarks/bench_planning_speed.py --before /tmp/before/src --out docs/bench/speed

``--before`` is the ``src`` folder of another checkout (e.g. ``git clone . /tmp/before &&
git -C /tmp/before checkout <commit>``); "after" is this checkout's ``src``. Every
measurement runs both in fresh processes, alternating which goes first, on the same
machine in the same run, so the load of a shared machine falls on both alike.

1. **Entry areas**: ``needlenav plan --scene mni --workers 2`` on each demo query (20 entry
   points, scene cached): wall seconds of the command; the memory of the main process and
   of each worker sampled every 0.25 s (USS, PSS — shared pages counted once, split between
   the processes that share them — and RSS, MB; the peak of each); per entry point its
   planning seconds in the worker (``timing_s.total``) and CPU seconds where the variant
   records them (``cpu_total``).
2. **Quality** on the same entry points (same seed, so the same pool): failure rate per
   area, and paired per entry point F_cost, d_min and l_hat (after - before: median,
   share where after is better, Wilcoxon matched pairs, ``needlenav.bench.stats``).
3. **First path** on single entry points (the demo areas' EP0 and ``--own`` queries of our
   own, drawn with ``--seed``: a target inside the brain with >= 2 mm clearance, an entry
   point on the surface 45-85 mm away): the RRT* stopped at its first raw path (what the
   issue measured, both variants), and after: ``KSVPlanner(KSVParams(first_path=True))`` to
   the first *verified* path, reported apart for the entry points whose straight chord is
   blocked (the hard ones). Median of ``--repeats`` runs per point, kernels warmed first.
4. **Cold scene build**: ``load_mni_scene`` into an empty cache folder, twice per variant.

Writes ``OUT/speed.json`` and ``OUT/report.md``. Times depend on the machine's load; the
report prints the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

AFTER_SRC = str(Path(__file__).resolve().parents[1] / "src")
# ``needlenav plan`` itself, with its Plan's per-entry-point timings (failures included, which
# plan.json does not keep) written to the file named by $SPEED_POINTS when it returns
CLI = textwrap.dedent('''
    import json, os, sys
    import needlenav.planning.pipeline as pipeline
    from needlenav.cli import main
    plan_entry_area = pipeline.plan_entry_area
    def recorded(*args, **kwargs):
        plan = plan_entry_area(*args, **kwargs)
        rows = [{"entry_index": c.entry_index, "ok": True, "timing_s": c.timing_s, "metrics": c.metrics,
                 "attempt": c.info.get("attempt")} for c in plan.candidates]
        rows += [{"entry_index": f.entry_index, "ok": False, "timing_s": f.timing_s} for f in plan.failures]
        with open(os.environ["SPEED_POINTS"], "w") as fh:
            json.dump(rows, fh)
        return plan
    pipeline.plan_entry_area = recorded
    sys.exit(main(sys.argv[1:]))
''')


def _env(src: str) -> dict:
    return dict(os.environ, PYTHONPATH=src, PYTHONHASHSEED="0")


def _memory(proc) -> dict:
    """{pid: (uss, pss, rss) MB} of a psutil process and its children (absent ones skipped)."""
    import psutil

    out = {}
    for p in [proc] + proc.children(recursive=True):
        try:
            m = p.memory_full_info()
            out[p.pid] = (m.uss / 2**20, m.pss / 2**20, m.rss / 2**20)
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            pass
    return out


def run_area(src: str, query: dict, out_dir: Path) -> dict:
    """One ``needlenav plan`` of a demo query: wall, peak memory per process, plan.json."""
    import psutil

    e = ",".join(f"{v:g}" for v in query["entry"])
    t = ",".join(f"{v:g}" for v in query["target"])
    cmd = [sys.executable, "-c", CLI, "plan", "--scene", "mni", f"--entry={e}", f"--target={t}",
           "--entry-radius", f"{query['entry_radius_mm']:g}", "--workers", "2", "--out", str(out_dir)]
    side = out_dir.with_suffix(".points.json")
    t0 = time.perf_counter()
    proc = psutil.Popen(cmd, env=dict(_env(src), SPEED_POINTS=str(side)), stdout=subprocess.DEVNULL,
                        stderr=subprocess.PIPE)
    peak: dict[int, list] = {}
    while proc.poll() is None:  # reading smaps costs CPU: a sample every 0.25 s, not more
        for pid, m in _memory(proc).items():
            peak[pid] = [max(a, b) for a, b in zip(peak.get(pid, (0, 0, 0)), m)]
        try:
            proc.wait(timeout=0.25)  # returns at the exit, so the wall time is not rounded up
        except psutil.TimeoutExpired:
            pass
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 3):
        raise RuntimeError(f"plan failed ({proc.returncode}): {proc.stderr.read().decode()[-2000:]}")
    plan = json.loads((out_dir / "plan.json").read_text())
    main = peak.pop(proc.pid, [np.nan] * 3)
    workers = [v for v in peak.values()]
    points = []
    for row in json.loads(side.read_text()):
        metrics = {k: row["metrics"][k] for k in ("cost", "d_min_mm", "normalized_length_pct")} if row["ok"] else {}
        points.append({"entry_index": row["entry_index"], "ok": row["ok"], **metrics,
                       "seconds": row["timing_s"].get("total"), "cpu": row["timing_s"].get("cpu_total"),
                       "first_verified": row["timing_s"].get("first_verified"), "attempt": row.get("attempt")})
    return {"wall_s": wall, "main_mb": main, "workers_mb": workers, "points": points,
            "plan_seconds": plan["timing_s"]["total"]}


FIRST_PATH_SCRIPT = textwrap.dedent('''
    import json, sys, time
    import numpy as np
    from needlenav.planning.planners.ksv import KSVPlanner, KSVParams
    from needlenav.planning.problem import NeedleSpec, PlanningProblem
    from needlenav.planning.rrt_star import GridSampler, RRTStarParams, grow_raw_paths
    from needlenav.planning.search_volume import KinematicSearchVolume
    from needlenav.planning.validity import FreeSpace
    from needlenav.scene.mni import load_mni_scene
    points, repeats = json.loads(sys.argv[1]), int(sys.argv[2])
    scene = load_mni_scene()
    needle = NeedleSpec()
    first = None
    try:
        first = KSVPlanner(KSVParams(first_path=True))
    except TypeError:
        pass  # a variant without the first-path mode
    def first_raw(pb):  # the KSV, its free grid samples and the RRT* to sol_1
        t = time.perf_counter()
        ksv = KinematicSearchVolume.build(pb.entry, pb.target, needle.kmax_per_mm)
        if ksv is None:
            return None
        free = FreeSpace(pb, 1.0, 0.2)
        raws = grow_raw_paths(pb, GridSampler(pb, ksv, free, 1.3), 0, RRTStarParams(max_solutions=1), free)
        return time.perf_counter() - t if raws else None
    def first_verified(pb, seed):
        if first is None:
            return None, None
        try:
            r = first.plan(pb, seed)
        except Exception as exc:  # no path (NoFeasiblePathError): recorded as none
            print(f"no first path: {str(exc)[:200]}", file=sys.stderr)
            return None, None
        return r.timing_s.get("first_verified"), r.info.get("attempt")
    rows = []
    for i, (e, t) in enumerate(points):
        pb = PlanningProblem(scene, np.asarray(e, float), np.asarray(t, float), needle)
        if i == 0:
            first_raw(pb); first_verified(pb, 0)  # kernels loaded outside the clock
        raw = [first_raw(pb) for _ in range(repeats)]
        fv = [first_verified(pb, r) for r in range(repeats)]
        chord = KSVPlanner().straight_chord(pb) is not None
        ok_raw = [v for v in raw if v is not None]
        ok_fv = [v for v, _ in fv if v is not None]
        rows.append({"raw_s": float(np.median(ok_raw)) if ok_raw else None,
                     "first_verified_s": float(np.median(ok_fv)) if ok_fv else None,
                     "attempt": fv[0][1], "chord_free": bool(chord)})
    print(json.dumps(rows))
''')


def run_first_paths(src: str, points: list, repeats: int) -> list[dict]:
    out = subprocess.run([sys.executable, "-c", FIRST_PATH_SCRIPT, json.dumps(points), str(repeats)],
                         env=_env(src), capture_output=True, text=True)
    if out.returncode:
        raise RuntimeError(out.stderr[-3000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def cold_scene_seconds(src: str) -> float:
    with tempfile.TemporaryDirectory() as cache:
        code = ("import time; t = time.perf_counter(); from needlenav.scene.mni import load_mni_scene; "
                "load_mni_scene(cache_dir=%r); print(time.perf_counter() - t)" % cache)
        out = subprocess.run([sys.executable, "-c", code], env=_env(src), capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def own_queries(scene, count: int, seed: int) -> list[tuple[list, list]]:
    """``count`` (entry, target) pairs of our own: a free target >= 2 mm from every obstacle,
    >= 25 mm deep and >= 5 mm off the midline, an entry point on the free brain surface of the
    same hemisphere 45-85 mm away and >= 20 mm above it (some have no path at all)."""
    from needlenav.scene.entry import brain_surface_points

    rng = np.random.default_rng(seed)
    surface = brain_surface_points(scene)
    free_surface = surface[scene.surface_clearance(surface, 1.25) >= 0]
    lo, hi = scene.workspace_box
    out = []
    while len(out) < count:
        t = rng.uniform(lo, hi)
        if not scene.inside_workspace(t[None])[0] or scene.surface_clearance(t[None], 1.25)[0] < 2.0:
            continue
        if np.min(np.linalg.norm(surface - t, axis=1)) < 25.0:
            continue
        if abs(t[0]) < 5.0:  # not on the midline: a trajectory stays in the target's hemisphere
            continue
        d = np.linalg.norm(free_surface - t, axis=1)
        ok = np.flatnonzero((d >= 45) & (d <= 85) & (free_surface[:, 2] > t[2] + 20)
                            & (np.sign(free_surface[:, 0]) == np.sign(t[0])))
        if len(ok):
            e = free_surface[rng.choice(ok)]
            out.append((e.tolist(), t.tolist()))
    return out


def quality(before: dict, after: dict) -> dict:
    """Paired per entry point (query, index): after - before, for the metrics and the failures."""
    from needlenav.bench.stats import wilcoxon_pair

    pairs = {"cost": [], "d_min_mm": [], "normalized_length_pct": []}
    fails = {"before": 0, "after": 0, "points": 0}
    fr = {"before": [], "after": []}
    for name in after:
        b = {p["entry_index"]: p for p in before[name]["points"]}
        a = {p["entry_index"]: p for p in after[name]["points"]}
        for v, d in (("before", b), ("after", a)):
            fr[v].append(sum(not p["ok"] for p in d.values()) / max(len(d), 1))
        for i in a:
            fails["points"] += 1
            fails["before"] += not b[i]["ok"]
            fails["after"] += not a[i]["ok"]
            if a[i]["ok"] and b[i]["ok"]:
                for k in pairs:
                    pairs[k].append((b[i][k], a[i][k]))
    out = {"failures": fails, "fr_median": {k: float(np.median(v)) for k, v in fr.items()}}
    # better by more than rounding (1e-9): a path found again differs from itself in the last bits
    better = {"cost": lambda a, b: a < b - 1e-9, "d_min_mm": lambda a, b: a > b + 1e-9,
              "normalized_length_pct": lambda a, b: a < b - 1e-9}
    for k, v in pairs.items():
        b, a = np.array(v).T
        stat, p = wilcoxon_pair(a, b)
        out[k] = {"n": len(a), "median_before": float(np.median(b)), "median_after": float(np.median(a)),
                  "median_difference": float(np.median(a - b)), "share_better": float(np.mean(better[k](a, b))),
                  "share_equal": float(np.mean(np.isclose(a, b, rtol=0, atol=1e-9))), "wilcoxon_p": float(p)}
    return out


def _med(values) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.median(v)) if v else None


def summarise(res: dict) -> dict:
    s = {}
    for v in ("before", "after"):
        areas = res["areas"][v]
        pts = [p for a in areas.values() for p in a["points"]]
        workers = [w for a in areas.values() for w in a["workers_mb"]]
        s[v] = {"area_wall_median_s": _med(a["wall_s"] for a in areas.values()),
                "area_wall_max_s": max(a["wall_s"] for a in areas.values()),
                "area_wall_L1_s": areas.get("L1-caudate-head", {}).get("wall_s"),
                "entry_point_seconds_median": _med(p["seconds"] for p in pts),
                "entry_point_cpu_median": _med(p["cpu"] for p in pts),
                "full_first_verified_median_s": _med(p.get("first_verified") for p in pts),
                "full_first_verified_curved_median_s": _med(p.get("first_verified") for p in pts
                                                            if p.get("attempt") not in (None, "straight chord")),
                "worker_uss_mb_max": max(w[0] for w in workers) if workers else None,
                "worker_pss_mb_max": max(w[1] for w in workers) if workers else None,
                "worker_pss_mb_median": _med(w[1] for w in workers),
                "worker_rss_mb_max": max(w[2] for w in workers) if workers else None,
                "main_pss_mb_max": max(a["main_mb"][1] for a in areas.values()),
                "main_rss_mb_max": max(a["main_mb"][2] for a in areas.values()),
                "cold_scene_s": res["cold_scene"][v]}
        fp = res["first_paths"][v]
        s[v]["first_raw_path_median_s"] = _med(r["raw_s"] for r in fp)
        s[v]["first_verified_median_s"] = _med(r["first_verified_s"] for r in fp)
        s[v]["first_verified_hard_median_s"] = _med(r["first_verified_s"] for r in fp if not r["chord_free"])
        s[v]["first_verified_hard_p95_s"] = (float(np.percentile([r["first_verified_s"] for r in fp
                                                                  if not r["chord_free"] and r["first_verified_s"]],
                                                                 95))
                                             if any(not r["chord_free"] and r["first_verified_s"] for r in fp)
                                             else None)
        s[v]["first_path_points"] = len(fp)
        s[v]["first_path_hard_points"] = sum(not r["chord_free"] for r in fp)
        s[v]["first_verified_found"] = sum(r["first_verified_s"] is not None for r in fp)
    s["quality"] = quality(res["areas"]["before"], res["areas"]["after"])
    s["load_average"] = os.getloadavg()
    return s


def markdown(s: dict) -> str:
    b, a = s["before"], s["after"]

    def f(x, fmt="{:.3g}"):
        return "–" if x is None else fmt.format(x)

    def ratio(x, y):
        return "–" if not x or not y else f"{x / y:.1f}×"

    rows = [("20-point area, 2 workers, wall s (median of the demo queries)", "area_wall_median_s"),
            ("… slowest area, wall s", "area_wall_max_s"),
            ("… query L1 (the README's demo), wall s", "area_wall_L1_s"),
            ("per entry point, seconds in the worker (median)", "entry_point_seconds_median"),
            ("per entry point, CPU s (median; where recorded)", "entry_point_cpu_median"),
            ("full planning: first verified path in hand, s (median per entry point)",
             "full_first_verified_median_s"),
            ("… entry points whose path is not the chord", "full_first_verified_curved_median_s"),
            ("first raw path, single entry points, s (median)", "first_raw_path_median_s"),
            ("first verified path, `first_path=True`, single entry points, s (median)", "first_verified_median_s"),
            ("… those whose chord is blocked, s (median)", "first_verified_hard_median_s"),
            ("… those whose chord is blocked, s (p95)", "first_verified_hard_p95_s"),
            ("worker PSS, MB (max)", "worker_pss_mb_max"), ("worker PSS, MB (median)", "worker_pss_mb_median"),
            ("worker USS, MB (max)", "worker_uss_mb_max"), ("worker RSS, MB (max)", "worker_rss_mb_max"),
            ("main process PSS, MB (max)", "main_pss_mb_max"), ("main process RSS, MB (max)", "main_rss_mb_max"),
            ("cold scene build, s (median of 2)", "cold_scene_s")]
    lines = ["| measure | before | after | before / after |", "|---|---|---|---|"]
    for label, key in rows:
        lines.append(f"| {label} | {f(b.get(key))} | {f(a.get(key))} | {ratio(b.get(key), a.get(key))} |")
    q = s["quality"]
    lines += ["", f"First-path points: {a['first_path_points']} ({a['first_path_hard_points']} with the chord "
              f"blocked); a first verified path at {a['first_verified_found']}.", "",
              "Quality on the same entry points (after − before; better = lower F_cost and l̂, higher d_min):", "",
              "| metric | n | median before | median after | median difference | after better | equal | "
              "Wilcoxon p |", "|---|---|---|---|---|---|---|---|"]
    for k, label in (("cost", "F_cost"), ("d_min_mm", "d_min (mm)"), ("normalized_length_pct", "l̂ (%)")):
        m = q[k]
        lines.append(f"| {label} | {m['n']} | {m['median_before']:.4g} | {m['median_after']:.4g} | "
                     f"{m['median_difference']:.3g} | {100 * m['share_better']:.0f} % | {100 * m['share_equal']:.0f} % | "
                     f"{m['wilcoxon_p']:.3g} |")
    fl = q["failures"]
    lines += ["", f"Failures: before {fl['before']}/{fl['points']}, after {fl['after']}/{fl['points']}; FR (median "
              f"over areas) before {100 * q['fr_median']['before']:.1f} %, after {100 * q['fr_median']['after']:.1f} %.",
              "", f"Load average at the end: {', '.join(f'{v:.2f}' for v in s['load_average'])} (2 cores)."]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", required=True, help="the src folder of the 'before' checkout")
    ap.add_argument("--out", required=True)
    ap.add_argument("--queries", type=int, default=10)
    ap.add_argument("--own", type=int, default=30, help="single-entry queries of our own for the first path")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=17)
    args = ap.parse_args(argv)
    from needlenav.scene.mni import load_mni_scene, mni_queries

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    variants = {"before": str(Path(args.before).resolve()), "after": AFTER_SRC}
    res = {"areas": {"before": {}, "after": {}}, "first_paths": {}, "cold_scene": {}}
    cold = {"before": [], "after": []}
    for k in range(2):
        for v in (("before", "after") if k == 0 else ("after", "before")):
            cold[v].append(cold_scene_seconds(variants[v]))
            print(f"cold scene {v}: {cold[v][-1]:.1f} s", file=sys.stderr, flush=True)
    res["cold_scene"] = {v: float(np.median(c)) for v, c in cold.items()}
    queries = mni_queries()[: args.queries]
    with tempfile.TemporaryDirectory() as tmp:
        for i, q in enumerate(queries):
            for v in (("before", "after") if i % 2 == 0 else ("after", "before")):
                r = run_area(variants[v], q, Path(tmp) / f"{v}_{q['name']}")
                res["areas"][v][q["name"]] = r
                print(f"{q['name']} {v}: {r['wall_s']:.1f} s", file=sys.stderr, flush=True)
    scene = load_mni_scene()
    from needlenav.scene.entry import entry_points

    points = [(entry_points(scene, np.asarray(q["entry"], float), 0.0, 1, 1.25, rng=0)[0].tolist(), q["target"])
              for q in queries] + own_queries(scene, args.own, args.seed)
    res["first_points"] = points
    for v in ("after", "before"):
        res["first_paths"][v] = run_first_paths(variants[v], points, args.repeats)
        print(f"first paths {v} done", file=sys.stderr, flush=True)
    summary = summarise(res)
    (out / "speed.json").write_text(json.dumps({"summary": summary, "raw": res}, indent=1, default=float))
    text = markdown(summary)
    (out / "report.md").write_text("# Planning speed, before and after (one run)\n\n" + text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
