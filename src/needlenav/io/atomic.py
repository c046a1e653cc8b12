"""Atomic file output: write to a temporary file in the same folder, then rename.

A crash or a bad input discovered late therefore never leaves a half-written file.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from ..errors import BadInputError


def _make_parent(folder: Path) -> None:
    """Create the output's folder; a file in the way (or no permission) is the user's bad input."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # FileExistsError / NotADirectoryError: a path component is a file
        raise BadInputError(f"{folder}: cannot create the output folder ({exc.strerror or exc})") from None


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` if the block succeeds.

    ``suffix`` defaults to the full suffix of ``path`` (``.nii.gz`` stays ``.nii.gz``) so
    libraries that choose a format by extension write the right one.
    """
    path = Path(path)
    if path.is_dir():
        raise BadInputError(f"{path}: is a folder, cannot write a file there")
    _make_parent(path.parent)
    if suffix is None:
        suffix = "".join(path.suffixes)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    # mkstemp makes the file private (0600); an output should get the user's usual mode.
    os.chmod(tmp_path, 0o666 & ~_current_umask())
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def finite_or_none(value) -> float | None:
    """``float(value)``, or None for NaN/inf (standard JSON and CSV cells have neither)."""
    v = float(value)
    return v if math.isfinite(v) else None


def json_safe(obj):
    """``obj`` with every NaN/inf float (in dicts, lists, tuples) replaced by None: standard
    JSON has neither, and ``json.dumps`` would write the non-standard ``NaN``."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float):
        return finite_or_none(obj)
    return obj


def write_json(path: str | os.PathLike, obj) -> None:
    """Write ``obj`` as indented JSON atomically."""
    write_text(path, json.dumps(obj, indent=2) + "\n")


def write_csv(path: str | os.PathLike, columns, rows) -> None:
    """Write dict ``rows`` as CSV with header ``columns`` atomically (None -> empty cell,
    keys outside ``columns`` ignored)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, list(columns), lineterminator="\n", extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in columns})
    write_text(path, buf.getvalue())


@contextlib.contextmanager
def staged_directory(out_dir: str | os.PathLike) -> Iterator[Path]:
    """Yield a staging folder; on success move its files into ``out_dir``.

    On any exception the staging folder is removed and ``out_dir`` is left as it was
    (not even created), which is what "nothing written" means for a command whose
    failure is only discovered after some outputs were produced.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise BadInputError(f"{out_dir}: exists and is not a folder")
    parent = out_dir.parent if str(out_dir.parent) else Path(".")
    _make_parent(parent)
    stage = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.staging.", dir=parent))
    try:
        yield stage
        out_dir.mkdir(parents=True, exist_ok=True)
        for item in sorted(stage.iterdir()):
            os.replace(item, out_dir / item.name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
