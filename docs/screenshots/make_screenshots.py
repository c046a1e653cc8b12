"""Make the README's report screenshots and measure report.html: size and time to open.

    python docs/screenshots/make_screenshots.py PLAN_DIR EST_CSV [--repeat 3]

Runs ``needlenav report`` on both, opens each report.html in a fresh headless Chromium
with the network cut (DevTools offline emulation plus a dead proxy; see
tests/support/browser.py) and writes into this folder:

- planning_report.png, planning_report_3d.png (the 3D view alone),
- estimation_report.png, estimation_report_3d.png,

then prints, per report: file size, seconds to generate, seconds from navigation until
every figure is drawn (median of ``--repeat`` fresh browsers), JavaScript errors and any
request that is not file: or data: (there must be none).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

from needlenav.cli import main as needlenav

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / "tests"))  # the browser driver is test tooling
from support.browser import find_chromium, open_page  # noqa: E402


def measure(target: Path, report: Path, name: str, selector: str, repeat: int) -> None:
    start = time.perf_counter()
    if needlenav(["report", str(target)]) != 0:
        raise SystemExit(f"needlenav report {target} failed")
    generate_s = time.perf_counter() - start
    times, errors, remote = [], set(), set()
    for k in range(repeat):
        run = open_page(report, element_selector=selector, full_page=(k == 0))
        if run.seconds_to_ready is None:
            raise SystemExit(f"{report}: never became ready; errors: {run.errors}")
        times.append(run.seconds_to_ready)
        errors.update(run.errors)
        remote.update(u for u in run.requests if not u.startswith(("file:", "data:")))
        if k == 0:
            (HERE / f"{name}.png").write_bytes(run.screenshot_png)
            (HERE / f"{name}_3d.png").write_bytes(run.element_png)
    size = report.stat().st_size
    print(f"{name}: {report} {size / 1e6:.2f} MB, generated in {generate_s:.1f} s, "
          f"open-to-drawn {statistics.median(times):.2f} s (median of {repeat}: "
          f"{', '.join(f'{t:.2f}' for t in times)}), JS errors {len(errors)}, non-local requests {len(remote)}")
    for e in sorted(errors):
        print("   error:", e)
    for u in sorted(remote):
        print("   request:", u)


def cli(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("plan_dir", type=Path)
    parser.add_argument("est_csv", type=Path)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    if find_chromium() is None:
        print("no Chromium on PATH (apt-get install chromium)", file=sys.stderr)
        return 1
    measure(args.plan_dir, args.plan_dir / "report.html", "planning_report", "#view3d", args.repeat)
    measure(args.est_csv, args.est_csv.parent / "report.html", "estimation_report", "#needle3d", args.repeat)
    return 0


if __name__ == "__main__":
    sys.exit(cli())
