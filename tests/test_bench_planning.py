"""`needlenav bench planning`: statistics, backends (Dask == process), resume, outputs, CLI errors."""

import csv
import json
import shutil

import nibabel as nib
import numpy as np
import pytest

from needlenav.bench import stats
from needlenav.bench.planning import run_planning_bench
from needlenav.bench.planning.tables import CSV_HEAD
from needlenav.cli import main
from needlenav.errors import BadInputError
from needlenav.jobs.runner import run_jobs

# ---------------------------------------------------------------- statistics


def test_friedman_detects_a_consistent_difference_and_drops_incomplete_blocks():
    rng = np.random.default_rng(0)
    base = rng.normal(size=12)
    values = {"a": dict(enumerate(base)), "b": dict(enumerate(base + 1.0)), "c": dict(enumerate(base + 2.0))}
    values["c"][3] = None  # a failed path: block 3 is dropped
    res = stats.friedman(values, ["a", "b", "c"])
    assert res.n == 11 and res.p < 1e-3
    same = {m: dict(enumerate(base)) for m in "abc"}
    assert stats.friedman(same, ["a", "b", "c"]).p == 1.0
    with pytest.raises(ValueError):
        stats.friedman(values, ["a", "b"])


def test_wilcoxon_posthoc_applies_bonferroni_and_handles_ties():
    x = np.arange(10.0)
    values = {"ref": dict(enumerate(x)), "worse": dict(enumerate(x + np.linspace(1, 2, 10))),
              "same": dict(enumerate(x))}
    pairs = {p.other: p for p in stats.posthoc_wilcoxon(values, "ref", ["worse", "same"])}
    raw = stats.wilcoxon_pair(x, x + np.linspace(1, 2, 10))[1]
    assert pairs["worse"].p == pytest.approx(raw) and pairs["worse"].p_bonferroni == pytest.approx(min(1, 2 * raw))
    assert pairs["worse"].median_reference < pairs["worse"].median_other
    assert pairs["same"].p == 1.0  # all differences zero
    assert np.isnan(stats.wilcoxon_pair(np.array([1.0]), np.array([2.0]))[1])


# ---------------------------------------------------------------- backends


def seeded_job(job):
    rng = np.random.default_rng(np.random.SeedSequence(job))
    return float(rng.normal())


def test_backends_give_the_same_results_for_the_same_seeds():
    jobs = [[7, i] for i in range(6)]
    serial = dict((tuple(j), r) for j, r in run_jobs(seeded_job, jobs, "serial"))
    process = dict((tuple(j), r) for j, r in run_jobs(seeded_job, jobs, "process", workers=2))
    assert serial == process
    with pytest.raises(BadInputError):
        list(run_jobs(seeded_job, jobs, "threads"))
    with pytest.raises(BadInputError):
        list(run_jobs(seeded_job, jobs, "process", scheduler="tcp://127.0.0.1:1"))


# ---------------------------------------------------------------- the benchmark on a small scene


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    """A 40 mm cube (1 mm voxels) with a sphere beside the straight path and a far wall."""
    folder = tmp_path_factory.mktemp("bench_scene")
    n = 40
    affine = np.diag([1.0, 1.0, 1.0, 1.0])
    affine[:3, 3] = -(n - 1) / 2.0
    world = np.indices((n, n, n)).reshape(3, -1).T + affine[:3, 3]
    occ = np.zeros(len(world), dtype=np.int16)
    occ[np.linalg.norm(world - [0, 5, 0], axis=1) < 3] = 1
    occ[world[:, 0] > 19] = 2
    path = folder / "obstacles_label.nii.gz"
    nib.save(nib.Nifti1Image(occ.reshape(n, n, n), affine), str(path))
    queries = ({"name": "A", "entry": [-19.5, 0.0, 0.0], "entry_radius_mm": 4.0, "target": [14.0, 0.5, 0.0]},
               {"name": "B", "entry": [-19.5, 3.0, -3.0], "entry_radius_mm": 4.0, "target": [13.0, 1.0, -2.0]})
    return {"scene": {"obstacles": str(path), "brain": None}, "query_list": queries}


def _rows_without_seconds(folder):
    with open(folder / "results.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    keep = [i for i, name in enumerate(rows[0]) if not name.startswith("seconds_")]
    return [[r[i] for i in keep] for r in rows]


def test_dask_localcluster_gives_the_same_results_as_process(small_scene, tmp_path):
    pytest.importorskip("dask.distributed")
    opts = dict(methods=("rg-rrt", "astar"), max_entries=2, queries=1, **small_scene)
    run_planning_bench(tmp_path / "process", quick=True, backend="process", workers=1, **opts)
    run_planning_bench(tmp_path / "dask", quick=True, backend="dask", workers=1, **opts)
    a, b = _rows_without_seconds(tmp_path / "process"), _rows_without_seconds(tmp_path / "dask")
    assert len(a) == 1 + 2 * 2
    assert sorted(a) == sorted(b)
    assert any(r[6] == "true" for r in a[1:])


def test_a_killed_run_resumes_without_losing_or_repeating_jobs(small_scene, tmp_path):
    opts = dict(methods=("rg-rrt", "astar"), max_entries=2, **small_scene)
    ref = tmp_path / "ref"
    run_planning_bench(ref, quick=True, backend="serial", **opts)
    lines = (ref / "jobs.jsonl").read_text().splitlines()
    assert len(lines) == 8
    killed = tmp_path / "killed"
    killed.mkdir()
    shutil.copy(ref / "bench_config.json", killed / "bench_config.json")
    # three finished jobs, then the torn line a kill leaves behind
    (killed / "jobs.jsonl").write_text("\n".join(lines[:3]) + "\n" + lines[3][: len(lines[3]) // 2])
    run_planning_bench(killed, quick=True, backend="serial", **opts)
    history = json.loads((killed / "wall_times.json").read_text())
    assert history[-1]["jobs_run"] == 5 and history[-1]["jobs_total"] == 8
    assert sorted(_rows_without_seconds(killed)) == sorted(_rows_without_seconds(ref))
    # a finished run restarted runs nothing
    run_planning_bench(killed, quick=True, backend="serial", **opts)
    assert json.loads((killed / "wall_times.json").read_text())[-1]["jobs_run"] == 0
    with pytest.raises(BadInputError, match="other settings"):
        run_planning_bench(killed, quick=True, backend="serial", **dict(opts, max_entries=1))


def test_full_run_writes_the_contract_files_and_the_thesis_tables(small_scene, tmp_path):
    out = tmp_path / "full"
    summary = run_planning_bench(out, quick=False, backend="process", workers=2,
                                 methods=("ksv", "ksv-thesis", "ellipsoidal", "rg-rrt", "astar"), max_entries=1,
                                 queries=1, ksv_repetitions=2, **small_scene)
    with open(out / "results.csv", newline="") as fh:
        header = next(csv.reader(fh))
    assert tuple(header[: len(CSV_HEAD)]) == CSV_HEAD
    assert all(h.startswith("seconds_") for h in header[len(CSV_HEAD):]) and "seconds_total" in header
    data = json.loads((out / "summary.json").read_text())
    assert set(data) == {"ksv", "ksv-thesis", "ellipsoidal", "rg-rrt", "astar"} == set(summary)
    for m in data.values():
        assert {"median", "q25", "q75", "failure_rate", "failure_rate_pooled", "seconds"} <= set(m)
    assert data["astar"]["median"]["cost"] is None and data["astar"]["median"]["k_max_per_mm"] is None
    report = (out / "report.md").read_text()
    for text in ("Fig. 3.7", "Table 3.2", "Table 3.3", "1.19", "33.7 %", "96.75", "Friedman", "KSV vs A*",
                 "| ksv-thesis — thesis |", "not judged", "Which attempt of `ksv`", "paired F_cost difference"):
        assert text in report
    assert "Left to the full run" not in report  # Table 3.2 was run
    st = json.loads((out / "stats.json").read_text())
    assert st["table_3_2"]["repetitions"] == 2
    assert (out / "fig_3_7.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------- command line


def test_cli_bad_bench_arguments_exit_2_and_write_nothing(tmp_path, capsys):
    out = tmp_path / "nothing"
    assert main(["bench", "planning", "--out", str(out), "--scheduler", "tcp://x:1"]) == 2
    assert main(["bench", "planning", "--out", str(out), "--workers", "0"]) == 2
    assert main(["bench", "planning", "--out", str(out), "--backend", "threads"]) == 2
    assert main(["bench", "planning", "--out", str(out), "--max-entries", "0"]) == 2
    assert main(["bench", "planning", "--out", str(out), "--ompl-budget", "-1"]) == 2
    err = capsys.readouterr().err
    assert "--scheduler is only used with --backend dask" in err
    assert not out.exists()


def test_table_3_3_counts_a_failed_centre_run_with_its_measured_total():
    """Table 3.3 (raw-path seconds, KSV vs ellipsoidal, per area centre): a success counts with
    its planner's ``raw_paths`` stage, a failure (a planner reports no stage times then) with
    the total the bench measured around its call, for both methods alike."""
    from needlenav.bench.planning.tables import _table_3_3, raw_path_seconds

    def rec(method, query, success, seconds):
        return {"kind": "grid", "method": method, "query": query, "entry_index": 0, "success": success,
                "seconds": seconds}

    ok = rec("ksv", "A", True, {"raw_paths": 0.2, "total": 0.9})
    failed = rec("ellipsoidal", "A", False, {"total": 1.5})
    assert raw_path_seconds(ok) == 0.2 and raw_path_seconds(failed) == 1.5
    assert raw_path_seconds(rec("astar", "A", True, {"total": 0.4})) is None  # no raw-path stage
    records = [ok, failed, rec("ksv", "B", False, {"total": 3.0}), rec("ellipsoidal", "B", True,
               {"raw_paths": 0.5, "total": 0.6}), rec("ksv", "C", True, {"raw_paths": 0.1, "total": 0.2})]
    table = _table_3_3(records)
    assert table["trials"] == 2  # A and B (C has no ellipsoidal run)
    assert table["ellipsoidal"][1] == 1.0 and table["ksv"][1] == 1.6  # medians of (1.5, 0.5), (0.2, 3.0)
