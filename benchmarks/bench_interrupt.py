"""How quickly Ctrl-C ends ``needlenav plan --workers 2`` (issue 17): SIGINT to exit, workers left.

    python benchmarks/bench_interrupt.py              # 5 runs
    python benchmarks/bench_interrupt.py --runs 3 --after 2 --max-entries 60

Each run starts the demo plan ``needlenav plan --scene mni --entry -41,8,62 --target -13,14,9
--workers 2 --out DIR`` in its own process group, waits until its two worker processes
exist, waits ``--after`` seconds more (the workers are then inside entry points), and sends
SIGINT to the group — what a terminal does on Ctrl-C. ``--after`` must be shorter than the
plan: a run whose plan had already finished (exit 0, outputs written) is reported as not
interrupted and left out of the times; ``--max-entries`` lengthens the plan. It then
measures the time until the parent has exited and checks the exit status (130), that
nothing was written under DIR, and whether any worker process outlived the parent (running
or unreaped: its pid still there with the same start time). Prints one line per run and
the median and maximum time. The built-in scene is cached in ~/.cache/needlenav after the
first run (the first run builds it: minutes). Linux only (/proc). Times depend on the
machine's load: the line prints the load average.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

COMMAND = ["plan", "--scene", "mni", "--entry", "-41,8,62", "--target", "-13,14,9", "--workers", "2",
           "--entry-radius", "10"]


def _start_time(pid: int) -> float | None:
    """The process's creation time (tells it from a later process given the same pid); None when gone."""
    try:
        return psutil.Process(pid).create_time()
    except psutil.NoSuchProcess:
        return None


def _children(pid: int) -> list[int]:
    try:
        return [c.pid for c in psutil.Process(pid).children()]
    except psutil.NoSuchProcess:
        return []


def one_run(after_s: float, max_entries: int = 20, timeout_s: float = 600.0) -> dict:
    """One interrupted plan: {"seconds", "exit", "written", "left", "interrupted"}."""
    with tempfile.TemporaryDirectory() as tmp:
        out_dir = Path(tmp, "plan")
        cmd = [sys.executable, "-c", "import sys; from needlenav.cli import main; sys.exit(main())",
               *COMMAND, "--max-entries", str(max_entries), "--out", str(out_dir)]
        # SIGINT back to its default in the child: started from a background shell it would be ignored
        proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        try:
            deadline = time.monotonic() + timeout_s
            while len(_children(proc.pid)) < 2:
                if proc.poll() is not None:
                    raise RuntimeError(f"the plan ended (exit {proc.returncode}) before its workers started: "
                                       f"{proc.stderr.read().decode(errors='replace')}")
                if time.monotonic() > deadline:
                    raise RuntimeError(f"no workers after {timeout_s} s")
                time.sleep(0.02)
            time.sleep(after_s)
            workers = {pid: _start_time(pid) for pid in _children(proc.pid)}
            interrupted = proc.poll() is None
            t0 = time.monotonic()
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(timeout=120)
            seconds = time.monotonic() - t0
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
            proc.stderr.close()
        left = [pid for pid, started in workers.items() if started and _start_time(pid) == started]
        written = sorted(p.name for p in out_dir.iterdir()) if out_dir.exists() else []
        interrupted = interrupted and not (proc.returncode == 0 and written)
        return {"seconds": seconds, "exit": proc.returncode, "written": written, "left": left,
                "interrupted": interrupted}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5, help="interrupted plans (default 5)")
    parser.add_argument("--after", type=float, default=0.5,
                        help="seconds between the workers starting and SIGINT (default 0.5; the demo plan "
                             "takes about 2 s after its workers start on 2 cores)")
    parser.add_argument("--max-entries", type=int, default=20, help="entry points of the plan (default 20)")
    args = parser.parse_args(argv)
    runs = []
    for i in range(args.runs):
        r = one_run(args.after, args.max_entries)
        runs.append(r)
        what = "" if r["interrupted"] else " (NOT interrupted: the plan had finished; lower --after)"
        print(f"run {i + 1}: {r['seconds']:.3f} s from SIGINT to exit, exit status {r['exit']}, "
              f"written {r['written'] or 'nothing'}, workers left {r['left'] or 'none'}{what}", flush=True)
    hit = [r for r in runs if r["interrupted"]]
    left = sum(len(r["left"]) for r in runs)
    bad = [r for r in hit if r["exit"] != 130 or r["written"]]
    if not hit:
        print(f"no run was interrupted before its plan finished; lower --after (workers left: {left})")
        return 1
    times = [r["seconds"] for r in hit]
    print(f"SIGINT -> exit over {len(hit)} interrupted runs of {len(runs)}: median {statistics.median(times):.3f} s, "
          f"max {max(times):.3f} s; workers left: {left}; interrupted runs not exiting 130 with nothing "
          f"written: {len(bad)} (load average {os.getloadavg()[0]:.2f})")
    return 0 if left == 0 and not bad else 1


if __name__ == "__main__":
    sys.exit(main())
