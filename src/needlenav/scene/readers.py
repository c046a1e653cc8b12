"""Read obstacle label maps, workspace masks and label names from files.

Formats (CONTRACTS §2): NIfTI (``.nii``, ``.nii.gz``, nibabel) and NRRD (``.nrrd``,
``.seg.nrrd``, pynrrd). World coordinates are RAS+ mm:

- NIfTI: nibabel's ``img.affine`` as it is.
- NRRD: the voxel->space matrix has the ``space directions`` as columns and the
  ``space origin`` as translation; for an LPS (or LAS, LPI, ...) space the rows of the
  axes that point left/posterior/inferior are negated, giving RAS:
  ``A_ras = diag(s_x, s_y, s_z, 1) · A_space``, s = +1 where the space axis is R/A/S and -1
  where it is L/P/I. Without ``space directions`` the ``spacings`` give a diagonal
  matrix in an assumed RAS space (NRRD leaves the frame undefined there).

A layered 3D Slicer segmentation (``.seg.nrrd`` whose first axis has kind ``list``: one
layer per group of overlapping segments) becomes one 3D label map: every segment gets
its own label value 1..S in the order of the file's segments, and where segments overlap
the voxel takes the first one (each is still an obstacle, which is all the planner
needs). The segment names become the label names.

Labels must be integers: a float image is accepted only when every value is a whole
number (tools often store label maps as float32); a NIfTI with trailing singleton axes
(I,J,K,1) is read as 3D.
"""

from __future__ import annotations

import gzip
import json
import re
import zlib
from pathlib import Path

import numpy as np

from ..errors import BadInputError
from .volume import Volume

NIFTI_SUFFIXES = (".nii", ".nii.gz")
NRRD_SUFFIXES = (".nrrd", ".seg.nrrd", ".nhdr")

# space axis names of NRRD's "space" field -> sign that turns the axis into R, A, S
_NRRD_SPACES = {
    "right-anterior-superior": (1, 1, 1), "ras": (1, 1, 1),
    "left-anterior-superior": (-1, 1, 1), "las": (-1, 1, 1),
    "left-posterior-superior": (-1, -1, 1), "lps": (-1, -1, 1),
    "right-posterior-superior": (1, -1, 1), "rps": (1, -1, 1),
    "scanner-xyz": (1, 1, 1), "3d-right-handed": (1, 1, 1),
}
_SEGMENT_FIELD = re.compile(r"^Segment(\d+)_(\w+)$")


def _suffix_kind(path: Path) -> str:
    name = path.name.lower()
    if name.endswith(NIFTI_SUFFIXES):
        return "nifti"
    if name.endswith(NRRD_SUFFIXES):
        return "nrrd"
    raise BadInputError(
        f"{path}: unsupported file type (expected .nii, .nii.gz, .nrrd or .seg.nrrd)"
    )


def _check_file(path) -> Path:
    path = Path(path)
    if not path.exists():
        raise BadInputError(f"{path}: file not found")
    if not path.is_file():
        raise BadInputError(f"{path}: not a file")
    return path


def _read_nifti(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import nibabel as nib

    try:
        img = nib.load(str(path))
        data = np.asarray(img.dataobj)
    except (EOFError, zlib.error, gzip.BadGzipFile) as exc:
        raise BadInputError(f"{path}: the file is truncated or its gzip stream is corrupt ({exc})") from None
    except Exception as exc:  # nibabel raises several types for a non-image file
        raise BadInputError(f"{path}: not a readable NIfTI image ({type(exc).__name__}: {exc})") from None
    return data, np.asarray(img.affine, dtype=float)


def _nrrd_affine(header: dict, path: Path) -> np.ndarray:
    """Voxel (i,j,k) -> world RAS mm of the spatial axes of a NRRD header."""
    space = str(header.get("space", "right-anterior-superior")).strip().lower()
    if space not in _NRRD_SPACES:
        raise BadInputError(f"{path}: NRRD space {header.get('space')!r} is not a 3D anatomical space")
    flip = np.asarray(_NRRD_SPACES[space], dtype=float)
    affine = np.eye(4)
    if "space directions" in header:
        directions = np.asarray(header["space directions"], dtype=float)
        rows = [d for d in directions if np.all(np.isfinite(d))]  # drop the 'none' of a list axis
        if len(rows) != 3 or any(len(r) != 3 for r in rows):
            raise BadInputError(f"{path}: NRRD 'space directions' must give three 3D vectors")
        affine[:3, :3] = np.asarray(rows).T
    elif "spacings" in header:
        spacings = [s for s in np.asarray(header["spacings"], dtype=float) if np.isfinite(s)]
        if len(spacings) != 3:
            raise BadInputError(f"{path}: NRRD 'spacings' must give three spatial spacings")
        affine[:3, :3] = np.diag(spacings)
    origin = np.asarray(header.get("space origin", np.zeros(3)), dtype=float)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise BadInputError(f"{path}: NRRD 'space origin' must be three finite numbers")
    affine[:3, 3] = origin
    affine[:3, :] *= flip[:, None]
    return affine


def _segments_of(header: dict) -> list[dict]:
    """Segment fields of a Slicer .seg.nrrd header, ordered by segment index."""
    fields: dict[int, dict] = {}
    for key, value in header.items():
        match = _SEGMENT_FIELD.match(str(key))
        if match:
            fields.setdefault(int(match.group(1)), {})[match.group(2)] = str(value)
    return [fields[i] for i in sorted(fields)]


def _read_nrrd(path: Path) -> tuple[np.ndarray, np.ndarray, dict]:
    import nrrd

    try:
        data, header = nrrd.read(str(path))
    except (EOFError, zlib.error, gzip.BadGzipFile) as exc:
        raise BadInputError(f"{path}: the file is truncated or its gzip stream is corrupt ({exc})") from None
    except Exception as exc:
        raise BadInputError(f"{path}: not a readable NRRD image ({type(exc).__name__}: {exc})") from None
    affine = _nrrd_affine(header, path)
    labels: dict[str, str] = {}
    segments = _segments_of(header)
    kinds = [str(k).lower() for k in header.get("kinds", [])]
    layered = data.ndim == 4 and kinds[:1] == ["list"]
    if segments:
        data, labels = _flatten_segments(data, segments, layered, path)
    elif layered:
        raise BadInputError(f"{path}: a 4D NRRD is accepted only as a Slicer segmentation with segments")
    return data, affine, labels


def _flatten_segments(data: np.ndarray, segments: list[dict], layered: bool, path: Path):
    """One label per segment (1..S, file order); the first segment wins an overlap."""
    layers = data if layered else data[np.newaxis]
    if layers.ndim != 4:
        raise BadInputError(f"{path}: a segmentation must be 3D or layered 4D, got shape {data.shape}")
    out = np.zeros(layers.shape[1:], dtype=np.int32)
    labels = {}
    for index, seg in enumerate(segments, start=1):
        try:
            layer = int(seg.get("Layer", 0))
            value = int(seg.get("LabelValue", 1))
        except ValueError:
            raise BadInputError(f"{path}: segment {index} has a non-integer layer or label value") from None
        if not 0 <= layer < layers.shape[0]:
            raise BadInputError(f"{path}: segment {index} refers to layer {layer}, the file has {layers.shape[0]}")
        mask = (layers[layer] == value) & (out == 0)
        out[mask] = index
        labels[str(index)] = seg.get("Name", f"segment {index}")
    return out, labels


def _read_any(path, what: str) -> tuple[np.ndarray, np.ndarray, dict, Path]:
    path = _check_file(path)
    kind = _suffix_kind(path)
    if kind == "nifti":
        data, affine = _read_nifti(path)
        labels = {}
    else:
        data, affine, labels = _read_nrrd(path)
    while data.ndim > 3 and data.shape[-1] == 1:  # (I,J,K,1) is a 3D image
        data = data[..., 0]
    if data.ndim != 3:
        raise BadInputError(f"{path}: {what} must be a 3D image, got {data.ndim}D with shape {tuple(data.shape)}")
    if min(data.shape) < 1:
        raise BadInputError(f"{path}: {what} has no voxels (shape {tuple(data.shape)})")
    if not np.all(np.isfinite(affine)) or abs(np.linalg.det(affine[:3, :3])) < 1e-12:
        raise BadInputError(f"{path}: the image affine is singular (zero determinant) or not finite")
    return data, affine, labels, path


def _as_integer_labels(data: np.ndarray, path: Path, what: str) -> np.ndarray:
    if data.dtype == bool:
        return data.astype(np.uint8)
    if np.issubdtype(data.dtype, np.integer):
        return data
    if not np.issubdtype(data.dtype, np.floating):
        raise BadInputError(f"{path}: {what} has data type {data.dtype}, expected integer labels")
    if not np.all(np.isfinite(data)):
        raise BadInputError(f"{path}: {what} contains NaN or infinite values")
    rounded = np.rint(data)
    bad = rounded != data
    if bad.any():
        value = data[bad].flat[0]
        raise BadInputError(
            f"{path}: {what} has non-integer (float) label values, e.g. {value:g}; "
            "a label map must hold integers (0 = free)"
        )
    if rounded.min() < np.iinfo(np.int32).min or rounded.max() > np.iinfo(np.int32).max:
        raise BadInputError(f"{path}: {what} label values do not fit a 32-bit integer")
    return rounded.astype(np.int32)


def _volume(data, affine, path: Path) -> Volume:
    volume = Volume(data, affine)
    volume.check_voxel_sizes(f"{path}")
    return volume


def read_label_map(path) -> tuple[Volume, dict]:
    """Read an obstacle label map; returns (Volume of integers, {label: name} from the file).

    Refused with a :class:`BadInputError` naming the file: missing file, a file that is not
    an image (or truncated), anything but 3D (a layered ``.seg.nrrd`` excepted), float
    labels that are not whole numbers, voxel sizes outside 0.05-10 mm, a singular affine,
    and a map with no obstacle voxel. The name dict is empty except for ``.seg.nrrd``.
    """
    data, affine, labels, path = _read_any(path, "the obstacle label map")
    data = _as_integer_labels(data, path, "the obstacle label map")
    volume = _volume(data, affine, path)
    if not np.any(volume.data != 0):
        raise BadInputError(f"{path}: the obstacle set is empty (every voxel is 0)")
    return volume, labels


def read_mask(path, what: str = "the brain mask") -> Volume:
    """Read a binary workspace mask (non-zero = inside) as a bool Volume.

    Float masks are accepted when their values are whole numbers (0/1); a mask with no
    voxel inside is refused.
    """
    data, affine, _, path = _read_any(path, what)
    data = _as_integer_labels(data, path, what) != 0
    volume = _volume(data, affine, path)
    if not volume.data.any():
        raise BadInputError(f"{path}: {what} is empty (every voxel is 0)")
    return volume


def read_labels_json(path) -> dict[str, str]:
    """Read ``{"1": "ventricles", ...}``: keys are positive integer labels, values names."""
    path = _check_file(path)
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise BadInputError(f"{path}: label names must be a UTF-8 JSON file") from None
    except json.JSONDecodeError as exc:
        raise BadInputError(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    if not isinstance(obj, dict):
        raise BadInputError(f'{path}: label names must be a JSON object like {{"1": "ventricles"}}')
    labels = {}
    for key, value in obj.items():
        try:
            number = int(str(key).strip())
        except ValueError:
            raise BadInputError(f"{path}: label key {key!r} is not an integer") from None
        if number <= 0:
            raise BadInputError(f"{path}: label key {key!r} must be a positive integer (0 is free space)")
        if not isinstance(value, str) or not value.strip():
            raise BadInputError(f"{path}: the name of label {key} must be a non-empty string, got {value!r}")
        labels[str(number)] = value
    return labels
