"""Record needlenav's outputs through the command line, timing aside, to compare two trees.

    python tests/support/output_snapshot.py record DIR [--estimate-filter NAME=CLI_NAME ...]
    python tests/support/output_snapshot.py compare BEFORE_DIR AFTER_DIR

``record`` runs, with the ``needlenav`` on PATH:

- ``plan`` on the demo query L1 (built-in brain, seed 0, 2 workers);
- ``simulate`` + ``estimate`` (ekf, ukf, pf) for spbn p3 (sigma 0.28) and pbn4 planar-c and
  helix (sigma 0.14), and the same logs with 5-DoF sensor axes added (the true tip frames'
  x axes, so the 5-DoF path of every filter runs);
- ``bench estimation --quick`` and ``bench planning --quick --backend serial``;

and writes each output into ``DIR/raw/`` and a normalised copy into ``DIR/norm/``: timing
fields (CONTRACTS §3: ``timing_s``, ``seconds…``, ``steps_per_s``; bench planning's wall
times, time to the first path and Table 3.3 seconds, its trial count kept; the default
filter's prose, which quotes steps/s) dropped, OMPL rows and OMPL statistics entries
(wall-clock budgets, exempt) dropped, JSON re-dumped with sorted keys. ``compare`` diffs the
normalised trees byte for byte and exits 1 on any difference.

It imports nothing of needlenav, so it runs unchanged before and after a refactor. The
5-DoF estimate is run with ``--filter`` as given by ``--estimate-filter ekf=ekf-5dof`` when
the filter's command-line name changed.
"""

from __future__ import annotations

import argparse
import csv
import filecmp
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

TIMING_WORDS = ("timing", "seconds", "steps_per_s", "elapsed")


def _is_timing(name: str) -> bool:
    return any(w in name for w in TIMING_WORDS)


def _run(args: list[str], cwd: Path, ok=(0,)) -> None:
    print("+ needlenav " + " ".join(args), flush=True)
    proc = subprocess.run(["needlenav", *args], cwd=cwd, capture_output=True, text=True)
    if proc.returncode not in ok:
        sys.exit(f"needlenav {' '.join(args)} exited {proc.returncode}: {proc.stderr.strip()}")


def _strip_json(value):
    if isinstance(value, dict):
        return {k: _strip_json(v) for k, v in sorted(value.items()) if not _is_timing(k)}
    if isinstance(value, list):
        return [_strip_json(v) for v in value if not _is_ompl_entry(v)]
    return value


def _is_ompl_entry(value) -> bool:
    """A statistics entry comparing against an OMPL planner (wall-clock budgets: exempt)."""
    return isinstance(value, dict) and str(value.get("other", "")).startswith("ompl-")


def _strip_stats(stats: dict) -> dict:
    """bench planning's stats.json: wall times, time-to-first-path and Table 3.3 (seconds)
    are timing; Table 3.3's number of trials is not and is kept."""
    out = {k: v for k, v in stats.items() if k not in ("wall_time", "first_feasible", "table_3_3")}
    out["table_3_3_trials"] = (stats.get("table_3_3") or {}).get("trials")
    return out


def _normalise_csv(src: Path, dst: Path) -> None:
    with src.open(newline="") as f:
        rows = list(csv.reader(f))
    keep = [i for i, name in enumerate(rows[0]) if not _is_timing(name)]
    method = rows[0].index("method") if "method" in rows[0] else None
    with dst.open("w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        for r in rows:
            if method is not None and r is not rows[0] and r[method].startswith("ompl-"):
                continue
            w.writerow([r[i] for i in keep])


def _normalise_jsonl(src: Path, dst: Path) -> None:
    lines = []
    for line in src.read_text().splitlines():
        if not line.strip():
            continue
        obj = json.loads(line)
        if str(obj.get("method", "")).startswith("ompl-"):
            continue
        lines.append(json.dumps(_strip_json(obj), sort_keys=True))
    dst.write_text("\n".join(sorted(lines)) + "\n")


def _normalise_tree(raw: Path, norm: Path) -> None:
    for src in sorted(raw.rglob("*")):
        if not src.is_file():
            continue
        dst = norm / src.relative_to(raw)
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.suffix == ".csv":
            _normalise_csv(src, dst)
        elif src.suffix == ".jsonl":
            _normalise_jsonl(src, dst)
        elif src.suffix == ".json":
            data = json.loads(src.read_text())
            if src.name == "stats.json" and isinstance(data, dict):
                data = _strip_stats(data)
            if src.name == "comparison.json" and isinstance(data, dict):
                for d in (data.get("default") or {}).values():
                    d.pop("reason", None)  # prose that quotes the measured steps/s
            data = _strip_json(data)
            if src.name == "summary.json" and isinstance(data, dict):
                data = {k: v for k, v in data.items() if not k.startswith("ompl-")}
            dst.write_text(json.dumps(data, sort_keys=True, indent=1) + "\n")
        elif src.suffix in (".toml", ".npz"):
            shutil.copyfile(src, dst)
        # report.md, figures and HTML carry times or renderer bytes: not compared


def _quat_x_axis(qw, qx, qy, qz):
    """First column of the rotation matrix of the unit quaternion (w, x, y, z)."""
    return (1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy + qw * qz), 2 * (qx * qz - qw * qy))


def _add_axes(log: Path, truth: Path, out: Path) -> None:
    """``log`` with ``s{i}_ux..`` columns: the true tip frame x axis of segment i."""
    with log.open(newline="") as f:
        lrows = list(csv.reader(f))
    with truth.open(newline="") as f:
        trows = list(csv.DictReader(f))
    n = sum(1 for c in lrows[0] if c.endswith("_x") and c.startswith("s"))
    header = lrows[0] + [f"s{i}_u{a}" for i in range(1, n + 1) for a in "xyz"]
    out_rows = [header]
    for row, t in zip(lrows[1:], trows):
        extra = []
        for i in range(1, n + 1):
            q = [float(t[f"true_{i}_q{c}"]) for c in "wxyz"]
            axis = _quat_x_axis(*q)
            missing = row[lrows[0].index(f"s{i}_x")] == ""
            extra += ["" if missing else repr(a / math.sqrt(sum(v * v for v in axis))) for a in axis]
        out_rows.append(row + extra)
    with out.open("w", newline="") as f:
        csv.writer(f, lineterminator="\n").writerows(out_rows)


def record(out: Path, filter_names: dict[str, str]) -> None:
    raw = out / "raw"
    raw.mkdir(parents=True, exist_ok=False)
    _run(["plan", "--scene", "mni", "--entry", "-41,8,62", "--target", "-13,14,9",
          "--seed", "0", "--workers", "2", "--out", "plan_L1"], raw)
    for model, profile, sigma in (("spbn", "p3", "0.28"), ("pbn4", "planar-c", "0.14"),
                                  ("pbn4", "helix", "0.14")):
        sim = f"sim_{model}_{profile}"
        _run(["simulate", "--model", model, "--profile", profile, "--sigma", sigma,
              "--seed", "3", "--out", sim], raw)
        _add_axes(raw / sim / "log.csv", raw / sim / "truth.csv", raw / sim / "log5.csv")
        for filt in ("ekf", "ukf", "pf"):
            _run(["estimate", "--params", f"{sim}/params.toml", "--log", f"{sim}/log.csv",
                  "--filter", filt, "--seed", "1", "--out", f"{sim}/est_{filt}.csv"], raw)
            _run(["estimate", "--params", f"{sim}/params.toml", "--log", f"{sim}/log5.csv",
                  "--filter", filter_names.get(filt, filt), "--seed", "1",
                  "--out", f"{sim}/est5_{filt}.csv"], raw)
    _run(["bench", "estimation", "--out", "bench_estimation", "--quick"], raw)
    _run(["bench", "planning", "--out", "bench_planning", "--quick", "--backend", "serial"], raw)
    _normalise_tree(raw, out / "norm")


def compare(before: Path, after: Path) -> int:
    for tree in (before, after):  # normalise again from the raw outputs (the rules may have grown)
        if (tree / "raw").is_dir():
            shutil.rmtree(tree / "norm", ignore_errors=True)
            _normalise_tree(tree / "raw", tree / "norm")
    a, b = before / "norm", after / "norm"
    names = sorted({p.relative_to(a) for p in a.rglob("*") if p.is_file()}
                   | {p.relative_to(b) for p in b.rglob("*") if p.is_file()})
    bad = 0
    for name in names:
        pa, pb = a / name, b / name
        if not pa.exists() or not pb.exists():
            print(f"only in {'after' if pb.exists() else 'before'}: {name}")
            bad += 1
        elif not filecmp.cmp(pa, pb, shallow=False):
            print(f"differs: {name}")
            bad += 1
    print(f"{len(names) - bad} of {len(names)} files identical")
    return 1 if bad else 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("out", type=Path)
    r.add_argument("--estimate-filter", action="append", default=[], metavar="NAME=CLI_NAME",
                   help="the --filter name to use for the 5-DoF logs")
    c = sub.add_parser("compare")
    c.add_argument("before", type=Path)
    c.add_argument("after", type=Path)
    args = p.parse_args(argv)
    if args.cmd == "record":
        record(args.out, dict(s.split("=", 1) for s in args.estimate_filter))
        return 0
    return compare(args.before, args.after)


if __name__ == "__main__":
    sys.exit(main())
