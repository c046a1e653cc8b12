"""Every bad input a user can make, through the real command line: exit 2, one line, nothing written.

Each case builds its own bad input inside ``tmp_path`` (from one small synthetic scene and
one simulated insertion made once per module), runs ``needlenav`` and asserts

- exit status 2 (not 1: an internal error is a bug, not bad input);
- exactly one line on stderr, naming the file, row, column or value at fault, and no
  traceback;
- nothing written: every file and folder under ``tmp_path`` (inputs and the output
  location) is the same before and after — no output, no staging folder, no temp file.

Cases run in process (``needlenav.cli.main``) for speed; a few also run as a real
``needlenav`` subprocess, so what a user's terminal shows is pinned down too.
"""

from __future__ import annotations

import gzip
import json
import shutil
import subprocess
import sys
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from needlenav.cli import main

# ---------------------------------------------------------------- the good inputs

VOX = 2.0
N = 32
CENTRE = (N - 1) / 2.0
AFFINE = np.diag([VOX, VOX, VOX, 1.0])
AFFINE[:3, 3] = -CENTRE * VOX  # grid centred on the world origin; extent ±32 mm
BRAIN_R = 28.0
OBSTACLE_C, OBSTACLE_R = np.array([10.0, 0.0, 0.0]), 6.0
ENTRY = "0,0,27"
TARGET = "0,0,0"


def _world():
    ijk = np.indices((N, N, N)).reshape(3, -1).T
    return (ijk @ AFFINE[:3, :3].T + AFFINE[:3, 3]).reshape(N, N, N, 3)


def write_good_scene(folder: Path) -> dict:
    folder.mkdir(parents=True, exist_ok=True)
    xyz = _world()
    labels = np.zeros((N, N, N), np.int16)
    labels[np.linalg.norm(xyz - OBSTACLE_C, axis=-1) <= OBSTACLE_R] = 1
    brain = (np.linalg.norm(xyz, axis=-1) <= BRAIN_R).astype(np.uint8)
    paths = {"obstacles": folder / "obstacles.nii.gz", "brain": folder / "brain.nii.gz",
             "labels": folder / "labels.json"}
    nib.save(nib.Nifti1Image(labels, AFFINE), paths["obstacles"])
    nib.save(nib.Nifti1Image(brain, AFFINE), paths["brain"])
    paths["labels"].write_text(json.dumps({"1": "ventricle"}))
    return paths


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    base = tmp_path_factory.mktemp("good")
    paths = write_good_scene(base / "scene")
    sim = base / "sim"
    assert main(["simulate", "--model", "spbn", "--profile", "p1", "--out", str(sim)]) == 0
    paths["log"], paths["params"] = sim / "log.csv", sim / "params.toml"
    plan = base / "plan"
    assert main(["plan", "--obstacles", str(paths["obstacles"]), "--brain", str(paths["brain"]),
                 "--entry", ENTRY, "--target", TARGET, "--entry-radius", "0", "--out", str(plan)]) == 0
    paths["plan"] = plan
    est = base / "est" / "est.csv"
    assert main(["estimate", "--params", str(paths["params"]), "--log", str(paths["log"]), "--out", str(est)]) == 0
    paths["est"] = est
    paths["base"] = base
    return paths


def snapshot(*roots: Path) -> dict:
    """path -> (kind, size, mtime, content hash) of everything under ``roots``."""
    out = {}
    for root in roots:
        if not root.exists():
            continue
        for p in sorted([root, *root.rglob("*")]):
            if p.is_dir():
                out[str(p)] = ("dir",)
            else:
                st = p.stat()
                out[str(p)] = ("file", st.st_size, st.st_mtime_ns, hash(p.read_bytes()))
    return out


# ---------------------------------------------------------------- bad-file makers


def _nifti(path: Path, data, affine=AFFINE) -> Path:
    nib.save(nib.Nifti1Image(np.asarray(data), np.asarray(affine, float)), path)
    return path


def _labels():
    return np.asarray(nib.load(str(Path(_GOOD["obstacles"]))).dataobj)


_GOOD: dict = {}  # filled by the autouse fixture below, so the case builders can read the good files


@pytest.fixture(autouse=True)
def _expose_good(good):
    _GOOD.update(good)


class Ctx:
    """What a case builder gets: the temporary folder, the good inputs and the output location."""

    def __init__(self, tmp: Path, good: dict):
        self.tmp, self.good = tmp, good
        self.out = tmp / "out"

    def file(self, name: str, text: str | bytes) -> Path:
        p = self.tmp / name
        p.write_bytes(text if isinstance(text, bytes) else text.encode())
        return p

    def plan(self, *extra, obstacles=None, brain="good", entry=ENTRY, target=TARGET) -> list[str]:
        argv = ["plan", "--obstacles", str(obstacles or self.good["obstacles"])]
        if brain == "good":
            argv += ["--brain", str(self.good["brain"])]
        elif brain is not None:
            argv += ["--brain", str(brain)]
        if entry is not None:
            argv += ["--entry", entry]
        if target is not None:
            argv += ["--target", target]
        return argv + ["--entry-radius", "0", *extra, "--out", str(self.out)]

    def log_lines(self) -> list[str]:
        return self.good["log"].read_text().splitlines()

    def bad_log(self, lines: list[str]) -> Path:
        return self.file("bad_log.csv", "\n".join(lines) + "\n")

    def estimate(self, log=None, params=None, *extra) -> list[str]:
        return ["estimate", "--params", str(params or self.good["params"]), "--log", str(log or self.good["log"]),
                *extra, "--out", str(self.tmp / "est.csv")]

    def params_text(self) -> str:
        return self.good["params"].read_text()

    def bad_params(self, text: str) -> Path:
        return self.file("bad_params.toml", text)


def _replace_cell(line: str, column: int, value: str) -> str:
    cells = line.split(",")
    cells[column] = value
    return ",".join(cells)


# Each case: (id, builder(ctx) -> (argv, text that the one stderr line must contain)).
# Builders run inside the test, after the snapshot's folder exists, so files they create
# are inputs (taken into the "before" snapshot).


def c_missing_obstacles(c):
    p = c.tmp / "nope.nii.gz"
    return c.plan(obstacles=p), str(p)


def c_directory_as_obstacles(c):
    d = c.tmp / "folder.nii.gz"
    d.mkdir()
    return c.plan(obstacles=d), str(d)


def c_text_as_nifti(c):
    p = c.file("text.nii", "this is not an image\n" * 20)
    return c.plan(obstacles=p), str(p)


def c_unsupported_extension(c):
    p = c.file("labels.png", b"\x89PNG\r\n")
    return c.plan(obstacles=p), str(p)


def c_truncated_gzip(c):
    raw = c.good["obstacles"].read_bytes()
    p = c.file("truncated.nii.gz", raw[: len(raw) // 2])
    return c.plan(obstacles=p), str(p)


def c_gzip_of_garbage(c):
    p = c.file("garbage.nii.gz", gzip.compress(b"\x00" * 400))
    return c.plan(obstacles=p), str(p)


def c_image_2d(c):
    p = _nifti(c.tmp / "flat.nii.gz", _labels()[:, :, 5])
    return c.plan(obstacles=p, brain=None), str(p)


def c_image_4d(c):
    p = _nifti(c.tmp / "four.nii.gz", np.stack([_labels()] * 2, axis=-1))
    return c.plan(obstacles=p, brain=None), str(p)


def c_non_integer_labels(c):
    p = _nifti(c.tmp / "float.nii.gz", _labels().astype(np.float32) * 0.5)
    return c.plan(obstacles=p, brain=None), str(p)


def c_nan_labels(c):
    d = _labels().astype(np.float32)
    d[0, 0, 0] = np.nan
    p = _nifti(c.tmp / "nan.nii.gz", d)
    return c.plan(obstacles=p, brain=None), str(p)


def c_voxel_too_small(c):
    a = AFFINE.copy()
    a[:3, :3] = np.diag([0.01, 0.01, 0.01])
    p = _nifti(c.tmp / "tiny.nii.gz", _labels(), a)
    return c.plan(obstacles=p, brain=None), "0.01"


def c_voxel_too_large(c):
    a = AFFINE.copy()
    a[2, 2] = 12.0
    p = _nifti(c.tmp / "huge.nii.gz", _labels(), a)
    return c.plan(obstacles=p, brain=None), str(p)


def c_singular_affine(c):
    a = AFFINE.copy()
    a[:3, 2] = a[:3, 1]  # two identical columns: determinant 0
    p = _nifti(c.tmp / "singular.nii.gz", _labels(), a)
    return c.plan(obstacles=p, brain=None), str(p)


def c_empty_obstacles(c):
    p = _nifti(c.tmp / "empty.nii.gz", np.zeros((N, N, N), np.int16))
    return c.plan(obstacles=p, brain=None), str(p)


def c_garbage_nrrd(c):
    p = c.file("junk.nrrd", "NRRD0004\ntype: what\n\n")
    return c.plan(obstacles=p, brain=None), str(p)


def _nrrd(path: Path, data, spacing=VOX, **header) -> Path:
    import nrrd

    hdr = {"space": "left-posterior-superior", "space directions": np.diag([spacing] * 3).tolist(),
           "space origin": [0.0, 0.0, 0.0], "encoding": "gzip", **header}
    if np.ndim(data) == 4:
        hdr["space directions"] = np.vstack([np.full(3, np.nan), np.diag([spacing] * 3)])  # the list axis has none
    nrrd.write(str(path), np.asarray(data), hdr)
    return path


def c_nrrd_truncated_gzip(c):
    p = _nrrd(c.tmp / "cut.nrrd", _labels())
    raw = p.read_bytes()
    p.write_bytes(raw[: len(raw) - 200])
    return c.plan(obstacles=p, brain=None), str(p)


def c_nrrd_voxel_too_small(c):
    p = _nrrd(c.tmp / "fine.nrrd", _labels(), spacing=0.02)
    return c.plan(obstacles=p, brain=None), str(p)


def c_nrrd_4d_not_a_segmentation(c):
    p = _nrrd(c.tmp / "layers.nrrd", np.stack([_labels()] * 2), kinds=["list", "domain", "domain", "domain"])
    return c.plan(obstacles=p, brain=None), str(p)


def c_brain_is_a_directory(c):
    d = c.tmp / "brain_dir.nii.gz"
    d.mkdir()
    return c.plan(brain=d), str(d)


def c_missing_brain(c):
    p = c.tmp / "no_brain.nii.gz"
    return c.plan(brain=p), str(p)


def c_brain_other_grid(c):
    p = _nifti(c.tmp / "small_brain.nii.gz", np.ones((N - 2, N, N), np.uint8))
    return c.plan(brain=p), str(p)


def c_empty_brain(c):
    p = _nifti(c.tmp / "empty_brain.nii.gz", np.zeros((N, N, N), np.uint8))
    return c.plan(brain=p), str(p)


def c_labels_bad_json(c):
    p = c.file("names.json", "{not json")
    return c.plan("--labels", str(p)), str(p)


def c_labels_bad_key(c):
    p = c.file("names.json", json.dumps({"ventricle": "1"}))
    return c.plan("--labels", str(p)), "'ventricle'"


def c_labels_missing(c):
    p = c.tmp / "no_names.json"
    return c.plan("--labels", str(p)), str(p)


# queries
def c_entry_nan(c):
    return c.plan(entry="nan,0,27"), "--entry"


def c_target_inf(c):
    return c.plan(target="0,inf,0"), "--target"


def c_entry_two_components(c):
    return c.plan(entry="0,27"), "'0,27'"


def c_target_four_components(c):
    return c.plan(target="0,0,0,0"), "'0,0,0,0'"


def c_target_not_numeric(c):
    return c.plan(target="zero,0,0"), "zero"


def c_target_outside_volume(c):
    return c.plan(target="0,0,100"), "(0, 0, 100)"


def c_target_outside_brain(c):
    return c.plan(target="0,0,30.5"), "(0, 0, 30.5)"


def c_target_in_obstacle(c):
    return c.plan(target="10,0,0"), "(10, 0, 0)"


def c_target_within_needle_radius(c):
    # free point 2.3 mm from the nearest obstacle voxel centre, needle radius 3 mm
    return c.plan("--diameter", "6", target="3.2,0,0"), "(3.2, 0, 0)"


def c_entry_far_from_surface(c):
    return c.plan(entry="0,0,12"), "0,0,12"


def c_entry_outside_volume(c):
    return c.plan(entry="0,0,90"), "0,0,90"


def c_entry_equals_target(c):
    return c.plan(entry="0,0,5", target="0,0,5"), "(0, 0, 5)"


def c_missing_target(c):
    return c.plan(target=None), "--target"


# needle and search parameters (CONTRACTS §3 ranges)
def c_kmax_zero(c):
    return c.plan("--kmax", "0"), "--kmax"


def c_kmax_negative(c):
    return c.plan("--kmax", "-0.01"), "-0.01"


def c_kmax_above_one(c):
    return c.plan("--kmax", "1.5"), "1.5"


def c_kmax_nan(c):
    return c.plan("--kmax", "nan"), "--kmax"


def c_kmax_text(c):
    return c.plan("--kmax", "sharp"), "sharp"


def c_diameter_zero(c):
    return c.plan("--diameter", "0"), "--diameter"


def c_diameter_above_20(c):
    return c.plan("--diameter", "20.5"), "20.5"


def c_diameter_inf(c):
    return c.plan("--diameter", "inf"), "--diameter"


def c_entry_radius_negative(c):
    argv = c.plan()
    argv[argv.index("--entry-radius") + 1] = "-1"
    return argv, "--entry-radius"


def c_max_entries_zero(c):
    return c.plan("--max-entries", "0"), "--max-entries"


def c_max_entries_fraction(c):
    return c.plan("--max-entries", "2.5"), "2.5"


def c_unknown_planner(c):
    return c.plan("--planner", "dijkstra9"), "dijkstra9"


def c_seed_negative(c):
    return c.plan("--seed", "-3"), "--seed"


def c_workers_zero(c):
    return c.plan("--workers", "0"), "--workers"


def c_scene_and_obstacles(c):
    return c.plan("--scene", "mni"), "--scene"


def c_no_scene(c):
    return ["plan", "--entry", ENTRY, "--target", TARGET, "--out", str(c.out)], "--obstacles"


def c_unknown_builtin_scene(c):
    return ["plan", "--scene", "brain42", "--entry", ENTRY, "--target", TARGET, "--out", str(c.out)], "brain42"


def c_out_is_a_file(c):
    c.out.write_text("keep me\n")
    return c.plan(), str(c.out)


def c_out_under_a_file(c):
    blocker = c.file("blocker", "a file, not a folder\n")
    argv = c.plan()
    argv[-1] = str(blocker / "plan")
    return argv, str(blocker)


def c_estimate_out_is_a_folder(c):
    d = c.tmp / "est_dir"
    d.mkdir()
    argv = c.estimate()
    argv[-1] = str(d)
    return argv, str(d)


def c_estimate_out_under_a_file(c):
    blocker = c.file("blocker", "x\n")
    argv = c.estimate()
    argv[-1] = str(blocker / "est.csv")
    return argv, str(blocker)


def c_simulate_out_is_a_file(c):
    c.out.write_text("keep me\n")
    return ["simulate", "--model", "spbn", "--out", str(c.out)], str(c.out)


def c_unknown_option(c):
    return c.plan("--kmaxx", "0.01"), "--kmaxx"


# insertion logs
def c_log_missing(c):
    p = c.tmp / "none.csv"
    return c.estimate(log=p), str(p)


def c_log_directory(c):
    d = c.tmp / "logdir.csv"
    d.mkdir()
    return c.estimate(log=d), str(d)


def c_log_missing_column(c):
    lines = [",".join(cells[:4] + cells[5:]) for cells in (l.split(",") for l in c.log_lines())]
    return c.estimate(log=c.bad_log(lines)), "s1_y"


def c_log_duplicate_column(c):
    lines = c.log_lines()
    lines = [l + "," + l.split(",")[1] for l in lines]  # header gains a second 'l1'
    return c.estimate(log=c.bad_log(lines)), "'l1'"


def c_log_non_numeric(c):
    lines = c.log_lines()
    lines[7] = _replace_cell(lines[7], 2, "fast")
    return c.estimate(log=c.bad_log(lines)), "row 8, column 'l2'"


def c_log_nan_cell(c):
    lines = c.log_lines()
    lines[3] = _replace_cell(lines[3], 1, "nan")
    return c.estimate(log=c.bad_log(lines)), "row 4, column 'l1'"


def c_log_t_not_increasing(c):
    lines = c.log_lines()
    lines[10] = _replace_cell(lines[10], 0, lines[9].split(",")[0])
    return c.estimate(log=c.bad_log(lines)), "row 11, column 't'"


def c_log_sensor_never_sampled(c):
    lines = [c.log_lines()[0]] + [_replace_cell(_replace_cell(_replace_cell(l, 6, ""), 7, ""), 8, "")
                                  for l in c.log_lines()[1:]]
    return c.estimate(log=c.bad_log(lines)), "s2_x"


def c_log_one_row(c):
    return c.estimate(log=c.bad_log(c.log_lines()[:2])), "row 2"


def c_log_header_only(c):
    return c.estimate(log=c.bad_log(c.log_lines()[:1])), "bad_log.csv"


def c_log_empty(c):
    return c.estimate(log=c.file("empty.csv", "")), "empty.csv"


def c_log_wrong_segment_count(c):
    # a two-segment log given to the four-segment model: its l3 column is missing
    doc = ('model = "pbn4"\n[needle]\nradius_mm = 1.25\nk = 1.85e-4\n'
           'sensor_offsets_mm = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]\n')
    return c.estimate(params=c.bad_params(doc)), "'l3'"


# parameter TOML
def c_params_missing(c):
    p = c.tmp / "none.toml"
    return c.estimate(params=p), str(p)


def c_params_not_toml(c):
    return c.estimate(params=c.bad_params("model = \n[[[")), "bad_params.toml"


def c_params_missing_key(c):
    text = "\n".join(l for l in c.params_text().splitlines() if not l.startswith("radius_mm"))
    return c.estimate(params=c.bad_params(text)), "radius_mm"


def c_params_missing_model(c):
    text = "\n".join(l for l in c.params_text().splitlines() if not l.startswith("model"))
    return c.estimate(params=c.bad_params(text)), "'model'"


def c_params_unknown_key(c):
    text = c.params_text().replace("[needle]\n", "[needle]\nstiffness = 3\n")
    return c.estimate(params=c.bad_params(text)), "stiffness"


def c_params_unknown_filter_key(c):
    text = c.params_text().replace("[filter]\n", "[filter]\nQq = 1.0\n")
    return c.estimate(params=c.bad_params(text)), "Qq"


def c_params_unknown_model(c):
    text = c.params_text().replace('model = "spbn"', 'model = "pbn3"')
    return c.estimate(params=c.bad_params(text)), "pbn3"


def c_params_offsets_wrong_shape(c):
    doc = 'model = "spbn"\n[needle]\nradius_mm = 1.25\nk = 1.85e-4\nsensor_offsets_mm = [[1.0, 0.0], [0.0, 1.0]]\n'
    return c.estimate(params=c.bad_params(doc)), "sensor_offsets_mm"


def c_params_frame_wrong_shape(c):
    doc = ('model = "spbn"\n[needle]\nradius_mm = 1.25\nk = 1.85e-4\n'
           'sensor_offsets_mm = [[-1.0, 0.6, 0.0], [-1.0, -0.6, 0.0]]\n'
           '[frame]\ninsertion_frame = [[1,0,0],[0,1,0],[0,0,1]]\n')
    return c.estimate(params=c.bad_params(doc)), "insertion_frame"


def c_params_frame_not_rigid(c):
    doc = ('model = "spbn"\n[needle]\nradius_mm = 1.25\nk = 1.85e-4\n'
           'sensor_offsets_mm = [[-1.0, 0.6, 0.0], [-1.0, -0.6, 0.0]]\n'
           '[frame]\ninsertion_frame = [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n')
    return c.estimate(params=c.bad_params(doc)), "insertion_frame"


def c_params_qp_wrong_length(c):
    doc = ('model = "spbn"\n[needle]\nradius_mm = 1.25\nk = 1.85e-4\n'
           'sensor_offsets_mm = [[-1.0, 0.6, 0.0], [-1.0, -0.6, 0.0]]\n'
           '[filter]\nQp = [1e-6, 1e-6, 1e-6]\nQm_mm2 = 0.0049\n')
    return c.estimate(params=c.bad_params(doc)), "Qp"


def c_params_radius_text(c):
    text = c.params_text().replace("radius_mm = 1.25", 'radius_mm = "thin"')
    return c.estimate(params=c.bad_params(text)), "radius_mm"


def c_params_needle_not_table(c):
    doc = 'model = "spbn"\nneedle = 3\n'
    return c.estimate(params=c.bad_params(doc)), "needle"


def c_estimate_unknown_filter(c):
    return c.estimate(None, None, "--filter", "kalman"), "kalman"


def c_estimate_seed_text(c):
    return c.estimate(None, None, "--seed", "abc"), "abc"


# simulate
def c_simulate_unknown_model(c):
    return ["simulate", "--model", "spbn3", "--out", str(c.out)], "spbn3"


def c_simulate_unknown_profile(c):
    return ["simulate", "--model", "spbn", "--profile", "p9", "--out", str(c.out)], "p9"


def c_simulate_negative_sigma(c):
    return ["simulate", "--model", "spbn", "--sigma", "-0.1", "--out", str(c.out)], "--sigma"


# report inputs
def c_report_missing(c):
    p = c.tmp / "nothing_here"
    return ["report", str(p)], str(p)


def c_report_folder_without_plan(c):
    d = c.tmp / "empty_dir"
    d.mkdir()
    return ["report", str(d)], str(d)


def c_report_plan_bad_json(c):
    d = c.tmp / "badplan"
    d.mkdir()
    (d / "plan.json").write_text('{"version": 1, "query": ')
    return ["report", str(d)], "plan.json"


def c_report_plan_missing_key(c):
    d = c.tmp / "badplan"
    d.mkdir()
    obj = json.loads((c.good["plan"] / "plan.json").read_text())
    del obj["candidates"]
    (d / "plan.json").write_text(json.dumps(obj))
    return ["report", str(d)], "candidates"


def c_report_plan_bad_point(c):
    d = c.tmp / "badplan"
    d.mkdir()
    obj = json.loads((c.good["plan"] / "plan.json").read_text())
    obj["candidates"][0]["points"][3] = [1.0, "x"]
    (d / "plan.json").write_text(json.dumps(obj))
    return ["report", str(d)], "points"


def c_report_plan_scene_missing(c):
    d = c.tmp / "badplan"
    d.mkdir()
    obj = json.loads((c.good["plan"] / "plan.json").read_text())
    obj["scene"]["source"] = str(c.tmp / "gone.nii.gz")
    (d / "plan.json").write_text(json.dumps(obj))
    return ["report", str(d)], "gone.nii.gz"


def c_report_plan_failures_not_a_list(c):
    d = c.tmp / "badplan"
    d.mkdir()
    obj = json.loads((c.good["plan"] / "plan.json").read_text())
    obj["failures"] = 5
    (d / "plan.json").write_text(json.dumps(obj))
    return ["report", str(d)], "'failures'"


def c_report_plan_voxel_size_not_a_list(c):
    d = c.tmp / "badplan"
    d.mkdir()
    obj = json.loads((c.good["plan"] / "plan.json").read_text())
    obj["scene"]["voxel_size_mm"] = 2
    (d / "plan.json").write_text(json.dumps(obj))
    return ["report", str(d)], "voxel_size_mm"


def c_report_csv_not_estimate(c):
    p = c.tmp / "log.csv"
    shutil.copy(c.good["log"], p)
    return ["report", str(p)], str(p)


def c_report_estimate_non_numeric(c):
    p = c.tmp / "est.csv"
    lines = c.good["est"].read_text().splitlines()
    lines[4] = _replace_cell(lines[4], 2, "?")
    p.write_text("\n".join(lines) + "\n")
    return ["report", str(p)], "est.csv"


def c_report_other_file(c):
    p = c.file("notes.txt", "hello\n")
    return ["report", str(p)], str(p)


# bench and scene arguments (checked before any work)
def c_bench_workers_zero(c):
    return ["bench", "planning", "--out", str(c.out), "--workers", "0"], "--workers"


def c_bench_scheduler_without_dask(c):
    return ["bench", "planning", "--out", str(c.out), "--backend", "serial", "--scheduler", "tcp://x:1"], "--scheduler"


def c_bench_unknown_backend(c):
    return ["bench", "planning", "--out", str(c.out), "--backend", "gpu"], "gpu"


def c_bench_unknown_kind(c):
    return ["bench", "surgery", "--out", str(c.out)], "surgery"


def c_scene_unknown(c):
    return ["scene", "brain42", "--out", str(c.out)], "brain42"


def c_scene_unknown_format(c):
    return ["scene", "mni", "--format", "png", "--out", str(c.out)], "png"


def c_unknown_command(c):
    return ["operate", "--out", str(c.out)], "operate"


CASES = {name[2:]: fn for name, fn in sorted(globals().items()) if name.startswith("c_") and callable(fn)}


def _run_case(case, tmp_path, good, capsys):
    work = tmp_path / "work"
    work.mkdir()
    ctx = Ctx(work, good)
    argv, expected = case(ctx)
    before = snapshot(tmp_path, good["base"])
    status = main(argv)
    captured = capsys.readouterr()
    after = snapshot(tmp_path, good["base"])
    return status, captured, before, after, expected, argv


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_input_exits_2_with_one_line_naming_it_and_writes_nothing(name, tmp_path, good, capsys):
    status, captured, before, after, expected, argv = _run_case(CASES[name], tmp_path, good, capsys)
    err = captured.err
    assert status == 2, f"{argv}: exit {status}, stderr {err!r}"
    assert err.endswith("\n") and err.count("\n") == 1, f"not exactly one line: {err!r}"
    assert "Traceback" not in err and "internal error" not in err
    assert expected in err, f"the message does not name {expected!r}: {err!r}"
    assert after == before, f"something was written: {sorted(set(after) ^ set(before))}"


def test_the_matrix_has_at_least_forty_cases_across_every_command(tmp_path, good):
    seen = {}
    for name, case in CASES.items():
        work = tmp_path / name
        work.mkdir()
        argv, _ = case(Ctx(work, good))
        seen.setdefault(argv[0], []).append(name)
    assert len(CASES) >= 40
    assert set(seen) >= {"plan", "estimate", "simulate", "report", "bench", "scene"}, seen


@pytest.mark.parametrize("name", ["truncated_gzip", "target_in_obstacle", "log_t_not_increasing",
                                  "params_unknown_model", "report_plan_bad_json", "kmax_above_one"])
def test_a_real_needlenav_process_shows_one_line_and_no_traceback(name, tmp_path, good):
    work = tmp_path / "work"
    work.mkdir()
    argv, expected = CASES[name](Ctx(work, good))
    before = snapshot(tmp_path, good["base"])
    exe = shutil.which("needlenav")
    cmd = [exe] if exe else [sys.executable, "-c", "import sys; from needlenav.cli import main; sys.exit(main())"]
    proc = subprocess.run(cmd + argv, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("needlenav: error: "), proc.stderr
    assert expected in proc.stderr and "Traceback" not in proc.stderr
    assert proc.stdout == ""
    assert snapshot(tmp_path, good["base"]) == before


# ---------------------------------------------------------------- the same through the Python API


def _api_scene():
    from needlenav.scene.loading import load_scene

    return load_scene(obstacles=_GOOD["obstacles"], brain=_GOOD["brain"])


def _plan_api(**kw):
    from needlenav.planning.pipeline import plan_entry_area

    args = dict(entry=(0, 0, 27), target=(0, 0, 0), entry_radius_mm=0.0, max_entries=1)
    args.update(kw)
    return plan_entry_area(_api_scene(), **args)


def _needle(**kw):
    from needlenav.planning.problem import NeedleSpec

    return NeedleSpec(**kw)


def _volume(data, affine):
    from needlenav.scene import Volume

    return Volume(np.asarray(data), np.asarray(affine, float))


API_CASES = {
    "target_nan": (lambda: _plan_api(target=(0, np.nan, 0)), "finite"),
    "target_two_coordinates": (lambda: _plan_api(target=(0, 0)), "three coordinates"),
    "target_in_obstacle": (lambda: _plan_api(target=(10, 0, 0)), "(10, 0, 0)"),
    "entry_far": (lambda: _plan_api(entry=(0, 0, 12)), "0,0,12"),
    "entry_equals_target": (lambda: _plan_api(entry=(0, 0, 5), target=(0, 0, 5)), "(0, 0, 5)"),
    "radius_negative": (lambda: _plan_api(entry_radius_mm=-1), "-1"),
    "radius_inf": (lambda: _plan_api(entry_radius_mm=np.inf), "inf"),
    "max_entries_zero": (lambda: _plan_api(max_entries=0), "0"),
    "max_entries_bool": (lambda: _plan_api(max_entries=True), "True"),
    "max_entries_fraction": (lambda: _plan_api(max_entries=1.5), "1.5"),
    "unknown_planner": (lambda: _plan_api(planner="nope"), "nope"),
    "kmax_zero": (lambda: _needle(kmax_per_mm=0.0), "kmax_per_mm must lie in (0, 1] mm^-1, got 0.0"),
    "kmax_nan": (lambda: _needle(kmax_per_mm=float("nan")), "kmax_per_mm"),
    "diameter_over_20": (lambda: _needle(diameter_mm=21.0), "diameter_mm must lie in (0, 20] mm, got 21.0"),
    "volume_2d": (lambda: _volume(np.zeros((4, 4)), np.eye(4)), "2D"),
    "volume_singular": (lambda: _volume(np.zeros((4, 4, 4)), np.diag([1.0, 1.0, 0.0, 1.0])), "singular"),
    "volume_affine_nan": (lambda: _volume(np.zeros((4, 4, 4)), np.full((4, 4), np.nan)), "finite"),
}


@pytest.mark.parametrize("name", sorted(API_CASES))
def test_python_api_refuses_bad_input_with_a_bad_input_error(name, good):
    from needlenav.errors import BadInputError

    call, expected = API_CASES[name]
    with pytest.raises(BadInputError) as info:
        call()
    assert expected in str(info.value) and "\n" not in str(info.value)
