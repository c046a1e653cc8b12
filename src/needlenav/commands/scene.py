"""``needlenav scene mni --out DIR``: write the built-in brain for 3D Slicer and planners.

Writes (CONTRACTS §2) ``t1.nii.gz`` (the template, uint8), ``obstacles_label.nii.gz``
(uint8 label map; the ``_label`` suffix makes Slicer load it as a label map),
``brain_mask.nii.gz`` (uint8 0/1, the workspace envelope), ``labels.json`` and
``queries.json``; with ``--format seg.nrrd`` also ``obstacles.seg.nrrd`` (named,
coloured segments). Everything is written into a staging folder first and moved into
DIR at the end, so a failure leaves DIR as it was.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..errors import BadInputError
from ..io.atomic import staged_directory, write_json

OUTPUT_FILES = ("t1.nii.gz", "obstacles_label.nii.gz", "brain_mask.nii.gz", "labels.json", "queries.json")
FORMATS = ("nifti", "seg.nrrd")


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "scene",
        help="write a built-in anatomical scene (the mni brain) to a folder",
        description="Write the built-in brain (MNI152 2009a template + AAL3 atlas) as files: "
        + ", ".join(OUTPUT_FILES) + "; --format seg.nrrd adds obstacles.seg.nrrd (3D Slicer segmentation).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example:\n  needlenav scene mni --out mni_scene\n  needlenav scene mni --out mni_scene --format seg.nrrd\n",
    )
    parser.add_argument("name", metavar="NAME", help="built-in scene name (only 'mni')")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    parser.add_argument("--format", default="nifti", metavar="FORMAT",
                        help="'nifti' (default) or 'seg.nrrd' to add a Slicer segmentation")
    parser.set_defaults(func=run)


def _save_nifti(path: Path, data: np.ndarray, affine: np.ndarray) -> None:
    import nibabel as nib

    img = nib.Nifti1Image(np.asarray(data), affine)
    img.set_qform(affine, code=1)  # scanner-anatomical ("MNI" space written as aligned)
    img.set_sform(affine, code=4)  # 4 = MNI 152
    img.header.set_xyzt_units("mm")
    nib.save(img, str(path))


def run(args) -> int:
    if args.name != "mni":
        raise BadInputError(f"unknown built-in scene {args.name!r} (available: mni)")
    if args.format not in FORMATS:
        raise BadInputError(f"--format must be one of {', '.join(FORMATS)}, got {args.format!r}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise BadInputError(f"--out {out}: exists and is not a folder")

    from ..scene.mni import COLORS, LABELS, load_mni_scene, mni_queries, mni_t1
    from ..scene.segmentation import write_segmentation

    scene = load_mni_scene()
    t1 = mni_t1()
    affine = scene.obstacles.affine
    with staged_directory(out) as stage:
        _save_nifti(stage / "t1.nii.gz", t1.data.astype(np.uint8), t1.affine)
        _save_nifti(stage / "obstacles_label.nii.gz", np.asarray(scene.obstacles.data).astype(np.uint8), affine)
        _save_nifti(stage / "brain_mask.nii.gz", np.asarray(scene.brain.data).astype(np.uint8), affine)
        write_json(stage / "labels.json", dict(LABELS))
        write_json(stage / "queries.json", mni_queries())
        if args.format == "seg.nrrd":
            write_segmentation(stage / "obstacles.seg.nrrd", scene.obstacles, LABELS, COLORS)
    return 0
