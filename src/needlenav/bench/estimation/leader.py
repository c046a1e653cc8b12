"""Which segment leads: the coupling's leader from sign(delta_t) of the state vs the encoders.

The sPBN EKF's follow-the-leader coupling ties the rear segment's roll to the leader's past
roll. Which segment leads is eq. (4.5)'s sign of the *tip* offset delta_t = delta - eps psi
(:func:`needlenav.estimation.needles.spbn.model.leads_a`, the default ``leader="state"``);
before the fix the coupling took it from the encoders (l1 >= l2, the sign of the base
offset delta; ``leader="encoder"``). The two disagree while |delta| < eps |psi|, i.e. near
each leader switch of a bent needle.

Measured here: at sigma = 0.28 mm, the filter started 30 deg off in roll, on the bench's
sPBN insertions p1..p4 × ``REPS`` seeds (the first three are the Fig. 4.5 bench's own
insertions, :func:`.fig45.insertion_seed`), the convergence length (the bench's
``convergence_mm``: depth after which |roll error| <= 5 deg to the end, the larger of the
two segments') and the roll p95 after 10 mm, with each rule; and the share of rows where
the two rules name different leaders. ``--quick``: p1, p3 × 1 seed. Cheap (two EKF runs
per insertion), so it is recomputed on every run (deterministic) and written to
``DIR/leader.json``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ...estimation import metrics
from ...estimation.filters.monitoring import MonitoredFilter
from ...estimation.needles.spbn import model as sm
from ...estimation.needles.spbn.ekf import SpbnEKF
from ...estimation.registry import get_model
from ...io.atomic import json_safe, write_json
from . import fig45

SIGMA = 0.28
WRONG_ROLL_DEG = 30.0
REPS = 5
RULES = ("state", "encoder")


def config(quick: bool) -> dict:
    return {"cases": ["p1", "p3"] if quick else list(fig45.CASES), "repetitions": 1 if quick else REPS,
            "sigma_mm": SIGMA}


def run_one(case: str, rep: int, sigma: float = SIGMA) -> dict:
    """Both rules on one insertion: {"case", "repetition", "convergence_<rule>_mm",
    "roll_p95_<rule>_deg", "rows_rules_differ"}."""
    sim = get_model("spbn").simulate(case, sigma, fig45.insertion_seed(case, sigma, rep))
    wrong = dataclasses.replace(sim.params, initial_roll_deg=WRONG_ROLL_DEG)
    depth = sim.log.lengths.min(axis=1)
    late = np.repeat((depth - depth[0] >= fig45.SKIP_MM)[:, None], 2, axis=1)
    out = {"case": case, "repetition": rep, "sigma_mm": sigma}
    for rule in RULES:
        ekf = SpbnEKF(wrong, leader=rule)
        track = MonitoredFilter(ekf, gate=wrong.gate).run(sim.log)
        roll = np.abs(metrics.roll_error_deg(track.roll_deg, sim.truth.roll_deg))
        out[f"convergence_{rule}_mm"] = float(max(metrics.convergence_length(depth, roll[:, i]) for i in range(2)))
        out[f"roll_p95_{rule}_deg"] = float(np.percentile(roll[late], 95))
        if rule == "state":
            xs = ekf.run_states(sim.log)[0]
            by_state = np.array([bool(sm.leads_a(x, ekf.eps)) for x in xs])
            by_enc = sim.log.lengths[:, 0] >= sim.log.lengths[:, 1]
            out["rows_rules_differ"] = float(np.mean(by_state != by_enc))
    return out


def run_section(out_dir, quick: bool = False) -> tuple[str, dict]:
    """Run the comparison; writes ``DIR/leader.json``; returns (markdown, summary)."""
    cfg = config(quick)
    rows = [run_one(c, r) for c in cfg["cases"] for r in range(cfg["repetitions"])]
    summ = {"config": cfg, "rows": rows}
    for rule in RULES:
        c = np.array([r[f"convergence_{rule}_mm"] for r in rows])
        summ[rule] = {"convergence_median_mm": float(np.median(c)), "convergence_max_mm": float(np.max(c)),
                      "share_within_10mm": float(np.mean(c <= 10.0)),
                      "roll_p95_median_deg": float(np.median([r[f"roll_p95_{rule}_deg"] for r in rows]))}
    summ["rows_rules_differ_median"] = float(np.median([r["rows_rules_differ"] for r in rows]))
    write_json(out_dir / "leader.json", json_safe(summ))
    return render(summ), summ


def _f(v, nd=1):
    return "∞" if math.isinf(v) else f"{v:.{nd}f}"


def render(summ: dict) -> str:
    cfg = summ["config"]
    L = ["", "## Follow-the-leader: the leader from sign(δ_t) of the state (eq. 4.5) vs the encoders (l1 ≥ l2)", "",
         f"σ = {cfg['sigma_mm']:.2f} mm, filter (`ekf`) started {WRONG_ROLL_DEG:.0f}° off in roll; cases "
         f"{', '.join(cfg['cases'])} × {cfg['repetitions']} seeds. Convergence = depth after which |roll error| "
         "≤ 5° to the end (larger of the two segments). `state` is the filter since the fix; `encoder` the rule "
         "before it.", "",
         "| case | seed | convergence, sign(δ_t) [mm] | convergence, l1 ≥ l2 [mm] | roll p95 sign(δ_t) / l1 ≥ l2 "
         "[deg] | rows where the rules differ |", "|---|---|---|---|---|---|"]
    for r in summ["rows"]:
        L.append(f"| {r['case']} | {r['repetition']} | {_f(r['convergence_state_mm'])} | "
                 f"{_f(r['convergence_encoder_mm'])} | {r['roll_p95_state_deg']:.2f} / {r['roll_p95_encoder_deg']:.2f} | "
                 f"{100 * r['rows_rules_differ']:.1f} % |")
    s, e = summ["state"], summ["encoder"]
    L += ["", f"Median convergence: {_f(s['convergence_median_mm'])} mm with sign(δ_t) vs "
          f"{_f(e['convergence_median_mm'])} mm with l1 ≥ l2 (max {_f(s['convergence_max_mm'])} vs "
          f"{_f(e['convergence_max_mm'])}; within 10 mm: {100 * s['share_within_10mm']:.0f} % vs "
          f"{100 * e['share_within_10mm']:.0f} %); median roll p95 {s['roll_p95_median_deg']:.2f} vs "
          f"{e['roll_p95_median_deg']:.2f} deg. The rules name different leaders on "
          f"{100 * summ['rows_rules_differ_median']:.1f} % of the rows (median per insertion). File: leader.json.",
          "", "The rules can differ only while |δ| < ε|ψ| (ε = 1.06 mm): around a leader switch, and while the "
          "encoders hold the segments aligned on a bent needle (p3's 46–60 s). There the lag τ is ~0 (the "
          "front is at the rear's depth), and with τ = 0 the pseudo-measurement φ_r − φ_l = 0 is the same "
          "whichever segment is called the leader; the choice matters only in the remaining rows near a "
          "switch, where τ > 0.", ""]
    return "\n".join(L)
