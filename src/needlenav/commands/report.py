"""``needlenav report DIR_OR_FILE``: an HTML report written as ``report.html`` beside it.

- a folder written by ``needlenav loop`` (``summary.json`` with a strategy beside
  ``commands.csv``): the closed-loop report (:mod:`needlenav.report.loop_report`);
- a folder with ``plan.json`` (or ``plan.json`` itself): the planning report, written to
  that folder;
- an estimate ``EST.csv`` (any name; recognised by its columns, CONTRACTS §4): the
  estimation report, written to the CSV's folder, with ``truth.csv`` and ``log.csv`` of
  that folder when they are there.

Bad input (a folder without plan.json, a file that is neither, malformed JSON or CSV) is
one line on stderr, exit status 2, and nothing written. The page is assembled in memory
and written atomically, so a failure half-way leaves no report.html behind.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import BadInputError
from ..io.atomic import write_text

REPORT_NAME = "report.html"


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "report",
        help="write an HTML report (planning or estimation) beside a plan folder or an estimate CSV",
        description=("Write report.html beside DIR_OR_FILE: a planning report for a folder holding plan.json, "
                     "an estimation report for an estimate CSV (with truth.csv and log.csv of its folder when "
                     "present). The page is self-contained and works offline."),
        epilog="examples:\n  needlenav report plan_dir\n  needlenav report sim/est.csv",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("target", metavar="DIR_OR_FILE", help="a plan folder (with plan.json) or an estimate CSV")
    parser.set_defaults(func=run)


def classify(target: str | Path) -> tuple[str, Path, Path]:
    """(kind, input, output): kind is "loop", "planning" or "estimation"; BadInputError otherwise."""
    path = Path(target)
    from ..loop.outputs import is_loop_folder

    if is_loop_folder(path):
        return "loop", path, path / REPORT_NAME
    if path.is_dir():
        plan = path / "plan.json"
        if not plan.is_file():
            raise BadInputError(f"{path}: no plan.json in this folder (give a plan folder or an estimate CSV)")
        return "planning", path, path / REPORT_NAME
    if not path.exists():
        raise BadInputError(f"{path}: no such file or folder")
    if path.name == "plan.json":
        return "planning", path.parent, path.parent / REPORT_NAME
    if path.suffix.lower() == ".csv":
        from ..io.estimate_csv import looks_like_estimate

        if looks_like_estimate(path):
            return "estimation", path, path.parent / REPORT_NAME
        raise BadInputError(f"{path}: not an estimate CSV (its header lacks the columns t, 1_x, 1_qw, "
                            "1_roll_deg, 1_pos_std_mm of CONTRACTS §4)")
    raise BadInputError(f"{path}: neither a plan folder nor an estimate CSV")


def run(args) -> int:
    kind, source, out = classify(args.target)
    if kind == "loop":
        from ..report.loop_report import loop_report_html

        page = loop_report_html(source)
    elif kind == "planning":
        from ..report.planning_report import planning_report_html

        page = planning_report_html(source)
    else:
        from ..report.estimation_report import estimation_report_html

        page = estimation_report_html(source)
    write_text(out, page)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)", file=sys.stderr)
    return 0
