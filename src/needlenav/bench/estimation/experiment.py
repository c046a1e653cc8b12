"""`needlenav bench estimation`: the thesis's chapter-4 experiments into one folder DIR.

1. the two-segment (sPBN) simulation study of Fig. 4.5 (:mod:`.fig45`): ``jobs.jsonl``,
   ``samples/``, ``fig_4_5_table.json``, ``fig_4_5.png``;
2. the filter comparison EKF vs UKF vs PF vs geometric (:mod:`.filters`):
   ``comparison_jobs.jsonl``, ``comparison.csv``, ``comparison.json``; its two-segment clean
   UKF/PF runs join results.csv and summary.json;
3. the four-segment table (:mod:`.pbn4`): ``pbn4/``.

``results.csv``, ``summary.json`` and ``report.md`` (the three sections) are written
atomically at the end. A run restarted on the same DIR resumes every part
(:mod:`needlenav.bench.runlog`) and refuses a DIR whose ``bench_config.json`` holds other
settings.
"""

from __future__ import annotations

from pathlib import Path

from ...io.atomic import write_csv, write_json, write_text
from ..runlog import claim_settings
from . import fig45, filters, pbn4


def run_estimation_bench(out_dir, quick: bool = False, progress=None) -> None:
    """Run (or resume) the chapter-4 benchmark into ``out_dir``."""
    out = Path(out_dir)
    cfg = fig45.study_config(quick)
    claim_settings(out, cfg, "an estimation bench")
    rows = fig45.run_study(out, cfg, progress)
    comp_md, comp_rows, comp_summary = filters.bench_section(out, quick, progress)
    write_csv(out / "results.csv", fig45.COLUMNS, rows + comp_rows)
    pooled = fig45.pooled_table(out / "samples", cfg)
    summary = fig45.summarise(rows, cfg)
    summary.update(comp_summary)
    write_json(out / "summary.json", summary)
    write_json(out / "fig_4_5_table.json", pooled)
    fig45.write_figure(out, out / "samples", cfg)
    report = fig45.render_report(rows, pooled, summary, cfg)
    extra = pbn4.run_pbn4_section(out, quick, progress)
    write_text(out / "report.md", report + ("\n" + extra if extra else "") + comp_md)
