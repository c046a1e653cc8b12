"""Four-segment table of `needlenav bench estimation` (thesis §4.3.2, §4.4.2, §4.5.2).

Called by :func:`needlenav.bench.estimation.experiment.run_estimation_bench` after the sPBN
study; writes ``DIR/pbn4/results.csv``, ``DIR/pbn4/summary.json`` and returns the markdown
appended to ``DIR/report.md``. Resumable like the sPBN study (:mod:`needlenav.bench.runlog`:
``DIR/pbn4/jobs.jsonl``, settings in ``DIR/pbn4/bench_config.json``).

Jobs: case (the pbn4 profiles) × sigma (0.07, 0.14, 0.21, 0.28 mm) × repetition (3);
``--quick``: planar-c, helix × 0.07, 0.14 × 1. Each insertion is filtered by

* ``ekf`` — ``estimate --filter ekf`` with the parameters the simulator writes (the fix:
  physics-derived Qp, torsion-rate state, common-mode roll prior, first-sample roll
  initialisation);
* ``ekf-thesis`` — ``estimate --filter ekf-thesis``, the thesis's filter as written,
  *without the fix*: 15 states, one scalar Qp = 1e-2 and Qm = 1 mm^2 (its in-gel values,
  §4.3.2 — the only settings the thesis gives for this filter), rolls independent;
* ``geometric`` — the centre-line method (§4.3.2), scored where it defines a pose.

Columns (CONTRACTS §5, then ours): E_t median / p95 (mm, all four tips, after the first
10 mm), roll error median / p95 (deg), orientation (geodesic) median, convergence length
(mm, filter started at the true roll), steps per second (log rows over the filter's run on
one core, timed by the bench after a warm-up run), ``convergence_wrong_roll_mm`` (started 30 deg off; for ``ekf`` with the
first-sample roll initialisation off in that run, which would otherwise just replace the
wrong start), ``rmse_x/y/z_mm``
(estimated sensor positions against the EM readings, as the thesis's in-gel RMSE),
``defined_fraction`` (geometric), ``seconds_run``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ...estimation import metrics
from ...estimation.needles.pbn4 import model as pm
from ...estimation.needles.pbn4.ekf import Pbn4EKF, make_ekf, make_thesis_ekf
from ...estimation.registry import get_model
from ...io.atomic import finite_or_none, write_csv, write_json
from ..runlog import RunLog, claim_settings
from .timing import timed

CASES = ("planar-c", "planar-s", "helix", "helix-tight", "paired")
SIGMAS = (0.07, 0.14, 0.21, 0.28)
METHODS = ("ekf", "ekf-fixed-k", "ekf-thesis", "geometric")
SKIP_MM = 10.0
THESIS_RMSE = (0.57, 0.04, 0.07)
COLUMNS = ["method", "case", "sigma_mm", "repetition", "e_t_median_mm", "e_t_p95_mm", "roll_median_deg",
           "roll_p95_deg", "orientation_median_deg", "convergence_mm", "steps_per_s",
           "convergence_wrong_roll_mm", "rmse_x_mm", "rmse_y_mm", "rmse_z_mm", "defined_fraction",
           "seconds_run"]


def _config(quick: bool) -> dict:
    return {"version": 1, "quick": bool(quick),
            "cases": ["planar-c", "helix"] if quick else list(CASES),
            "sigmas": [0.07, 0.14] if quick else list(SIGMAS),
            "repetitions": 1 if quick else 3, "skip_mm": SKIP_MM}


def _seed(case: str, sigma: float, rep: int) -> int:
    ss = np.random.SeedSequence([4, CASES.index(case), int(round(sigma * 100)), rep])
    return int(ss.generate_state(1)[0])


def _run_case(case: str, sigma: float, rep: int) -> list[dict]:
    model = get_model("pbn4")
    sim = model.simulate(case, sigma, _seed(case, sigma, rep))
    truth, log = sim.truth, sim.log
    depth = log.lengths.min(axis=1)
    late = np.repeat((depth - depth[0] >= SKIP_MM)[:, None], 4, axis=1)

    def scores(track, mask):
        et = metrics.position_error(track.position, truth.position)
        roll = np.abs(metrics.roll_error_deg(track.roll_deg, truth.roll_deg))
        geo = metrics.orientation_error_deg(track.quaternion, truth.quaternion)
        q = lambda a, p: finite_or_none(np.percentile(a[mask], p)) if mask.any() else None  # noqa: E731
        return roll, {"e_t_median_mm": q(et, 50), "e_t_p95_mm": q(et, 95), "roll_median_deg": q(roll, 50),
                      "roll_p95_deg": q(roll, 95), "orientation_median_deg": q(geo, 50)}

    def conv(roll):
        # inf (the last sample is outside 5 deg) is kept: a run that never settles must
        # count as the longest, not vanish from the medians (json writes it as Infinity)
        return float(max(metrics.convergence_length(depth, roll[:, i]) for i in range(4)))

    def rmse(filt, states):
        L, dlr, z, valid = filt.inputs(log)
        h = np.array([pm.measurement(x[:pm.N_STATE], filt.k, filt.eps, filt.offsets) for x in states])
        d = np.where(valid, h - z, np.nan).reshape(len(log), 4, 3)[depth - depth[0] >= SKIP_MM]
        return [finite_or_none(np.sqrt(np.nanmean(d[..., a] ** 2))) for a in range(3)]

    rows = []
    # (filter, parameters, the filter for the run started 30 deg off). For the fixed filter
    # the first-sample roll initialisation is off in that run — it would simply replace the
    # 30 deg — so the wrong start really reaches the filter.
    # ekf = `estimate --filter ekf` (k estimated on line); ekf-fixed-k = the same filter with k fixed
    variants = {"ekf": (lambda p: make_ekf(p, estimate_k=True), sim.params,
                        lambda p: Pbn4EKF(p, roll_init=False, common_prior=True, torsion_rate=True, estimate_k=True)),
                "ekf-fixed-k": (lambda p: make_ekf(p), sim.params,
                                lambda p: Pbn4EKF(p, roll_init=False, common_prior=True, torsion_rate=True)),
                "ekf-thesis": (make_thesis_ekf, sim.params, None)}  # `estimate --filter ekf-thesis`
    for name, (make, params, make_wrong) in variants.items():
        filt = make(params)
        filt.run_states(log)                       # warm-up (compile / cache load)
        (states, _, _), sec_states, _ = timed(filt.run_states, log)
        track, sec_run, sps = timed(filt.run, log)
        sec = sec_states + sec_run
        roll, sc = scores(track, late)
        wrong = (make_wrong or make)(dataclasses.replace(params, initial_roll_deg=30.0)).run(log)
        roll_w, _ = scores(wrong, late)
        rx, ry, rz = rmse(filt, states)
        rows.append({"method": name, "case": case, "sigma_mm": sigma, "repetition": rep, **sc,
                     "convergence_mm": conv(roll), "steps_per_s": finite_or_none(sps),
                     "convergence_wrong_roll_mm": conv(roll_w), "rmse_x_mm": rx, "rmse_y_mm": ry,
                     "rmse_z_mm": rz, "defined_fraction": 1.0, "seconds_run": sec})
    g, sec, sps = timed(model.run_geometric, log, sim.params)
    mask = late & g.defined
    roll, sc = scores(g.track, mask)
    rows.append({"method": "geometric", "case": case, "sigma_mm": sigma, "repetition": rep, **sc,
                 "convergence_mm": None, "steps_per_s": finite_or_none(sps),
                 "convergence_wrong_roll_mm": None, "rmse_x_mm": None, "rmse_y_mm": None, "rmse_z_mm": None,
                 "defined_fraction": finite_or_none(g.defined[:, 0].mean()), "seconds_run": sec})
    return rows


def _key(row) -> str:
    return f"{row['method']}|{row['case']}|{row['sigma_mm']:.2f}|{row['repetition']}"


def run_pbn4_section(out_dir, quick: bool = False, progress=None) -> str:
    """Run (or resume) the four-segment study under ``out_dir/pbn4``; returns its markdown."""
    out = Path(out_dir) / "pbn4"
    cfg = _config(quick)
    claim_settings(out, cfg, "a four-segment bench")
    log = RunLog(out / "jobs.jsonl")
    done = {_key(row): row for row in log.read()}
    todo = [(c, s, r) for c in cfg["cases"] for s in cfg["sigmas"] for r in range(cfg["repetitions"])
            if not all(f"{m}|{c}|{s:.2f}|{r}" in done for m in METHODS)]
    it = progress(todo, total=len(todo), desc="pbn4 bench") if progress else todo
    for c, s, r in it:
        rows = _run_case(c, s, r)
        log.append(rows)
        for row in rows:
            done[_key(row)] = row
    rows = [done[f"{m}|{c}|{s:.2f}|{r}"] for m in METHODS for c in cfg["cases"] for s in cfg["sigmas"]
            for r in range(cfg["repetitions"])]
    write_csv(out / "results.csv", COLUMNS, rows)
    summary = _summary(rows, cfg)
    write_json(out / "summary.json", _json_safe(summary))
    return _report(summary, cfg)


def _json_safe(obj):
    """inf -> the string "inf" (standard JSON has no infinity; a never-settling run stays visible)."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, float) and np.isinf(obj):
        return "inf" if obj > 0 else "-inf"
    return obj


def _med(rows, key, q=50):
    v = np.array([r[key] for r in rows if r.get(key) is not None], dtype=float)
    if not v.size:
        return None
    p = float(np.percentile(v, q, method="lower" if np.isinf(v).any() else "linear"))
    return p if not np.isnan(p) else None


def _summary(rows, cfg) -> dict:
    out = {}
    for m in METHODS:
        out[m] = {}
        for s in cfg["sigmas"]:
            sub = [r for r in rows if r["method"] == m and r["sigma_mm"] == s]
            ent = {k: _med(sub, k) for k in COLUMNS[4:]}
            for k in ("convergence_mm", "convergence_wrong_roll_mm", "roll_p95_deg"):
                ent[k + "_max"] = _med(sub, k, 100)
            cw = [float(r["convergence_wrong_roll_mm"]) for r in sub if r.get("convergence_wrong_roll_mm") is not None]
            ent["share_wrong_roll_within_15mm"] = float(np.mean(np.array(cw) <= 15.0)) if cw else None
            out[m][f"{s:.2f}"] = ent
    return out


def _t(v, nd=2):
    return "–" if v is None else ("∞" if v == float("inf") else f"{v:.{nd}f}")


def _report(summary, cfg) -> str:
    L = ["", "# Four-segment PBN (§4.3.2, §4.4.2, §4.5.2)", "",
         f"Cases {', '.join(cfg['cases'])} × σ {', '.join(f'{s:.2f}' for s in cfg['sigmas'])} mm × "
         f"{cfg['repetitions']} repetition(s); medians over runs; errors over all four tips after the first "
         f"{cfg['skip_mm']:.0f} mm. `ekf` = the filter with the roll fix and k estimated on line (`estimate --filter ekf`), "
         "`ekf-fixed-k` = the same with k fixed at its nominal value, `ekf-thesis` = the thesis's "
         "15-state filter as written (Qp = 1e-2, Qm = 1 mm², no fix), `geometric` = centre-line method "
         "where defined. Files: pbn4/results.csv, pbn4/summary.json.", "",
         "| σ [mm] | method | E_t median [mm] | E_t p95 [mm] | roll median [deg] | roll p95 [deg] | "
         "conv. from true roll [mm] (max) | conv. from 30° off [mm] (max) | ≤ 15 mm | RMSE x, y, z vs EM [mm] | "
         "defined | steps/s |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in cfg["sigmas"]:
        for m in METHODS:
            e = summary[m][f"{s:.2f}"]
            share = e["share_wrong_roll_within_15mm"]
            rm = "–" if e["rmse_x_mm"] is None else f"{e['rmse_x_mm']:.3f}, {e['rmse_y_mm']:.3f}, {e['rmse_z_mm']:.3f}"
            L.append(f"| {s:.2f} | {m} | {_t(e['e_t_median_mm'], 3)} | {_t(e['e_t_p95_mm'], 3)} | "
                     f"{_t(e['roll_median_deg'])} | {_t(e['roll_p95_deg'])} | "
                     f"{_t(e['convergence_mm'], 1)} ({_t(e['convergence_mm_max'], 1)}) | "
                     f"{_t(e['convergence_wrong_roll_mm'], 1)} ({_t(e['convergence_wrong_roll_mm_max'], 1)}) | "
                     f"{'–' if share is None else f'{100 * share:.0f} %'} | {rm} | "
                     f"{_t(e['defined_fraction'])} | {_t(e['steps_per_s'], 0)} |")
    L += ["", f"Thesis (in gel, 3 insertions): RMSE_xyz = ({', '.join(f'{v:.2f}' for v in THESIS_RMSE)}) mm "
          "between estimated and EM-measured tip positions; pitch and yaw converge fast, roll needs "
          "a long time to converge; the geometric pose is undefined wherever the segments are not "
          "side by side.", ""]
    return "\n".join(L)
