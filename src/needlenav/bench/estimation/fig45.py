"""`needlenav bench estimation`: the thesis's sPBN simulation study, Fig. 4.5 (§4.3.1, §4.4.1).

Jobs: method (``ekf``, ``ekf-thesis``, ``geometric``) × case (insertions p1..p4) × sigma (0.07, 0.14, 0.21,
0.28 mm) × repetition (3) — 144 runs; ``--quick``: p1, p3 × sigma 0.07, 0.28 × 1 repetition.
Each (case, sigma, repetition) is one simulated insertion (seed
``SeedSequence([case#, sigma#, rep])``) that both methods see, as in the thesis.

Per run (CONTRACTS §5 columns, then ours): E_t median / p95 (mm), roll error median / p95
(deg, torsion wrapped to ±180), orientation (geodesic) median, convergence length (mm of
insertion after which the roll error stays within 5 deg), steps per second (the filter's
whole ``run()`` timed by the bench on one core, compile excluded: log rows per second; for
the geometric method likewise). All errors
are over both segments and over the insertion after its first 10 mm (the thesis excludes
the convergence phase); the geometric method only where it defines a pose
(``defined_fraction``). Extra EKF columns: ``convergence_wrong_roll_mm`` — the same
insertion filtered from a wrong initial roll of 30 deg; ``e_t_median_nominal_k1_mm`` and
``k1_final_rel_error`` — filtered from the nominal k1 = 1.85e-4 (2x / 5x too small for
p2 / p3), k1 learnt online; ``roll_p95_nocoupling_deg`` — *our* filter with the
follow-the-leader coupling off (our Qp and noise-matched Qm kept: not the thesis's filter).
``ekf-thesis`` rows are the thesis's filter as Table 4.1 sets it (``estimate --filter
ekf-thesis``: Qp = 1e-9 on every state, Qm = 1 mm^2, no coupling) on the same insertions;
their ``convergence_wrong_roll_mm`` is from the same 30 deg start.

The Fig. 4.5 table pools every sample of every run per sigma (per-run samples are kept in
``DIR/samples/*.npz``); ``fig_4_5.png`` shows them as box plots. ``summary.json``:
``{method: {"median", "q25", "q75": {metric: v}, "failure_rate", "failure_rate_pooled",
"seconds": {...}}}`` where a run *fails* when it misses the thesis's acceptance criteria
(E_t p95 >= 1 mm or roll p95 >= 5 deg), ``failure_rate`` is the median over sigma of the
share of failed runs and ``failure_rate_pooled`` the share over all runs; ``by_sigma``
adds the same per sigma.

Run by :func:`needlenav.bench.estimation.experiment.run_estimation_bench` (with the filter
comparison and the four-segment table into the same DIR). Resumable
(:mod:`needlenav.bench.runlog`): every finished job is appended to ``DIR/jobs.jsonl`` and
its samples saved; a restart skips the jobs already there. Final files are written
atomically.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ...estimation import metrics
from ...estimation.needles.spbn.simulate import K1_NOMINAL
from ...estimation.registry import get_model, make_filter
from ...io.atomic import atomic_path, finite_or_none
from ..runlog import RunLog
from .timing import timed

CASES = ("p1", "p2", "p3", "p4")
SIGMAS = (0.07, 0.14, 0.21, 0.28)
METHODS = ("ekf", "ekf-thesis", "geometric")
FILTERS = ("ekf", "ekf-thesis")  # the methods that are registry filters (the rest: geometric)
SKIP_MM = 10.0
COLUMNS = ["method", "case", "sigma_mm", "repetition", "e_t_median_mm", "e_t_p95_mm", "roll_median_deg",
           "roll_p95_deg", "orientation_median_deg", "convergence_mm", "steps_per_s",
           "yaw_median_deg", "pitch_median_deg", "defined_fraction", "convergence_wrong_roll_mm",
           "e_t_median_nominal_k1_mm", "k1_final_rel_error", "roll_p95_nocoupling_deg", "seconds_run"]
METRICS = ["e_t_median_mm", "e_t_p95_mm", "roll_median_deg", "roll_p95_deg", "orientation_median_deg",
           "convergence_mm", "steps_per_s"]
THESIS = {
    "e_t": "E_t < 1 mm at every sigma for both methods (Fig. 4.5, top row)",
    "ekf_roll": "EKF: roll (phi) is the largest angular error; the 5 deg yardstick is reached at sigma_4 = 0.28 mm",
    "geo": "geometric: E_t < 1 mm and E_r < 5 deg at sigma_1 = 0.07 mm, worsening faster with sigma than the EKF",
    "gel_conv": "in gel the EKF's roll converged within 7.5-10 mm of insertion (Fig. 4.6)",
}
#: Table 4.2 (sPBN in gel, EKF vs the geometric pose): (trial, E_t 25/50/75th mm,
#: E_r,phi (roll) 25/50/75th deg) — with Qp = 1e-3, Qm = 1 mm^2 (§4.3.1, in-gel tuning)
THESIS_GEL = ((1, (0.16, 0.29, 0.46), (0.63, 1.40, 2.57)),
              (2, (0.11, 0.23, 0.39), (1.98, 2.77, 4.74)),
              (3, (0.32, 0.40, 0.47), (2.71, 3.71, 4.90)))


def study_config(quick: bool) -> dict:
    """The settings of the study (stored in DIR/bench_config.json)."""
    cases = ("p1", "p3") if quick else CASES
    sigmas = (0.07, 0.28) if quick else SIGMAS
    reps = 1 if quick else 3
    return {"version": 2, "quick": bool(quick), "cases": list(cases), "sigmas": list(sigmas),
            "repetitions": reps, "methods": list(METHODS), "skip_mm": SKIP_MM}


def _job_key(method, case, sigma, rep) -> str:
    return f"{method}|{case}|{sigma:.2f}|{rep}"


def insertion_seed(case: str, sigma: float, rep: int) -> int:
    """The seed of one simulated two-segment insertion (both methods see it)."""
    ss = np.random.SeedSequence([CASES.index(case), SIGMAS.index(sigma) if sigma in SIGMAS else int(sigma * 1000), rep])
    return int(ss.generate_state(1)[0])


def _run_case(case: str, sigma: float, rep: int, samples_dir: Path) -> list[dict]:
    """Both methods on one simulated insertion; returns their result rows."""
    model = get_model("spbn")
    sim = model.simulate(case, sigma, insertion_seed(case, sigma, rep))
    truth = sim.truth
    depth = sim.log.lengths.min(axis=1)
    late = depth - depth[0] >= SKIP_MM
    rows = []

    def errors(track, defined=None):
        et = metrics.position_error(track.position, truth.position)
        roll = np.abs(metrics.roll_error_deg(track.roll_deg, truth.roll_deg))
        ang = metrics.angle_errors_deg(track.quaternion, truth.quaternion)
        geo = metrics.orientation_error_deg(track.quaternion, truth.quaternion)
        mask = np.repeat(late[:, None], 2, axis=1)
        if defined is not None:
            mask &= defined
        return et, roll, ang, geo, mask

    # EKF (the parameters the simulator writes: the run a user gets from simulate + estimate)
    filt = make_filter(sim.params, "ekf")
    filt.run(sim.log)  # warm-up: numba compile / cache load is not the filter's speed
    est, sec, sps = timed(filt.run, sim.log)
    et, roll, ang, geo, mask = errors(est)
    conv = max(metrics.convergence_length(depth, roll[:, i]) for i in range(2))
    wrong = dataclasses.replace(sim.params, initial_roll_deg=30.0)
    est_w = make_filter(wrong, "ekf").run(sim.log)
    _, roll_w, _, _, _ = errors(est_w)
    conv_w = max(metrics.convergence_length(depth, roll_w[:, i]) for i in range(2))
    est_k = make_filter(dataclasses.replace(sim.params, k=K1_NOMINAL), "ekf").run(sim.log)
    et_k, _, _, _, _ = errors(est_k)
    k1_err = abs(est_k.extras["k1_per_mm2"][-1] / sim.params.simulation["k1_true"] - 1.0)
    plain = dataclasses.replace(sim.params, coupling_deg=0.0)
    est_p = make_filter(plain, "ekf").run(sim.log)
    _, roll_p, _, _, _ = errors(est_p)
    rows.append(_row("ekf", case, sigma, rep, et, roll, ang, geo, mask, conv, sps, sec,
                     conv_w=conv_w, et_k=np.median(et_k[mask]), k1_err=k1_err,
                     roll_p=np.percentile(roll_p[mask], 95)))
    _save(samples_dir, "ekf", case, sigma, rep, et, roll, ang, mask)

    # the thesis's filter (Table 4.1's Qp, Qm; no coupling) on the same insertion
    filt = make_filter(sim.params, "ekf-thesis")
    filt.run(sim.log)
    est, sec, sps = timed(filt.run, sim.log)
    et, roll, ang, geo, mask = errors(est)
    conv = max(metrics.convergence_length(depth, roll[:, i]) for i in range(2))
    _, roll_w, _, _, _ = errors(make_filter(wrong, "ekf-thesis").run(sim.log))
    conv_w = max(metrics.convergence_length(depth, roll_w[:, i]) for i in range(2))
    rows.append(_row("ekf-thesis", case, sigma, rep, et, roll, ang, geo, mask, conv, sps, sec, conv_w=conv_w))
    _save(samples_dir, "ekf-thesis", case, sigma, rep, et, roll, ang, mask)

    g, sec, sps = timed(model.run_geometric, sim.log, sim.params)
    et, roll, ang, geo, mask = errors(g.track, g.defined)
    roll_c = np.where(g.defined, roll, np.nan)
    conv = max(metrics.convergence_length(depth[late], roll_c[late, i]) for i in range(2))
    rows.append(_row("geometric", case, sigma, rep, et, roll, ang, geo, mask, conv, sps, sec,
                     defined=g.defined[late].mean()))
    _save(samples_dir, "geometric", case, sigma, rep, et, roll, ang, mask)
    return rows


def _row(method, case, sigma, rep, et, roll, ang, geo, mask, conv, sps, sec, conv_w=None, et_k=None,
         k1_err=None, roll_p=None, defined=1.0):
    q = lambda a, p: finite_or_none(np.percentile(a[mask], p)) if mask.any() else None  # noqa: E731
    return {"method": method, "case": case, "sigma_mm": sigma, "repetition": rep,
            "e_t_median_mm": q(et, 50), "e_t_p95_mm": q(et, 95), "roll_median_deg": q(roll, 50),
            "roll_p95_deg": q(roll, 95), "orientation_median_deg": q(geo, 50),
            "convergence_mm": finite_or_none(conv), "steps_per_s": finite_or_none(sps),
            "yaw_median_deg": q(ang["yaw"], 50), "pitch_median_deg": q(ang["pitch"], 50),
            "defined_fraction": finite_or_none(defined),
            "convergence_wrong_roll_mm": None if conv_w is None else finite_or_none(conv_w),
            "e_t_median_nominal_k1_mm": None if et_k is None else finite_or_none(et_k),
            "k1_final_rel_error": None if k1_err is None else finite_or_none(k1_err),
            "roll_p95_nocoupling_deg": None if roll_p is None else finite_or_none(roll_p),
            "seconds_run": sec}


def _save(samples_dir: Path, method, case, sigma, rep, et, roll, ang, mask):
    name = samples_dir / f"{method}_{case}_{sigma:.2f}_{rep}.npz"
    with atomic_path(name) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, e_t=et[mask], roll=roll[mask], yaw=ang["yaw"][mask], pitch=ang["pitch"][mask])


def run_study(out: Path, cfg: dict, progress=None) -> list[dict]:
    """Run (or resume) the study's jobs into ``out`` (``jobs.jsonl``, ``samples/``); all its rows."""
    samples_dir = out / "samples"
    samples_dir.mkdir(exist_ok=True)
    log = RunLog(out / "jobs.jsonl")
    done = {_job_key(r["method"], r["case"], r["sigma_mm"], r["repetition"]): r for r in log.read()}
    todo = [(c, s, r) for c in cfg["cases"] for s in cfg["sigmas"] for r in range(cfg["repetitions"])
            if not all(_job_key(m, c, s, r) in done for m in METHODS)]
    it = progress(todo, total=len(todo), desc="estimation bench") if progress else todo
    for case, sigma, rep in it:
        rows = _run_case(case, sigma, rep, samples_dir)
        log.append(rows)
        for row in rows:
            done[_job_key(row["method"], case, sigma, rep)] = row
    return [done[_job_key(m, c, s, r)] for m in METHODS for c in cfg["cases"] for s in cfg["sigmas"]
            for r in range(cfg["repetitions"])]


def pooled_table(samples_dir: Path, cfg) -> dict:
    """{sigma: {method: {e_t_median, e_t_p95, roll_median, roll_p95, yaw_*, pitch_*, n}}}."""
    table = {}
    for s in cfg["sigmas"]:
        table[f"{s:.2f}"] = {}
        for m in METHODS:
            acc = {"e_t": [], "roll": [], "yaw": [], "pitch": []}
            for c in cfg["cases"]:
                for r in range(cfg["repetitions"]):
                    with np.load(samples_dir / f"{m}_{c}_{s:.2f}_{r}.npz") as z:
                        for k in acc:
                            acc[k].append(z[k])
            ent = {}
            for k, v in acc.items():
                v = np.concatenate(v)
                v = v[np.isfinite(v)]
                ent[f"{k}_median"] = finite_or_none(np.median(v)) if v.size else None
                ent[f"{k}_p95"] = finite_or_none(np.percentile(v, 95)) if v.size else None
                ent["n"] = int(v.size)
            table[f"{s:.2f}"][m] = ent
    return table


def _failed(row) -> bool:
    et, ro = row["e_t_p95_mm"], row["roll_p95_deg"]
    return et is None or ro is None or et >= 1.0 or ro >= 5.0


def _stats(rows):
    out = {"median": {}, "q25": {}, "q75": {}}
    for k in METRICS:
        v = np.array([r[k] for r in rows if r[k] is not None], dtype=float)
        v = v[np.isfinite(v)]
        for name, q in (("median", 50), ("q25", 25), ("q75", 75)):
            out[name][k] = finite_or_none(np.percentile(v, q)) if v.size else None
    return out


def summarise(rows, cfg) -> dict:
    summary = {}
    for m in METHODS:
        mine = [r for r in rows if r["method"] == m]
        s = _stats(mine)
        per_sigma = [np.mean([_failed(r) for r in mine if r["sigma_mm"] == sg]) for sg in cfg["sigmas"]]
        s["failure_rate"] = float(np.median(per_sigma))
        s["failure_rate_pooled"] = float(np.mean([_failed(r) for r in mine]))
        s["seconds"] = {"run": float(np.median([r["seconds_run"] for r in mine]))}
        s["by_sigma"] = {}
        for sg in cfg["sigmas"]:
            sub = [r for r in mine if r["sigma_mm"] == sg]
            e = _stats(sub)
            e["failure_rate"] = float(np.mean([_failed(r) for r in sub]))
            if m in FILTERS:
                cw = np.array([r["convergence_wrong_roll_mm"] for r in sub], dtype=float)
                c0 = np.array([r["convergence_mm"] for r in sub], dtype=float)
                e["convergence_right_start_mm"] = {"median": finite_or_none(np.median(c0)), "max": finite_or_none(np.max(c0))}
                e["convergence_wrong_roll_mm"] = {"median": finite_or_none(np.median(cw)),
                                                   "max": finite_or_none(np.max(cw)),
                                                   "share_within_10mm": float(np.mean(cw <= 10.0))}
            if m == "ekf":
                e["k1_final_rel_error_median"] = finite_or_none(np.median([r["k1_final_rel_error"] for r in sub]))
                e["e_t_median_nominal_k1_mm"] = finite_or_none(np.median([r["e_t_median_nominal_k1_mm"] for r in sub]))
            s["by_sigma"][f"{sg:.2f}"] = e
        summary[m] = s
    return summary


def write_figure(out: Path, samples_dir: Path, cfg) -> None:
    """fig_4_5.png: the pooled samples per sigma as box plots."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [("e_t", "E_t [mm]"), ("roll", "E_r roll φ [deg]"), ("pitch", "E_r pitch θ [deg]"),
             ("yaw", "E_r yaw ψ [deg]")]
    fig, axes = plt.subplots(len(names), len(METHODS), figsize=(4.5 * len(METHODS), 11), sharex=True)
    for j, m in enumerate(METHODS):
        for i, (key, label) in enumerate(names):
            data = []
            for s in cfg["sigmas"]:
                vals = []
                for c in cfg["cases"]:
                    for r in range(cfg["repetitions"]):
                        with np.load(samples_dir / f"{m}_{c}_{s:.2f}_{r}.npz") as z:
                            vals.append(z[key])
                v = np.concatenate(vals)
                data.append(v[np.isfinite(v)])
            ax = axes[i, j]
            ax.boxplot(data, showfliers=False)
            ax.set_xticks(range(1, len(cfg["sigmas"]) + 1), [f"{s:.2f}" for s in cfg["sigmas"]])
            if key == "e_t":
                ax.axhline(1.0, color="r", lw=0.8, ls="--")
            elif not (m in FILTERS and key in ("pitch", "yaw")):
                ax.axhline(5.0, color="r", lw=0.8, ls="--")
            ax.set_ylabel(label)
            if i == 0:
                ax.set_title({"ekf": "EKF (ours)", "ekf-thesis": "EKF as Table 4.1 sets it"}.get(m, "geometric approach"))
            if i == len(names) - 1:
                ax.set_xlabel("σ [mm]")
    fig.suptitle("Fig. 4.5 reproduction: errors after the first 10 mm, both segments, all insertions")
    fig.tight_layout()
    with atomic_path(out / "fig_4_5.png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def _f(v, nd=3):
    return "–" if v is None else f"{v:.{nd}f}"


def render_report(rows, pooled, summary, cfg) -> str:
    L = ["# Estimation bench — two-segment PBN, Fig. 4.5 reproduction", "",
         f"Cases {', '.join(cfg['cases'])} × σ {', '.join(f'{s:.2f}' for s in cfg['sigmas'])} mm × "
         f"{cfg['repetitions']} repetition(s); errors over both segments after the first "
         f"{cfg['skip_mm']:.0f} mm of insertion{' (quick subset)' if cfg['quick'] else ''}.", "",
         "## Fig. 4.5 table (pooled samples)", "",
         "| σ [mm] | method | E_t median [mm] | E_t p95 [mm] | roll median [deg] | roll p95 [deg] | "
         "pitch median [deg] | yaw median [deg] |",
         "|---|---|---|---|---|---|---|---|"]
    for s, ent in pooled.items():
        for m in METHODS:
            e = ent[m]
            L.append(f"| {s} | {m} | {_f(e['e_t_median'])} | {_f(e['e_t_p95'])} | {_f(e['roll_median'], 2)} | "
                     f"{_f(e['roll_p95'], 2)} | {_f(e['pitch_median'], 2)} | {_f(e['yaw_median'], 2)} |")
    L += ["", "## Beside the thesis", ""]
    worst_et = max((pooled[s][m]["e_t_p95"] or 0) for s in pooled for m in METHODS)
    L.append(f"- Thesis: {THESIS['e_t']}. Ours: the largest pooled E_t p95 is {worst_et:.3f} mm.")
    top = f"{max(cfg['sigmas']):.2f}"
    L.append(f"- Thesis: {THESIS['ekf_roll']}. Ours: EKF roll p95 at σ = {top} mm is "
             f"{_f(pooled[top]['ekf']['roll_p95'], 2)} deg (median {_f(pooled[top]['ekf']['roll_median'], 2)}).")
    low = f"{min(cfg['sigmas']):.2f}"
    L.append(f"- Thesis: {THESIS['geo']}. Ours: geometric at σ = {low} mm E_t p95 "
             f"{_f(pooled[low]['geometric']['e_t_p95'])} mm, roll median {_f(pooled[low]['geometric']['roll_median'], 2)}"
             f" / p95 {_f(pooled[low]['geometric']['roll_p95'], 2)} deg; at σ = {top} mm roll p95 "
             f"{_f(pooled[top]['geometric']['roll_p95'], 2)} deg.")
    L.append(f"- Thesis: {THESIS['gel_conv']}. Ours (simulation, from a wrong initial roll of 30°): see below.")
    L += ["", "## Our filter beside the thesis's filter (`ekf` vs `ekf-thesis`) and the thesis's figures", "",
          "`ekf-thesis` is the thesis's EKF as Table 4.1 sets it: Qp = 1e-9 on every state, Qm = 1 mm², no "
          "follow-the-leader coupling, no tuning (`needlenav estimate --filter ekf-thesis`). `ekf` is ours: "
          "per-state Qp, Qm = σ² (the calibrated noise), coupling 1.5°. Pooled samples after the first "
          f"{cfg['skip_mm']:.0f} mm; convergence = median per-run depth after which |roll error| ≤ 5° to the end, "
          "filter started 30° off.", "",
          "| σ [mm] | method | E_t median [mm] | E_t p95 [mm] | roll median [deg] | roll p95 [deg] | "
          "conv. from 30° off, median (max) [mm] | thesis, simulation (Fig. 4.5) |",
          "|---|---|---|---|---|---|---|---|"]
    for s in pooled:
        for m in FILTERS:
            e = pooled[s][m]
            c = summary[m]["by_sigma"][s]["convergence_wrong_roll_mm"]
            note = "" if m != "ekf-thesis" else (
                "E_t < 1 mm" + ("; roll reaches the 5° yardstick (σ_4)" if s == top else ""))
            L.append(f"| {s} | {m} | {_f(e['e_t_median'])} | {_f(e['e_t_p95'])} | {_f(e['roll_median'], 2)} | "
                     f"{_f(e['roll_p95'], 2)} | {_f(c['median'], 1)} ({_f(c['max'], 1)}) | {note} |")
    L += ["", "Thesis in gel (Table 4.2, sPBN, EKF against the geometric pose; Qp = 1e-3, Qm = 1 mm², its "
          "in-gel tuning; convergence 8, 7.5, 10 mm): E_t 25/50/75th [mm] and roll E_r,φ 25/50/75th [deg]:", "",
          "| trial | E_t 25th | E_t 50th | E_t 75th | roll 25th | roll 50th | roll 75th |",
          "|---|---|---|---|---|---|---|"]
    for trial, et, ro in THESIS_GEL:
        L.append(f"| {trial} | " + " | ".join(f"{v:.2f}" for v in (*et, *ro)) + " |")
    L += ["", "In gel the reference orientation is the geometric method's, not a truth, and the noise is "
          "the gel's; the simulation rows above are against the simulator's truth."]
    L += ["", "## EKF convergence (depth after which |roll error| <= 5 deg to the end) and online k1", "",
          "| σ [mm] | from a wrong roll of 30°: median [mm] | max [mm] | share ≤ 10 mm | from the true roll: "
          "median [mm] | max [mm] | from nominal k1 = 1.85e-4: final k1 rel. error (median) | E_t median [mm] |",
          "|---|---|---|---|---|---|---|---|"]
    for s, e in summary["ekf"]["by_sigma"].items():
        c, c0 = e["convergence_wrong_roll_mm"], e["convergence_right_start_mm"]
        L.append(f"| {s} | {_f(c['median'], 1)} | {_f(c['max'], 1)} | {100 * c['share_within_10mm']:.0f} % | "
                 f"{_f(c0['median'], 1)} | {_f(c0['max'], 1)} | {_f(e['k1_final_rel_error_median'], 3)} | "
                 f"{_f(e['e_t_median_nominal_k1_mm'])} |")
    L += ["", "## Per-run medians (summary.json)", "",
          "| method | E_t median | roll p95 | convergence [mm] | steps/s | failure rate |", "|---|---|---|---|---|---|"]
    for m in METHODS:
        s = summary[m]
        L.append(f"| {m} | {_f(s['median']['e_t_median_mm'])} | {_f(s['median']['roll_p95_deg'], 2)} | "
                 f"{_f(s['median']['convergence_mm'], 1)} | {_f(s['median']['steps_per_s'], 0)} | "
                 f"{100 * s['failure_rate_pooled']:.0f} % |")
    noc = [r["roll_p95_nocoupling_deg"] for r in rows if r["method"] == "ekf" and r["sigma_mm"] == max(cfg["sigmas"])]
    thz = [r["roll_p95_deg"] for r in rows if r["method"] == "ekf-thesis" and r["sigma_mm"] == max(cfg["sigmas"])]
    L += ["", f"Our filter with the follow-the-leader coupling off (our Qp and Qm kept — *not* the thesis's "
          f"filter) at σ = {top} mm: median per-run roll p95 {_f(float(np.median(noc)), 2)} deg (column "
          f"roll_p95_nocoupling_deg); the thesis's filter (`ekf-thesis`, Table 4.1): "
          f"{_f(float(np.median(thz)), 2)} deg.",
          "", "A run fails when E_t p95 ≥ 1 mm or roll p95 ≥ 5 deg (the thesis's acceptance criteria). "
          "The geometric method is scored only where it defines a pose (defined_fraction).",
          "", "![Fig. 4.5](fig_4_5.png)", ""]
    return "\n".join(L)
