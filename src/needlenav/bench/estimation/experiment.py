"""`needlenav bench estimation`: the thesis's chapter-4 experiments into one folder DIR.

1. the two-segment (sPBN) simulation study of Fig. 4.5 (:mod:`.fig45`): ``jobs.jsonl``,
   ``samples/``, ``fig_4_5_table.json``, ``fig_4_5.png``;
2. the filter comparison EKF vs UKF vs PF vs geometric (:mod:`.filters`):
   ``comparison_jobs.jsonl``, ``comparison.csv``, ``comparison.json``; its two-segment clean
   UKF/PF runs join results.csv and summary.json;
3. the four-segment table (:mod:`.pbn4`): ``pbn4/``;
4. the leader rule of the sPBN coupling, sign(delta_t) vs the encoders (:mod:`.leader`):
   ``leader.json``;
5. model mismatch, every filter on both needles when the truth disobeys the model
   (:mod:`.mismatch`): ``mismatch_jobs.jsonl``, ``mismatch.csv``, ``mismatch.json``; its
   rows join results.csv with ``case`` = ``<insertion>/<mismatch>``.

``results.csv``, ``summary.json`` and ``report.md`` (the three sections) are written
atomically at the end. A run restarted on the same DIR resumes every part
(:mod:`needlenav.bench.runlog`) and refuses a DIR whose ``bench_config.json`` holds other
settings.
"""

from __future__ import annotations

from pathlib import Path

from ...io.atomic import json_safe, write_csv, write_json, write_text
from ..runlog import claim_settings
from . import fig45, filters, leader, mismatch, pbn4


def run_estimation_bench(out_dir, quick: bool = False, progress=None) -> None:
    """Run (or resume) the chapter-4 benchmark into ``out_dir``."""
    out = Path(out_dir)
    cfg = fig45.study_config(quick)
    claim_settings(out, cfg, "an estimation bench")
    rows = fig45.run_study(out, cfg, progress)
    comp_md, comp_rows, comp_summary = filters.bench_section(out, quick, progress)
    mm_md, mm_rows, mm_summary = mismatch.bench_section(out, quick, progress)
    write_csv(out / "results.csv", fig45.COLUMNS, rows + comp_rows + mm_rows)
    pooled = fig45.pooled_table(out / "samples", cfg)
    summary = fig45.summarise(rows, cfg)
    summary.update(comp_summary)
    for method, ent in summary.items():  # each method's mismatch medians beside its own figures
        per = {model: {mm: by_m[method] for mm, by_m in by_mm.items() if method in by_m}
               for model, by_mm in mm_summary.items()}
        ent["mismatch"] = {model: d for model, d in per.items() if d}
    write_json(out / "summary.json", json_safe(summary))
    write_json(out / "fig_4_5_table.json", pooled)
    fig45.write_figure(out, out / "samples", cfg)
    report = fig45.render_report(rows, pooled, summary, cfg)
    lead_md, _ = leader.run_section(out, quick)
    extra = pbn4.run_pbn4_section(out, quick, progress)
    write_text(out / "report.md", report + lead_md + ("\n" + extra if extra else "") + comp_md + mm_md)
