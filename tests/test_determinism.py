"""Same inputs and seed => the same outputs, timing fields aside (CONTRACTS §3), everywhere.

- ``needlenav plan``: two runs, and 1 vs 2 worker processes, give the same ``plan.json``
  (without its ``timing_s`` objects) and byte-identical Slicer markups — for the KSV
  planner and the ellipsoidal, RG-RRT and A* baselines, on a small synthetic scene where
  the path must bend around an obstacle; another seed gives another plan (so the
  comparison can fail).
- ``bench planning`` (a tiny one): the serial, process and Dask backends give the same
  ``results.csv`` (without the ``seconds_*`` columns) and ``summary.json`` (without
  ``seconds``).
- ``needlenav simulate`` (both needle models) and ``needlenav estimate`` (EKF, UKF and the
  seeded particle filter): the same bytes for the same seed.
The OMPL planners are exempt (wall-clock budgets; CONTRACTS §3) and not run here.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import pytest
from test_bad_input_matrix import write_good_scene

from needlenav.cli import main
from needlenav.io.plan_json import strip_timing

# from the side, through the obstacle ball at x = 10: the path must bend (k_max 0.1 allows it)
QUERY = ["--entry", "27,0,1", "--target", "-6,1,0", "--entry-radius", "5", "--max-entries", "2", "--kmax", "0.1"]
PLANNERS = ["ksv", "ellipsoidal", "rg-rrt", "astar"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return write_good_scene(tmp_path_factory.mktemp("determinism") / "scene")


def _plan(scene, out: Path, planner: str, seed: int = 0, workers: int = 1) -> dict:
    status = main(["plan", "--obstacles", str(scene["obstacles"]), "--brain", str(scene["brain"]), *QUERY,
                   "--planner", planner, "--seed", str(seed), "--workers", str(workers), "--out", str(out)])
    assert status in (0, 3)
    files = {p.name: p.read_text() for p in sorted(out.iterdir())}
    return {"plan": strip_timing(json.loads(files.pop("plan.json"))), "markups": files, "status": status}


@pytest.mark.parametrize("planner", PLANNERS)
def test_plan_is_the_same_across_runs_and_worker_counts(scene, tmp_path, planner, capsys):
    first = _plan(scene, tmp_path / "a", planner)
    again = _plan(scene, tmp_path / "b", planner)
    two_workers = _plan(scene, tmp_path / "c", planner, workers=2)
    capsys.readouterr()
    assert first == again
    assert first == two_workers
    assert first["plan"]["candidates"], f"{planner}: no candidate, the comparison would be empty"


def test_another_seed_gives_another_plan(scene, tmp_path, capsys):
    # the planners are random: were the seed ignored, the equalities above would prove little
    a = _plan(scene, tmp_path / "a", "rg-rrt", seed=0)
    b = _plan(scene, tmp_path / "b", "rg-rrt", seed=1)
    capsys.readouterr()
    assert a["plan"]["candidates"] and b["plan"]["candidates"]
    assert a["plan"]["candidates"] != b["plan"]["candidates"]


# ---------------------------------------------------------------- bench backends

BENCH_QUERIES = ({"name": "side", "entry": [27.0, 0.0, 1.0], "entry_radius_mm": 5.0, "target": [-6.0, 1.0, 0.0]},)


def _bench(scene, out: Path, backend: str) -> tuple[list[dict], dict]:
    from needlenav.bench.planning import run_planning_bench

    run_planning_bench(out, quick=True, backend=backend, workers=2, methods=("ksv", "astar"),
                       scene={"obstacles": str(scene["obstacles"]), "brain": str(scene["brain"])},
                       query_list=BENCH_QUERIES, queries=1, max_entries=2)
    rows = list(csv.DictReader(io.StringIO((out / "results.csv").read_text())))
    rows = [{k: v for k, v in r.items() if not k.startswith("seconds_")} for r in rows]
    summary = json.loads((out / "summary.json").read_text())
    for method in summary.values():
        method.pop("seconds")
    return rows, summary


def test_bench_gives_the_same_results_on_serial_process_and_dask_backends(scene, tmp_path):
    pytest.importorskip("dask.distributed")
    serial = _bench(scene, tmp_path / "serial", "serial")
    process = _bench(scene, tmp_path / "process", "process")
    dask = _bench(scene, tmp_path / "dask", "dask")
    assert serial[0] and any(r["success"] == "true" for r in serial[0])
    assert process == serial
    assert dask == serial


# ---------------------------------------------------------------- simulate / estimate


@pytest.mark.parametrize("model, profile", [("spbn", "p3"), ("pbn4", "helix")])
def test_simulate_is_byte_identical_for_a_seed(tmp_path, model, profile):
    outs = []
    for name in ("a", "b"):
        out = tmp_path / name
        assert main(["simulate", "--model", model, "--profile", profile, "--seed", "11", "--out", str(out)]) == 0
        outs.append({p.name: p.read_bytes() for p in sorted(out.iterdir())})
    assert outs[0] == outs[1]
    assert sorted(outs[0]) == ["log.csv", "params.toml", "truth.csv"]
    other = tmp_path / "c"
    assert main(["simulate", "--model", model, "--profile", profile, "--seed", "12", "--out", str(other)]) == 0
    assert (other / "log.csv").read_bytes() != outs[0]["log.csv"]  # the seed reaches the noise


@pytest.fixture(scope="module")
def short_sim(tmp_path_factory):
    """A simulated two-segment insertion, cut to its first 120 rows (the particle filter is slow)."""
    base = tmp_path_factory.mktemp("sim")
    assert main(["simulate", "--model", "spbn", "--profile", "p2", "--sigma", "0.1", "--seed", "5",
                 "--out", str(base / "sim")]) == 0
    lines = (base / "sim" / "log.csv").read_text().splitlines()[:121]
    (base / "log.csv").write_text("\n".join(lines) + "\n")
    return base / "sim" / "params.toml", base / "log.csv"


@pytest.mark.parametrize("filt", ["ekf", "ukf", "pf"])
def test_estimate_is_byte_identical_for_a_seed(short_sim, tmp_path, filt):
    params, log = short_sim
    outs = []
    for name in ("a.csv", "b.csv"):
        assert main(["estimate", "--params", str(params), "--log", str(log), "--filter", filt, "--seed", "3",
                     "--out", str(tmp_path / name)]) == 0
        outs.append((tmp_path / name).read_bytes())
    assert outs[0] == outs[1]
    if filt == "pf":  # a sampling filter: its seed must matter, or the equality says nothing
        assert main(["estimate", "--params", str(params), "--log", str(log), "--filter", filt, "--seed", "4",
                     "--out", str(tmp_path / "c.csv")]) == 0
        assert (tmp_path / "c.csv").read_bytes() != outs[0]


def test_a_warm_pool_plans_as_one_or_two_workers_do():
    """Two plans on one PlanningPool (the API's warm workers) equal the same plans with 1 and 2 workers."""
    from _planning_scenes import ball_scene

    from needlenav.io.plan_json import plan_to_dict
    from needlenav.planning.pipeline import PlanningPool, plan_entry_area
    from needlenav.planning.problem import NeedleSpec

    scene = ball_scene(40, balls=((20, 20, 20, 3),))
    queries = [((1.0, 20.0, 20.0), (38.0, 20.0, 21.0)), ((1.0, 18.0, 19.0), (38.0, 22.0, 20.0))]  # chords blocked

    def plan(entry, target, **kw):
        p = plan_entry_area(scene, entry, target, NeedleSpec(kmax_per_mm=0.05), entry_radius_mm=3, max_entries=3,
                            seed=4, **kw)
        return strip_timing(plan_to_dict(p))

    with PlanningPool(scene, workers=2) as pool:
        pooled = [plan(e, t, pool=pool) for e, t in queries]
    for (e, t), got in zip(queries, pooled):
        assert got["candidates"], "no candidate: the comparison would be empty"
        assert any(c["curve"]["degree"] == 3 for c in got["candidates"])  # the KSV search ran
        assert got == plan(e, t, workers=1) == plan(e, t, workers=2)
    assert pooled[0] != pooled[1]
