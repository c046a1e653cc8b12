"""`needlenav bench loop` (CONTRACTS §5/§6): outputs, resume, settings guard, backends agree."""

from __future__ import annotations

import csv
import json

import pytest

from needlenav.bench.loop import COLUMNS, run_loop_bench
from needlenav.cli import main
from needlenav.errors import BadInputError

pytestmark = pytest.mark.slow

SMALL = dict(queries=(2,), tilts_deg=(12.0,), seeds=1, strategies=("open", "feedback", "replan"), presets=("nominal",))
TIMING = ("replan_ms_median", "replan_ms_p95", "replan_ms_max", "seconds_run")


def rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def bench_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "loop"
    run_loop_bench(out, quick=True, backend="serial", **SMALL)
    return out


def test_outputs(bench_dir):
    for name in ("results.csv", "summary.json", "report.md", "fig_loop.png", "jobs.jsonl", "plans"):
        assert (bench_dir / name).exists(), name
    r = rows(bench_dir / "results.csv")
    assert len(r) == 3 and list(r[0]) == list(COLUMNS)
    s = json.loads((bench_dir / "summary.json").read_text())
    cell = s["feedback"]["nominal"]
    assert set(cell) >= {"target_error_mm", "collision_rate", "replans_median", "replan_ms"}
    assert set(cell["target_error_mm"]) == {"median", "p95"} and set(cell["replan_ms"]) == {"median", "p95"}
    assert "| feedback | nominal |" in (bench_dir / "report.md").read_text()


def test_a_rerun_resumes_without_running_anything(bench_dir):
    before = (bench_dir / "jobs.jsonl").read_text()
    run_loop_bench(bench_dir, quick=True, backend="serial", **SMALL)
    assert (bench_dir / "jobs.jsonl").read_text() == before
    assert json.loads((bench_dir / "wall_times.json").read_text())[-1]["jobs_run"] == 0


def test_other_settings_on_the_same_folder_are_refused(bench_dir):
    with pytest.raises(BadInputError, match="other settings"):
        run_loop_bench(bench_dir, quick=True, backend="serial", **{**SMALL, "seeds": 2})


def test_two_process_workers_give_the_serial_results(bench_dir, tmp_path):
    out = tmp_path / "proc"
    run_loop_bench(out, quick=True, backend="process", workers=2, **SMALL)
    a, b = rows(bench_dir / "results.csv"), rows(out / "results.csv")
    strip = lambda rs: [{k: v for k, v in r.items() if k not in TIMING} for r in rs]  # noqa: E731
    assert strip(a) == strip(b)


def test_a_dask_cluster_gives_the_serial_results(bench_dir, tmp_path):
    pytest.importorskip("dask.distributed")
    out = tmp_path / "dask"
    run_loop_bench(out, quick=True, backend="dask", workers=1, **SMALL)
    a, b = rows(bench_dir / "results.csv"), rows(out / "results.csv")
    strip = lambda rs: [{k: v for k, v in r.items() if k not in TIMING} for r in rs]  # noqa: E731
    assert strip(a) == strip(b)


def test_bad_backend_is_one_line_exit_2(tmp_path, capsys):
    out = tmp_path / "x"
    assert main(["bench", "loop", "--out", str(out), "--quick", "--workers", "0"]) == 2
    assert "--workers" in capsys.readouterr().err and not out.exists()
