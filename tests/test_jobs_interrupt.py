"""Ctrl-C while jobs run in worker processes ends everything at once (issue 17).

Each test starts a program in its own process group, waits until its workers are running,
then sends SIGINT to the whole group — as a terminal's Ctrl-C does — and checks that the
parent exits quickly (well within the jobs' run time; the time itself is measured by
benchmarks/bench_interrupt.py), with the expected exit status, nothing written, and that
no worker process is left (running, or a zombie nobody reaped). Linux only (/proc).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import psutil
import pytest

pytestmark = pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs /proc")

EXIT_LIMIT_S = 5.0  # generous for a loaded machine; the jobs themselves would take 30 s

SCRIPT = textwrap.dedent("""
    import os, sys, time
    from pathlib import Path

    from needlenav.jobs.runner import WorkerPool, run_jobs

    def slow(job):
        index, marks = job
        Path(marks, f"{os.getpid()}.{index}").write_text("")  # "this worker is running"
        end = time.monotonic() + 30
        while time.monotonic() < end:
            time.sleep(0.01)
        return index

    if __name__ == "__main__":
        mode, method, marks = sys.argv[1:]
        jobs = [(i, marks) for i in range(8)]
        try:
            if mode == "run_jobs":
                for _ in run_jobs(slow, jobs, backend="process", workers=2, start_method=method):
                    pass
            else:
                with WorkerPool(2, start_method=method) as pool:
                    for _ in pool.run(slow, jobs):
                        pass
        except KeyboardInterrupt:
            print("KeyboardInterrupt", flush=True)
            sys.exit(130)
        sys.exit(0)
""")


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


def _default_sigint() -> None:
    """In the child before exec: SIGINT back to its default, so that Python turns it into
    KeyboardInterrupt — a process started in the background by a non-interactive shell (as a
    CI runner may start the tests) inherits SIGINT ignored, and would never see the key press."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _wait_for(condition, timeout_s: float, what: str, proc: subprocess.Popen):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the program ended (exit {proc.returncode}) before {what}:\n{out}\n{err}")
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(10)
    pytest.fail(f"timed out after {timeout_s} s waiting for {what}")


def _interrupt(proc: subprocess.Popen, workers: dict[int, str]) -> tuple[float, str, str]:
    """SIGINT to the program's group; (seconds until the parent exited, stdout, stderr)."""
    t0 = time.monotonic()
    os.killpg(proc.pid, signal.SIGINT)
    try:
        out, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=10)
        pytest.fail("the program did not end within 60 s of SIGINT")
    elapsed = time.monotonic() - t0
    left = [pid for pid, started in workers.items() if _start_time(pid) == started]
    assert not left, f"worker processes {left} outlived the parent (running or unreaped)"
    return elapsed, out, err


@pytest.mark.parametrize("mode, method", [("run_jobs", "fork"), ("run_jobs", "spawn"), ("pool", "fork")])
def test_sigint_to_the_group_ends_the_parent_and_every_worker_at_once(tmp_path, mode, method):
    script = tmp_path / "slow_jobs.py"
    script.write_text(SCRIPT)
    marks = tmp_path / "marks"
    marks.mkdir()
    proc = subprocess.Popen([sys.executable, str(script), mode, method, str(marks)], start_new_session=True,
                            preexec_fn=_default_sigint,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    running = _wait_for(lambda: len(list(marks.iterdir())) >= 2 and list(marks.iterdir()), 60,
                        "two jobs to start", proc)
    workers = {int(p.name.split(".")[0]): _start_time(int(p.name.split(".")[0])) for p in running}
    assert len(workers) == 2 and all(workers.values())
    elapsed, out, err = _interrupt(proc, workers)
    assert proc.returncode == 130 and "KeyboardInterrupt" in out, (proc.returncode, out, err)
    assert elapsed < EXIT_LIMIT_S, f"the parent took {elapsed:.2f} s to exit after SIGINT"
    assert "Traceback" not in err, f"a worker reacted to SIGINT itself:\n{err}"
    assert len(list(marks.iterdir())) == 2  # no queued job started after the interrupt


@pytest.mark.slow
def test_ctrl_c_during_needlenav_plan_exits_130_quickly_with_nothing_written(tmp_path):
    out_dir = tmp_path / "plan"
    cmd = [sys.executable, "-c", "import sys; from needlenav.cli import main; sys.exit(main())",
           "plan", "--scene", "mni", "--entry", "-41,8,62", "--target", "-13,14,9", "--workers", "2",
           "--out", str(out_dir)]
    proc = subprocess.Popen(cmd, start_new_session=True, preexec_fn=_default_sigint, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE,
                            text=True)
    # the scene loads (cached after the first run; built in minutes before) before the workers fork
    pids = _wait_for(lambda: len(_children(proc.pid)) >= 2 and _children(proc.pid), 600,
                     "the two workers to start", proc)
    time.sleep(0.3)  # into the first entry points (the whole plan takes ~2 s once its workers run)
    workers = {pid: _start_time(pid) for pid in pids}
    elapsed, out, err = _interrupt(proc, {pid: t for pid, t in workers.items() if t})
    assert proc.returncode == 130, (proc.returncode, out, err)
    assert "interrupted" in err and "Traceback" not in err, err
    assert elapsed < EXIT_LIMIT_S, f"needlenav plan took {elapsed:.2f} s to exit after SIGINT"
    assert not out_dir.exists() or not any(out_dir.iterdir()), sorted(out_dir.iterdir())
    assert not list(tmp_path.glob(".*")), "a staging folder was left behind"
