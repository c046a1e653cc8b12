"""Model mismatch: every filter when the simulated tissue does not obey the filter's model.

The sPBN coupling and the PBN4 torsion-rate state are exactly the rules the simulators use
to make the truth, so the other sections show the filters on their own model. Here the
truth is made with a :class:`needlenav.estimation.mismatch.Mismatch` while every filter
keeps its nominal model and the parameters the simulator writes (its nominal k):

* ``none`` — the nominal truth (same insertions, for reference);
* ``torsion×0.5``, ``torsion×1.5`` — the torsion law's amplitude (4.41) ×0.5 / ×1.5 of
  the one the filters' priors assume;
* ``slip`` — the rear segment slips away from follow-the-leader: a random walk of
  ``SLIP_DEG`` = 0.15 °/√mm (the closed loop's ``severe`` value) on a segment's roll while
  it is behind the front;
* ``curvature±25%`` — tissue inhomogeneity, k(s) = k (1 + 0.25 sin(2 pi s / 50 mm + p0)),
  p0 drawn per insertion;
* ``k×0.5``, ``k×2`` — the truth's steering coefficient half / twice the filter's.
  (The sPBN EKF learns k1 online from the nominal value; the PBN4 filter keeps it fixed.)

Both needles, every filter (``ekf``, ``ekf-gated``, ``ukf``, ``pf``, ``ekf-thesis``,
``geometric``); sigma = ``SIGMA`` (0.14 mm); sPBN p1, p3 × 3 seeds, PBN4 planar-c, helix ×
1 seed (the PBN4's UKF and PF cost ~4 s and ~14 s an insertion on one core). The sensor noise of an insertion is the same under every mismatch (one seed per
case and repetition; the slip draws from its own stream), so the rows differ by the truth
alone. ``--quick``: sPBN p1 and PBN4 planar-c, one seed, ``none``, ``torsion×1.5``,
``slip`` and ``k×2`` (PBN4 planar-c: ``none`` and ``k×2``), filters ``ekf``, ``ekf-thesis``
and ``geometric`` only.

Metrics per run (:func:`.filters._metrics`): E_t and |roll error| after the first 10 mm
over all segments (the geometric method where it defines a pose), convergence from the
true initial roll. Rows: ``DIR/mismatch.csv``; resumable log ``DIR/mismatch_jobs.jsonl``;
medians in ``DIR/mismatch.json``; the CONTRACTS §5 rows join results.csv with ``case`` =
``<insertion>/<mismatch>`` (e.g. ``p1/torsion×0.5``, ``helix/k×2``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ...estimation.mismatch import Mismatch
from ...estimation.registry import get_model, make_filter
from ...io.atomic import json_safe, write_csv, write_json
from ...jobs.runner import run_jobs
from ..runlog import RunLog
from .filters import CONTRACT_METRICS, _metrics
from .timing import timed

SIGMA = 0.14
SLIP_DEG = 0.15
CURVATURE = 0.25
CURVATURE_PERIOD_MM = 50.0
MISMATCHES = ("none", "torsion×0.5", "torsion×1.5", "slip", "curvature±25%", "k×0.5", "k×2")
METHODS = ("ekf", "ekf-gated", "ukf", "pf", "ekf-thesis", "geometric")
QUICK_MISMATCHES = ("none", "torsion×1.5", "slip", "k×2")
#: --quick: ours, the thesis's and the geometric baseline (the sequential filters take 0.2-14 s
#: an insertion; they run in the full study)
QUICK_METHODS = {"spbn": ("ekf", "ekf-thesis", "geometric"), "pbn4": ("ekf", "ekf-thesis", "geometric")}
COLUMNS = ["model", "method", "mismatch", "case", "sigma_mm", "repetition", *CONTRACT_METRICS, "seconds_run"]


def config(quick: bool) -> dict:
    if quick:
        return {"spbn": {"cases": ["p1"], "repetitions": 1, "methods": list(QUICK_METHODS["spbn"])},
                "pbn4": {"cases": ["planar-c"], "repetitions": 1, "methods": list(QUICK_METHODS["pbn4"]),
                         "mismatches": ["none", "k×2"]},
                "mismatches": list(QUICK_MISMATCHES), "methods": list(METHODS), "sigma_mm": SIGMA}
    return {"spbn": {"cases": ["p1", "p3"], "repetitions": 3, "methods": list(METHODS)},
            "pbn4": {"cases": ["planar-c", "helix"], "repetitions": 1, "methods": list(METHODS)},
            "mismatches": list(MISMATCHES), "methods": list(METHODS), "sigma_mm": SIGMA}


def insertion_seed(model: str, case: str, rep: int) -> int:
    """One seed per (needle, insertion, repetition), shared by every mismatch."""
    ss = np.random.SeedSequence([sum(map(ord, model)), sum(map(ord, case)), 4242, rep])
    return int(ss.generate_state(1)[0])


def make_mismatch(name: str, seed: int) -> Mismatch:
    """The truth-side perturbation ``name`` (module docstring); the curvature's phase is drawn
    from ``seed`` (U(0, 2 pi))."""
    if name == "none":
        return Mismatch()
    if name.startswith("torsion×"):
        return Mismatch(torsion=float(name.split("×")[1]))
    if name.startswith("k×"):
        return Mismatch(steering=float(name.split("×")[1]))
    if name == "slip":
        return Mismatch(slip_deg_per_sqrt_mm=SLIP_DEG)
    if name == "curvature±25%":
        phase = float(np.random.default_rng([seed, 11]).uniform(0.0, 2.0 * math.pi))
        return Mismatch(curvature_amplitude=CURVATURE, curvature_period_mm=CURVATURE_PERIOD_MM,
                        curvature_phase_rad=phase)
    raise ValueError(f"unknown mismatch {name!r}")


def run_job(job: tuple) -> list[dict]:
    """Every method on one insertion ``(model, case, mismatch, rep, methods)``; result rows.
    Top level and picklable (:func:`needlenav.jobs.runner.run_jobs`)."""
    model_name, case, mm_name, rep, methods = job
    seed = insertion_seed(model_name, case, rep)
    model = get_model(model_name)
    sim = model.simulate(case, SIGMA, seed, mismatch=make_mismatch(mm_name, seed))
    depth = sim.log.lengths.min(axis=1)
    pf_seed = int(np.random.SeedSequence([seed, 78]).generate_state(1)[0])
    rows = []
    for method in methods:
        defined = None
        if method == "geometric":
            g, sec, sps = timed(model.run_geometric, sim.log, sim.params)
            track, defined = g.track, g.defined
        else:
            filt = make_filter(sim.params, method, pf_seed)
            if method in ("ekf", "ekf-thesis"):
                filt.run(sim.log)  # numba warm-up is not the filter's speed
            track, sec, sps = timed(filt.run, sim.log)
        row = {"model": model_name, "method": method, "mismatch": mm_name, "case": case, "sigma_mm": SIGMA,
               "repetition": rep}
        row.update(_metrics(track, sim.truth, depth, defined))
        row["steps_per_s"] = sps
        row["seconds_run"] = sec
        rows.append(row)
    return rows


def jobs(cfg: dict) -> list[tuple]:
    return [(model, case, mm, rep, tuple(cfg[model]["methods"])) for model in ("spbn", "pbn4")
            for case in cfg[model]["cases"] for mm in _mismatches(cfg, model) for rep in range(cfg[model]["repetitions"])]


def _mismatches(cfg: dict, model: str) -> list:
    """The mismatches run on ``model`` (its own list in ``--quick``, else the study's)."""
    return cfg[model].get("mismatches", cfg["mismatches"])


def _med(rows, key, q=50):
    v = np.array([r[key] for r in rows if r.get(key) is not None], dtype=float)
    v = v[~np.isnan(v)]
    if not v.size:
        return float("nan")
    # a run that never settles (convergence inf) counts as the longest, without inf - inf
    return float(np.percentile(v, q, method="lower" if np.isinf(v).any() else "linear"))


def summarise(rows: list[dict], cfg: dict) -> dict:
    """{model: {mismatch: {method: {e_t_median_mm, e_t_p95_mm, roll_median_deg, roll_p95_deg,
    convergence_mm (medians over runs), roll_p95_max_deg, n}}}}."""
    out: dict = {}
    for model in ("spbn", "pbn4"):
        out[model] = {}
        for mm in _mismatches(cfg, model):
            out[model][mm] = {}
            for m in cfg[model]["methods"]:
                sub = [r for r in rows if r["model"] == model and r["mismatch"] == mm and r["method"] == m]
                if not sub:
                    continue
                ent = {k: _med(sub, k) for k in ("e_t_median_mm", "e_t_p95_mm", "roll_median_deg", "roll_p95_deg",
                                                 "convergence_mm")}
                ent["roll_p95_max_deg"] = _med(sub, "roll_p95_deg", 100)
                ent["n"] = len(sub)
                out[model][mm][m] = ent
    return out


def _f(v, nd=2):
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else (
        "∞" if isinstance(v, float) and math.isinf(v) else f"{v:.{nd}f}")


def render(summ: dict, cfg: dict) -> str:
    L = ["", "## Model mismatch: the truth disobeys the filters' model", "",
         f"σ = {cfg['sigma_mm']:.2f} mm; the filters keep their nominal model and the simulator's parameters; the "
         f"truth has the torsion amplitude ×0.5 / ×1.5, rear-segment slip ({SLIP_DEG:g} °/√mm random walk while "
         f"behind), curvature ±{100 * CURVATURE:.0f} % with depth (period {CURVATURE_PERIOD_MM:.0f} mm, random "
         "phase) or k₁ ×0.5 / ×2. Cells: E_t median [mm] / roll p95 [deg], medians over runs "
         f"(sPBN {', '.join(cfg['spbn']['cases'])} × {cfg['spbn']['repetitions']}, PBN4 "
         f"{', '.join(cfg['pbn4']['cases'])} × {cfg['pbn4']['repetitions']}; the same sensor noise under every "
         "mismatch). Raw rows: mismatch.csv; results.csv rows have case = insertion/mismatch.", ""]
    for model in ("spbn", "pbn4"):
        mms = [mm for mm in _mismatches(cfg, model) if summ[model].get(mm)]
        if not mms:
            continue
        L += [f"### {model}", "", "| method | " + " | ".join(mms) + " |", "|---|" + "---|" * len(mms)]
        for m in cfg[model]["methods"]:
            cells = []
            for mm in mms:
                e = summ[model][mm].get(m)
                cells.append("–" if e is None else f"{_f(e['e_t_median_mm'], 3)} / {_f(e['roll_p95_deg'])}")
            L.append(f"| {m} | " + " | ".join(cells) + " |")
        L.append("")
    return "\n".join(L)


def contract_rows(rows: list[dict]) -> list[dict]:
    """The rows as results.csv rows (CONTRACTS §5), ``case`` = ``<insertion>/<mismatch>``."""
    out = []
    for r in rows:
        e = {"method": r["method"], "case": f"{r['case']}/{r['mismatch']}", "sigma_mm": r["sigma_mm"],
             "repetition": r["repetition"], **{k: r[k] for k in CONTRACT_METRICS}, "seconds_run": r["seconds_run"]}
        out.append({k: (None if isinstance(v, float) and not math.isfinite(v) and k != "convergence_mm" else v)
                    for k, v in e.items()})
    return out


def bench_section(out_dir, quick: bool = False, progress=None, backend: str | None = None,
                  workers: int | None = None):
    """Run (or resume) the mismatch study into ``out_dir``; returns ``(markdown, results rows,
    summary)`` (summary = :func:`summarise`'s, also in ``DIR/mismatch.json``)."""
    if backend is None:
        backend = "serial" if quick else "process"
    out = Path(out_dir)
    cfg = config(quick)
    want = jobs(cfg)
    log = RunLog(out / "mismatch_jobs.jsonl")
    key = lambda r: (r["model"], r["case"], r["mismatch"], int(r["repetition"]))  # noqa: E731
    wanted = {j[:4] for j in want}
    done = [r for r in log.read() if key(r) in wanted and r["method"] in cfg[r["model"]]["methods"]]
    have: dict = {}
    for r in done:
        have.setdefault(key(r), set()).add(r["method"])
    todo = [j for j in want if not set(j[4]) <= have.get(j[:4], set())]
    done = [r for r in done if set(cfg[r["model"]]["methods"]) <= have.get(key(r), set())]
    seen: set = set()  # a job logged twice (an interrupted run resumed) counts once
    done = [r for r in done if not ((key(r), r["method"]) in seen or seen.add((key(r), r["method"])))]
    rows = list(done)
    it = run_jobs(run_job, todo, backend=backend, workers=workers)
    if progress is not None:
        it = progress(it, total=len(todo), desc="model mismatch")
    for _, res in it:
        log.append({k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()} for r in res)
        rows.extend(res)
    rows = [{k: (float("nan") if v is None else v) for k, v in r.items()} for r in rows]
    order = {mm: i for i, mm in enumerate(cfg["mismatches"])}
    rows.sort(key=lambda r: (r["model"], cfg["methods"].index(r["method"]), r["case"], order[r["mismatch"]],
                             r["repetition"]))
    write_csv(out / "mismatch.csv", COLUMNS, rows)
    summ = summarise(rows, cfg)
    write_json(out / "mismatch.json", json_safe({"config": cfg, "summary": summ}))
    return render(summ, cfg), contract_rows(rows), summ
