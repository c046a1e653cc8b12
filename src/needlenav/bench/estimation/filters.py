"""EKF vs UKF vs PF vs geometric: the comparison section of ``needlenav bench estimation``.

For every simulated insertion (two-segment protocol p1..p4 × sigma × repetition, the same
seeds as the Fig. 4.5 table; and a small four-segment set) each method runs under these
conditions:

* ``clean`` — the simulator's log and parameters;
* ``wrong_roll`` — the filter started at a wrong initial roll of 30 deg (convergence);
* ``outliers`` — 2 % of the sensor samples displaced by 5 mm in a random direction;
* ``dropouts`` — 5 % of the samples missing in stretches of 10 (1 mm), one sensor at a time;
* ``5dof`` / ``5dof_wrong_roll`` — the log with 5-DoF sensor axes (0.5 deg noise,
  :func:`five_dof.add_directions`), clean and from the wrong roll (Kalman and particle
  filters only; the geometric method does not use directions). The ``ekf`` rows of these
  conditions are the filter ``ekf-gated``, the EKF that uses the sensor axes.

The Kalman filters are gated in every condition, clean included, so that "clean" and
"outliers" compare the same filter: the model's EKF with ``[filter] gate`` =
chi2.ppf(0.999, 6) = 22.46 on the whole row (its own loop); UKF and PF per sensor at
chi2.ppf(0.999, dof) (:mod:`needlenav.estimation.filters.sequential`). Metrics per run as in
the Fig. 4.5 bench: E_t and |roll error| over both segments after the first 10 mm,
convergence length (depth after which the roll error stays within 5 deg), steps per second
on one core (log rows over the filter's run, timed by the bench; the EKF after a warm-up
run), and the share of rows flagged low-confidence and of samples rejected.

Everything is seeded from the insertion's identity: same numbers on any backend. Resumable
(:mod:`needlenav.bench.runlog`): ``DIR/comparison_jobs.jsonl``; the folder's settings are
the estimation bench's (:mod:`.experiment`).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from ...estimation import metrics
from ...estimation.faults import inject_dropouts, inject_outliers
from ...estimation.needles import five_dof
from ...estimation.registry import get_model, make_filter
from ...io.atomic import json_safe, write_csv, write_json
from ...jobs.runner import run_jobs
from ..runlog import RunLog
from . import fig45
from .timing import timed

METHODS = ("ekf", "ukf", "pf", "geometric")
CONDITIONS = ("clean", "wrong_roll", "outliers", "dropouts", "5dof", "5dof_wrong_roll")
SKIP_MM = 10.0
EKF_ROW_GATE = 22.4577  # chi2.ppf(0.999, 6): both sensors' positions in one row
OUTLIER_FRACTION, OUTLIER_MM = 0.02, 5.0
DROPOUT_FRACTION, DROPOUT_SPAN = 0.05, 10
WRONG_ROLL_DEG = 30.0
PBN4_PROFILES = ("planar-c", "helix")
COLUMNS = ["model", "method", "condition", "case", "sigma_mm", "repetition", "e_t_median_mm", "e_t_p95_mm",
           "roll_median_deg", "roll_p95_deg", "orientation_median_deg", "convergence_mm", "steps_per_s",
           "rejected_fraction", "low_confidence_fraction", "defined_fraction", "seconds_run"]


#: the particle filter is ~100x slower than the EKF: it runs the conditions that rank the
#: filters (accuracy, convergence, robustness) and, on the four-segment needle (whose model
#: kernels cost ~20 us per particle), only clean and outliers
PF_CONDITIONS = {"spbn": ("clean", "wrong_roll", "outliers", "dropouts"), "pbn4": ("clean", "outliers")}
PF_CONDITIONS_QUICK = ("clean", "outliers")


def comparison_config(quick: bool) -> dict:
    if quick:  # a smoke run: one insertion
        return {"spbn": {"cases": ["p1"], "sigmas": [0.28], "repetitions": 1}}
    return {"spbn": {"cases": ["p1", "p2", "p3", "p4"], "sigmas": [0.07, 0.14, 0.21, 0.28], "repetitions": 3},
            "pbn4": {"cases": list(PBN4_PROFILES), "sigmas": [0.07, 0.28], "repetitions": 1}}


def insertion_seed(model: str, case: str, sigma: float, rep: int) -> int:
    """The seed of one insertion; for the two-segment needle the Fig. 4.5 bench's own."""
    if model == "spbn" and case in fig45.CASES:
        return int(fig45.insertion_seed(case, sigma, rep))
    ss = np.random.SeedSequence([sum(map(ord, model)), sum(map(ord, case)), int(round(sigma * 1000)), rep])
    return int(ss.generate_state(1)[0])


def jobs(quick: bool) -> list[tuple]:
    cfg = comparison_config(quick)
    out = []
    for model, c in cfg.items():
        for case in c["cases"]:
            for s in c["sigmas"]:
                for r in range(c["repetitions"]):
                    out.append((model, case, float(s), r))
    return out


def _metrics(track, truth, depth, defined=None):
    late = depth - depth[0] >= SKIP_MM
    N = truth.position.shape[1]
    mask = np.repeat(late[:, None], N, axis=1)
    if defined is not None:
        mask &= defined
    et = metrics.position_error(track.position, truth.position)
    roll = np.abs(metrics.roll_error_deg(track.roll_deg, truth.roll_deg))
    geo = metrics.orientation_error_deg(track.quaternion, truth.quaternion)
    if defined is not None:
        roll_c = np.where(defined, roll, np.nan)
        conv = max(metrics.convergence_length(depth[late], roll_c[late, i]) for i in range(N))
    else:
        conv = max(metrics.convergence_length(depth, roll[:, i]) for i in range(N))

    def q(a, p):
        v = a[mask]
        v = v[np.isfinite(v)]
        return float(np.percentile(v, p)) if v.size else float("nan")

    return {"e_t_median_mm": q(et, 50), "e_t_p95_mm": q(et, 95), "roll_median_deg": q(roll, 50),
            "roll_p95_deg": q(roll, 95), "orientation_median_deg": q(geo, 50), "convergence_mm": float(conv)}


def run_job(job: tuple) -> list[dict]:
    """All methods × conditions on one insertion ``(model, case, sigma, rep[, quick])``;
    result rows. Top level and picklable, for :func:`needlenav.jobs.runner.run_jobs`."""
    model_name, case, sigma, rep = job[:4]
    quick = bool(job[4]) if len(job) > 4 else False
    pf_conds = PF_CONDITIONS_QUICK if quick else PF_CONDITIONS.get(model_name, ())
    seed = insertion_seed(model_name, case, sigma, rep)
    model = get_model(model_name)
    sim = model.simulate(case, sigma, seed)
    depth = sim.log.lengths.min(axis=1)
    ss = np.random.SeedSequence([seed, 77])
    s_out, s_drop, s_dir, s_pf = ss.spawn(4)
    logs = {"clean": sim.log}
    logs["outliers"], _ = inject_outliers(sim.log, OUTLIER_FRACTION, OUTLIER_MM, s_out)
    logs["dropouts"], _ = inject_dropouts(sim.log, DROPOUT_FRACTION, DROPOUT_SPAN, "one", s_drop)
    logs["5dof"] = five_dof.add_directions(sim.log, sim.truth, five_dof.DEFAULT_DIRECTION_STD_DEG, s_dir)
    logs["wrong_roll"], logs["5dof_wrong_roll"] = logs["clean"], logs["5dof"]
    pf_seed = int(s_pf.generate_state(1)[0])
    rows = []
    for method in METHODS:
        for cond in CONDITIONS:
            if method == "geometric" and cond not in ("clean", "outliers", "dropouts"):
                continue
            if method == "pf" and cond not in pf_conds:
                continue
            log = logs[cond]
            params = sim.params
            if method == "ekf":
                params = dataclasses.replace(params, gate=EKF_ROW_GATE)
            if cond.endswith("wrong_roll"):
                params = dataclasses.replace(params, initial_roll_deg=WRONG_ROLL_DEG)
            defined = None
            if method == "geometric":
                g, sec, sps = timed(model.run_geometric, log, params)
                track, defined = g.track, g.defined
            else:
                # the 5-DoF conditions' EKF is the gated one, which uses the axes
                five = method == "ekf" and cond.startswith("5dof")
                filt = make_filter(params, "ekf-gated" if five else method, pf_seed)
                if method == "ekf":
                    filt.run(log)  # numba warm-up (cache load) is not the filter's speed
                track, sec, sps = timed(filt.run, log)
            row = {"model": model_name, "method": method, "condition": cond, "case": case, "sigma_mm": sigma,
                   "repetition": rep}
            row.update(_metrics(track, sim.truth, depth, defined))
            ex = track.extras
            nsamp = max(int(log.valid.sum()), 1)
            row["steps_per_s"] = sps
            row["rejected_fraction"] = float(np.sum(ex["rejected"]) / nsamp) if "rejected" in ex else float("nan")
            row["low_confidence_fraction"] = (float(np.mean(ex["low_confidence"])) if "low_confidence" in ex
                                              else float("nan"))
            row["defined_fraction"] = float(np.mean(defined)) if defined is not None else 1.0
            row["seconds_run"] = sec
            rows.append(row)
    return rows


def run_comparison(quick: bool = False, backend: str = "serial", workers: int | None = None,
                   progress=None, done: list[dict] | None = None, on_rows=None) -> list[dict]:
    """Rows of every job (skipping those already in ``done``); ``on_rows(rows)`` after each job
    (for resumable logs)."""
    have = {(r["model"], r["case"], float(r["sigma_mm"]), int(r["repetition"])) for r in (done or [])}
    todo = [j + (quick,) for j in jobs(quick) if j not in have]
    rows = list(done or [])
    it = run_jobs(run_job, todo, backend=backend, workers=workers)
    if progress is not None:
        it = progress(it, total=len(todo), desc="filter comparison")
    for _, res in it:
        rows.extend(res)
        if on_rows is not None:
            on_rows(res)
    return rows


def _agg(rows, key, fn=np.median):
    v = np.array([r[key] for r in rows if r.get(key) is not None], dtype=float)
    v = v[np.isfinite(v)] if key != "convergence_mm" else v[~np.isnan(v)]
    return float(fn(v)) if v.size else float("nan")


def summarise(rows: list[dict]) -> dict:
    """{model: {method: {condition: {metric: median over runs}, "by_sigma": {...}}}}."""
    out: dict = {}
    for r in rows:
        out.setdefault(r["model"], {}).setdefault(r["method"], {}).setdefault(r["condition"], []).append(r)
    summ: dict = {}
    for model, by_m in out.items():
        summ[model] = {}
        for method, by_c in by_m.items():
            ent = {}
            for cond, rs in by_c.items():
                e = {k: _agg(rs, k) for k in ("e_t_median_mm", "e_t_p95_mm", "roll_median_deg", "roll_p95_deg",
                                               "convergence_mm", "steps_per_s", "rejected_fraction",
                                               "low_confidence_fraction", "defined_fraction")}
                e["convergence_max_mm"] = _agg(rs, "convergence_mm", np.max)
                e["by_sigma"] = {}
                for s in sorted({r["sigma_mm"] for r in rs}):
                    sub = [r for r in rs if r["sigma_mm"] == s]
                    e["by_sigma"][f"{s:.2f}"] = {k: _agg(sub, k) for k in ("e_t_median_mm", "e_t_p95_mm",
                                                                          "roll_median_deg", "roll_p95_deg",
                                                                          "convergence_mm")}
                ent[cond] = e
            summ[model][method] = ent
    return summ


def choose_default(summ: dict, model: str = "spbn") -> tuple[str, str]:
    """(filter, reason): the fastest Kalman/particle filter whose clean and outlier roll p95
    and E_t p95 are within 10 % of the best of them (accuracy first, then speed)."""
    cand = [m for m in ("ekf", "ukf", "pf") if m in summ.get(model, {})]
    if not cand:
        return "ekf", "no comparison rows"

    def score(m, cond, key):
        return summ[model][m].get(cond, {}).get(key, float("inf"))

    ok = []
    for m in cand:
        good = True
        for cond in ("clean", "outliers", "wrong_roll"):
            for key in ("roll_p95_deg", "e_t_p95_mm"):
                best = min(score(c, cond, key) for c in cand)
                if score(m, cond, key) > 1.10 * best + 1e-9:
                    good = False
        if good:
            ok.append(m)
    pool = ok or cand
    pick = max(pool, key=lambda m: score(m, "clean", "steps_per_s"))
    sp = {m: score(m, "clean", "steps_per_s") for m in cand}
    reason = (f"{pick}: within 10 % of the best roll p95 and E_t p95 under clean, outlier and wrong-roll "
              f"conditions ({', '.join(ok) or 'none'} qualify), and the fastest of those "
              f"({', '.join(f'{m} {sp[m]:.0f}' for m in cand)} steps/s)")
    return pick, reason


def _f(v, nd=2):
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else (
        "∞" if isinstance(v, float) and math.isinf(v) else f"{v:.{nd}f}")


def report_section(rows: list[dict]) -> str:
    """The Markdown section: comparison tables, robustness, 5-DoF gain, default filter."""
    summ = summarise(rows)
    L = ["", "## Filter comparison: EKF vs UKF vs PF vs geometric", "",
         "Medians over runs (errors after the first 10 mm, both/all segments). Kalman filters gated "
         f"(EKF: whole row at d² > {EKF_ROW_GATE:.2f}; UKF/PF per sensor at χ²(0.999, dof)). "
         f"Conditions: clean; wrong initial roll {WRONG_ROLL_DEG:.0f}°; {100 * OUTLIER_FRACTION:.0f} % "
         f"outliers of {OUTLIER_MM:.0f} mm; {100 * DROPOUT_FRACTION:.0f} % dropouts in stretches of "
         f"{DROPOUT_SPAN} samples; 5-DoF sensor axes (0.5° noise). Raw rows: comparison.csv.", ""]
    for model in ("spbn", "pbn4"):
        if model not in summ:
            continue
        sm_ = summ[model]
        sig = sorted({r["sigma_mm"] for r in rows if r["model"] == model})
        L += [f"### {model}: accuracy per σ (clean)", "",
              "| method | " + " | ".join(f"σ={s:.2f}: E_t med / roll p95" for s in sig) + " | steps/s |",
              "|---|" + "---|" * (len(sig) + 1)]
        for m in METHODS:
            if m not in sm_ or "clean" not in sm_[m]:
                continue
            c = sm_[m]["clean"]
            cells = [f"{_f(c['by_sigma'].get(f'{s:.2f}', {}).get('e_t_median_mm'), 3)} / "
                     f"{_f(c['by_sigma'].get(f'{s:.2f}', {}).get('roll_p95_deg'))}" for s in sig]
            L.append(f"| {m} | " + " | ".join(cells) + f" | {_f(c['steps_per_s'], 0)} |")
        L += ["", f"### {model}: robustness and convergence", "",
              "| method | roll p95 clean | roll p95 2 % 5 mm outliers (× clean) | roll p95 5 % dropouts | "
              "E_t p95 clean / outliers [mm] | convergence from 30° median / max [mm] | "
              "rejected (outliers) | low-confidence rows (outliers) |",
              "|---|---|---|---|---|---|---|---|"]
        for m in METHODS:
            if m not in sm_:
                continue
            e = sm_[m]
            c, o, d, w = (e.get(k, {}) for k in ("clean", "outliers", "dropouts", "wrong_roll"))
            ratio = (o.get("roll_p95_deg", float("nan")) / c.get("roll_p95_deg", float("nan"))
                     if c.get("roll_p95_deg") else float("nan"))
            L.append(f"| {m} | {_f(c.get('roll_p95_deg'))} | {_f(o.get('roll_p95_deg'))} ({_f(ratio)}×) | "
                     f"{_f(d.get('roll_p95_deg'))} | {_f(c.get('e_t_p95_mm'), 3)} / {_f(o.get('e_t_p95_mm'), 3)} | "
                     f"{_f(w.get('convergence_mm'), 1)} / {_f(w.get('convergence_max_mm'), 1)} | "
                     f"{_f(100 * o.get('rejected_fraction', float('nan')), 1)} % | "
                     f"{_f(100 * o.get('low_confidence_fraction', float('nan')), 1)} % |")
        L += ["", f"### {model}: 5-DoF sensor axes (roll gain)", "",
              "| method | roll median 3-DoF → 5-DoF | roll p95 3-DoF → 5-DoF | convergence from 30° 3-DoF → 5-DoF "
              "median / max [mm] |", "|---|---|---|---|"]
        for m in ("ekf", "ukf", "pf"):  # the ekf row's 5-DoF side is `ekf-gated` (see the note below)
            if m not in sm_ or "5dof" not in sm_[m]:
                continue
            c, f5, w, w5 = (sm_[m].get(k, {}) for k in ("clean", "5dof", "wrong_roll", "5dof_wrong_roll"))
            L.append(f"| {m} | {_f(c.get('roll_median_deg'))} → {_f(f5.get('roll_median_deg'))} | "
                     f"{_f(c.get('roll_p95_deg'))} → {_f(f5.get('roll_p95_deg'))} | "
                     f"{_f(w.get('convergence_mm'), 1)} / {_f(w.get('convergence_max_mm'), 1)} → "
                     f"{_f(w5.get('convergence_mm'), 1)} / {_f(w5.get('convergence_max_mm'), 1)} |")
        L += ["", "The ekf row's 5-DoF columns are `--filter ekf-gated` (the per-sensor gated EKF, which "
              "uses the axes); `--filter ekf` itself takes the sensor positions only."]
        pick, why = choose_default(summ, model)
        L += ["", f"**Default filter for {model}: {pick}.** {why}.", ""]
    return "\n".join(L)


CONTRACT_METRICS = ["e_t_median_mm", "e_t_p95_mm", "roll_median_deg", "roll_p95_deg", "orientation_median_deg",
                    "convergence_mm", "steps_per_s"]


def contract_rows(rows: list[dict], methods=("ukf", "pf")) -> list[dict]:
    """The two-segment clean runs of ``methods`` as rows of the bench's results.csv
    (CONTRACTS §5 columns; the EKF and geometric rows are the Fig. 4.5 bench's own)."""
    out = []
    for r in rows:
        if r["model"] == "spbn" and r["condition"] == "clean" and r["method"] in methods:
            e = {k: r[k] for k in ("method", "case", "sigma_mm", "repetition", *CONTRACT_METRICS, "seconds_run")}
            out.append({k: (None if isinstance(v, float) and not math.isfinite(v) and k != "convergence_mm" else v)
                        for k, v in e.items()})
    return out


def contract_summary(crow: list[dict]) -> dict:
    """summary.json entries for the rows of :func:`contract_rows`, in the bench's format
    (a run fails when E_t p95 >= 1 mm or roll p95 >= 5 deg, as there)."""
    out = {}
    for m in sorted({r["method"] for r in crow}):
        mine = [r for r in crow if r["method"] == m]
        ent = {"median": {}, "q25": {}, "q75": {}}
        for k in CONTRACT_METRICS:
            v = np.array([r[k] for r in mine if r[k] is not None], dtype=float)
            v = v[np.isfinite(v)]
            for name, q in (("median", 50), ("q25", 25), ("q75", 75)):
                ent[name][k] = float(np.percentile(v, q)) if v.size else None

        def failed(r):
            return r["e_t_p95_mm"] is None or r["roll_p95_deg"] is None or r["e_t_p95_mm"] >= 1.0 or r["roll_p95_deg"] >= 5.0

        sig = sorted({r["sigma_mm"] for r in mine})
        ent["failure_rate"] = float(np.median([np.mean([failed(r) for r in mine if r["sigma_mm"] == s]) for s in sig]))
        ent["failure_rate_pooled"] = float(np.mean([failed(r) for r in mine]))
        ent["seconds"] = {"run": float(np.median([r["seconds_run"] for r in mine]))}
        out[m] = ent
    return out


def bench_section(out_dir, quick: bool = False, progress=None, backend: str | None = None,
                  workers: int | None = None):
    """Run (or resume) the comparison into ``out_dir`` (``comparison_jobs.jsonl``,
    ``comparison.csv``, ``comparison.json``); returns ``(markdown, results_rows, summary)``
    — the section for report.md, the UKF/PF rows for results.csv and their summary.json
    entries; called by :func:`needlenav.bench.estimation.experiment.run_estimation_bench`.
    ``backend`` defaults to ``process`` for the full study, ``serial`` for ``quick``."""
    if backend is None:
        backend = "serial" if quick else "process"
    out = Path(out_dir)
    log = RunLog(out / "comparison_jobs.jsonl")
    want = set(jobs(quick))  # the log may hold another run's rows (quick vs full): use this run's
    done = [r for r in log.read() if (r["model"], r["case"], float(r["sigma_mm"]), int(r["repetition"])) in want]

    def append(rs):
        log.append({k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()} for r in rs)

    rows = run_comparison(quick, backend, workers, progress, done, append)
    rows = [{k: (float("nan") if v is None else v) for k, v in r.items()} for r in rows]
    rows.sort(key=lambda r: (r["model"], METHODS.index(r["method"]), CONDITIONS.index(r["condition"]),
                             r["case"], r["sigma_mm"], r["repetition"]))
    write_csv(out / "comparison.csv", COLUMNS, rows)
    summ = summarise(rows)
    defaults = {m: dict(zip(("filter", "reason"), choose_default(summ, m))) for m in summ}

    write_json(out / "comparison.json", json_safe({"summary": summ, "default": defaults}))
    crow = contract_rows(rows)
    return report_section(rows), crow, contract_summary(crow)
