"""Build a Scene from what a user gives on the command line: ``mni`` or files.

``load_scene(builtin="mni")`` is the built-in brain; ``load_scene(obstacles=PATH,
brain=PATH, labels=PATH)`` reads a label map (NIfTI/NRRD, see readers), an optional
workspace mask on the same grid, and optional label names. Names given in ``labels``
override those a ``.seg.nrrd`` carries; labels without a name are called
``"label N"``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import BadInputError
from .mni import load_mni_scene
from .readers import read_label_map, read_labels_json, read_mask
from .scene import Scene

BUILTIN_SCENES = ("mni",)


def load_scene(*, builtin: str | None = None, obstacles=None, brain=None, labels=None) -> Scene:
    """A planning Scene from the built-in brain or from files (world RAS mm).

    Exactly one of ``builtin`` (``"mni"``) and ``obstacles`` (a path) must be given;
    ``brain`` and ``labels`` go with ``obstacles`` only. The brain mask must have the
    obstacle map's shape and affine. Every problem is a BadInputError naming the file.
    """
    if builtin is not None and obstacles is not None:
        raise BadInputError("give either a built-in scene or an obstacle label map, not both")
    if builtin is not None:
        if brain is not None or labels is not None:
            raise BadInputError(f"the built-in scene {builtin!r} has its own brain mask and labels")
        if builtin != "mni":
            raise BadInputError(f"unknown built-in scene {builtin!r} (available: {', '.join(BUILTIN_SCENES)})")
        return load_mni_scene()
    if obstacles is None:
        raise BadInputError("no scene given: use the built-in scene 'mni' or an obstacle label map")

    obstacle_volume, file_labels = read_label_map(obstacles)
    brain_volume = None
    if brain is not None:
        brain_volume = read_mask(brain)
        if brain_volume.shape != obstacle_volume.shape or not np.allclose(
            brain_volume.affine, obstacle_volume.affine, atol=1e-4
        ):
            raise BadInputError(
                f"{brain}: the brain mask grid (shape {brain_volume.shape}) does not match the obstacle "
                f"map {obstacles} (shape {obstacle_volume.shape}); shape and affine must be equal"
            )
    names = dict(file_labels)
    if labels is not None:
        names.update(read_labels_json(labels))
    present = np.unique(np.asarray(obstacle_volume.data))
    for value in present[present != 0]:
        names.setdefault(str(int(value)), f"label {int(value)}")
    return Scene.from_volumes(
        obstacle_volume,
        brain_volume,
        names,
        source=str(Path(obstacles)),
        brain_source=str(Path(brain)) if brain is not None else None,
    )
