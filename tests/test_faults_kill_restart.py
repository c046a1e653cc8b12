"""Faults mid-run: a benchmark or a plan killed at a random moment, restarted; a worker that dies.

- ``bench planning`` (a tiny one on a synthetic scene, run by a real ``python`` subprocess)
  is SIGKILLed twice at random moments (seeded: after a random number of finished jobs
  plus a random delay) and then run to the end. No finished result is lost — the job
  log's complete lines before each kill are still there, byte for byte, at the end and
  were not run again — no output file is ever half-written under its own name, and the
  final outputs equal an uninterrupted run's, timing columns aside (CONTRACTS §3, §5).
- a job log whose last line was torn by a kill mid-write resumes without losing the
  record written after it.
- ``needlenav plan`` killed at a random moment leaves either no ``--out`` folder or a
  complete one; a rerun completes.
- a worker process that dies while planning is reported with the entry point it was
  planning (``WorkerDiedError``; through the CLI one line, exit 1, nothing written).
"""

from __future__ import annotations

import csv
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_bad_input_matrix import write_good_scene

KILL_SEED = 20261214
METHODS = ("ellipsoidal", "ksv")  # ellipsoidal jobs take ~1 s: kills land mid-run
QUERIES = [
    {"name": "top", "entry": [0.0, 0.0, 27.0], "entry_radius_mm": 6.0, "target": [-4.0, 2.0, -4.0]},
    {"name": "side", "entry": [0.0, 27.0, 0.0], "entry_radius_mm": 6.0, "target": [3.0, -6.0, 2.0]},
]
MAX_ENTRIES = 4  # 16 jobs: room for two kills even when jobs finish fast

BENCH_SCRIPT = """
import json, sys
from needlenav.bench.planning import run_planning_bench
c = json.loads(sys.argv[1])
run_planning_bench(c["out"], quick=True, backend=c["backend"], workers=c["workers"], methods=tuple(c["methods"]),
                   scene=c["scene"], query_list=tuple(c["queries"]), queries=len(c["queries"]),
                   max_entries=c["max_entries"])
"""


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return write_good_scene(tmp_path_factory.mktemp("faults") / "scene")


def _bench_config(scene, out: Path, backend="serial", workers=None) -> dict:
    return {"out": str(out), "backend": backend, "workers": workers, "methods": list(METHODS),
            "scene": {"obstacles": str(scene["obstacles"]), "brain": str(scene["brain"])},
            "queries": QUERIES, "max_entries": MAX_ENTRIES}


def _start_bench(cfg: dict) -> subprocess.Popen:
    # its own session, so the kill takes any worker processes with it
    return subprocess.Popen([sys.executable, "-c", BENCH_SCRIPT, json.dumps(cfg)], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _complete_lines(path: Path) -> list[str]:
    if not path.exists():
        return []
    text = path.read_text(encoding="utf-8")
    return text.split("\n")[:-1]  # what follows the last newline is a line being written


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait(timeout=60)


def _strip_seconds(obj):
    if isinstance(obj, dict):
        return {k: _strip_seconds(v) for k, v in obj.items() if k != "seconds" and not k.startswith("seconds_")}
    if isinstance(obj, list):
        return [_strip_seconds(v) for v in obj]
    return obj


def results_without_timing(path: Path) -> list[dict]:
    rows = list(csv.DictReader(io.StringIO(path.read_text())))
    return [{k: v for k, v in r.items() if not k.startswith("seconds_")} for r in rows]


def assert_outputs_whole(out: Path) -> None:
    """Every output present under its own name is complete (parses in full)."""
    for p in out.iterdir():
        if p.name.startswith("."):
            continue  # a writer's temporary file: never read, renamed only when complete
        if p.suffix == ".json":
            json.loads(p.read_text())
        elif p.suffix == ".csv":
            rows = list(csv.reader(io.StringIO(p.read_text())))
            assert rows and all(len(r) == len(rows[0]) for r in rows), p
        elif p.suffix == ".png":
            assert p.read_bytes().endswith(b"IEND\xaeB`\x82"), p
        elif p.suffix == ".md":
            assert p.read_text().strip(), p


@pytest.fixture(scope="module")
def reference(scene, tmp_path_factory):
    """An uninterrupted run (a subprocess too, like the killed ones)."""
    out = tmp_path_factory.mktemp("reference") / "bench"
    proc = _start_bench(_bench_config(scene, out))
    assert proc.wait(timeout=900) == 0, proc.stderr.read()
    return out


def test_bench_killed_twice_at_random_moments_resumes_without_losing_a_finished_result(scene, reference, tmp_path):
    rng = np.random.default_rng(KILL_SEED)
    n_jobs = len(_complete_lines(reference / "jobs.jsonl"))
    assert n_jobs == len(METHODS) * len(QUERIES) * MAX_ENTRIES
    out = tmp_path / "bench"
    cfg = _bench_config(scene, out)
    kept: list[str] = []  # complete log lines at each kill: finished results
    at_kill: list[int] = []
    kills = 0
    # kill 1 after k1 in [1, n/3] finished jobs, kill 2 after a random number of the jobs
    # still to do, each plus a random delay. On an idle machine several jobs can finish
    # between the poll and the kill, so the second target is drawn from what is left.
    targets = [int(rng.integers(1, n_jobs // 3 + 1))]
    while targets:
        wait_for = max(targets.pop(), len(kept) + 1)
        delay = float(rng.uniform(0.0, 0.05))  # jobs take ~0.05-1 s here: the kill lands mid-job or mid-write
        proc = _start_bench(cfg)
        deadline = time.monotonic() + 600
        while proc.poll() is None and len(_complete_lines(out / "jobs.jsonl")) < wait_for:
            assert time.monotonic() < deadline, "the benchmark made no progress"
            time.sleep(0.005)
        time.sleep(delay)
        if proc.poll() is None:
            _kill_group(proc)
            kills += 1
        lines = _complete_lines(out / "jobs.jsonl")
        assert lines[: len(kept)] == kept, "a finished result was lost or changed by the restart"
        for line in lines:
            json.loads(line)  # every complete line is a whole record
        kept = lines
        at_kill.append(len(kept))
        assert_outputs_whole(out)
        if kills == 1 and len(at_kill) == 1 and len(kept) + 1 < n_jobs:
            targets.append(int(rng.integers(len(kept) + 1, n_jobs)))
    assert kills >= 1, at_kill  # at least one kill landed while the benchmark was running
    proc = _start_bench(cfg)
    assert proc.wait(timeout=900) == 0, proc.stderr.read()
    final = _complete_lines(out / "jobs.jsonl")
    assert final[: len(kept)] == kept  # finished results kept, not re-run
    keys = [json.loads(line)["key"] for line in final]
    assert len(keys) == len(set(keys)) == n_jobs  # nothing run twice, nothing missing
    history = json.loads((out / "wall_times.json").read_text())
    assert history[-1]["jobs_run"] == n_jobs - len(kept)
    assert_outputs_whole(out)
    assert results_without_timing(out / "results.csv") == results_without_timing(reference / "results.csv")
    for name in ("summary.json",):
        assert _strip_seconds(json.loads((out / name).read_text())) == \
            _strip_seconds(json.loads((reference / name).read_text()))
    print(f"\nkill/restart: {n_jobs} jobs, killed after {at_kill} finished jobs, all kept and not re-run")


def test_a_torn_last_log_line_loses_no_record_written_after_it(scene, reference, tmp_path):
    out = tmp_path / "bench"
    out.mkdir()
    lines = _complete_lines(reference / "jobs.jsonl")
    (out / "bench_config.json").write_text((reference / "bench_config.json").read_text())
    # two finished jobs, then a kill in the middle of writing the third
    (out / "jobs.jsonl").write_text(lines[0] + "\n" + lines[1] + "\n" + lines[2][: len(lines[2]) // 2])
    from needlenav.bench.planning import run_planning_bench
    from needlenav.bench.runlog import RunLog

    cfg = _bench_config(scene, out)
    run_planning_bench(out, quick=True, backend="serial", methods=METHODS, scene=cfg["scene"],
                       query_list=tuple(QUERIES), queries=len(QUERIES), max_entries=MAX_ENTRIES)
    text = (out / "jobs.jsonl").read_text()
    records = [json.loads(line) for line in text.splitlines() if line.strip()]  # every line whole
    assert len({r["key"] for r in records}) == len(lines) == len(records)
    assert len(RunLog(out / "jobs.jsonl").read()) == len(lines)
    assert results_without_timing(out / "results.csv") == results_without_timing(reference / "results.csv")


PLAN_ARGS = ["--entry", "0,0,27", "--target", "-4,2,-4", "--entry-radius", "8", "--max-entries", "6",
             "--workers", "2"]


def test_plan_killed_at_a_random_moment_leaves_no_or_a_complete_out_folder(scene, tmp_path):
    rng = np.random.default_rng(KILL_SEED + 1)
    cmd = [sys.executable, "-c", "import sys; from needlenav.cli import main; sys.exit(main())", "plan",
           "--obstacles", str(scene["obstacles"]), "--brain", str(scene["brain"]), *PLAN_ARGS]
    expected = ["best_path.mrk.json", "candidates.mrk.json", "entry_target.mrk.json", "plan.json"]

    def check(out: Path) -> None:
        assert sorted(p.name for p in out.iterdir()) == expected
        for p in out.iterdir():
            json.loads(p.read_text())

    # a whole run, to learn how long one takes on this machine now
    t0 = time.monotonic()
    whole = subprocess.run(cmd + ["--out", str(tmp_path / "whole")], capture_output=True, text=True, timeout=600)
    duration = time.monotonic() - t0
    assert whole.returncode in (0, 3), whole.stderr
    check(tmp_path / "whole")
    # killed at a random moment of a run
    out = tmp_path / "killed"
    proc = subprocess.Popen(cmd + ["--out", str(out)], start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        proc.wait(timeout=float(rng.uniform(0.3, 0.95)) * duration)
    except subprocess.TimeoutExpired:
        pass
    finished = proc.poll() is not None
    _kill_group(proc)
    if out.exists():
        check(out)
    outcome = "finished" if finished else ("killed, complete" if out.exists() else "killed, nothing written")
    # a rerun on the same folder completes
    rerun = subprocess.run(cmd + ["--out", str(out)], capture_output=True, text=True, timeout=600)
    assert rerun.returncode in (0, 3), rerun.stderr
    check(out)
    print(f"\nplan kill: {outcome}")


# ---------------------------------------------------------------- a worker that dies


class DyingPlanner:
    """Plans straight lines, but kills its own process on the entry point VICTIM."""

    name = "dying"
    curvature_bounded = False
    VICTIM: tuple | None = None

    def plan(self, problem, rng):
        from needlenav.planning.problem import PathResult

        if self.VICTIM is not None and np.allclose(problem.entry, self.VICTIM):
            os.kill(os.getpid(), signal.SIGKILL)
        time.sleep(0.2)  # so that the other worker is busy too
        n = int(np.ceil(np.linalg.norm(problem.target - problem.entry) / 0.4)) + 1
        return PathResult(points=problem.entry + np.linspace(0, 1, n)[:, None] * (problem.target - problem.entry))


@pytest.fixture
def dying(monkeypatch, scene):
    from needlenav.planning import registry
    from needlenav.planning.problem import NeedleSpec
    from needlenav.scene.entry import entry_points
    from needlenav.scene.loading import load_scene

    monkeypatch.setitem(registry.PLANNER_TABLE, "dying", (__name__, "DyingPlanner", None))
    sc = load_scene(obstacles=scene["obstacles"], brain=scene["brain"])
    eps = entry_points(sc, np.array([0.0, 0.0, 27.0]), 8.0, 6, NeedleSpec().radius_mm, rng=0)
    victim = 3
    monkeypatch.setattr(DyingPlanner, "VICTIM", tuple(eps[victim]))
    return sc, eps, victim


def test_a_worker_that_dies_is_reported_with_the_entry_point_it_was_planning(dying):
    from needlenav.planning.pipeline import WorkerDiedError, plan_entry_area

    sc, eps, victim = dying
    with pytest.raises(WorkerDiedError) as info:
        plan_entry_area(sc, (0, 0, 27), (-4, 2, -4), entry_radius_mm=8.0, max_entries=6, planner="dying", workers=2)
    err = info.value
    assert victim in err.entry_indices
    assert np.allclose(err.entries[list(err.entry_indices).index(victim)], eps[victim])
    shown = ", ".join(f"{float(v):g}" for v in eps[victim])
    assert f"{victim} at ({shown})" in str(err) and "died" in str(err)
    assert err.entry_indices == (victim,) and "signal 9" in str(err)  # the dead one told from the others


def test_a_dying_worker_through_the_cli_is_one_line_exit_1_and_nothing_written(dying, tmp_path, capsys):
    from needlenav.cli import main

    sc, eps, victim = dying
    out = tmp_path / "plan"
    status = main(["plan", "--obstacles", sc.source, "--brain", sc.brain_source, *PLAN_ARGS,
                   "--planner", "dying", "--out", str(out)])
    err = capsys.readouterr().err
    assert status == 1
    assert err.count("\n") == 1 and "Traceback" not in err
    assert f"entry point {victim} at (" in err
    assert not out.exists() and list(tmp_path.iterdir()) == []
