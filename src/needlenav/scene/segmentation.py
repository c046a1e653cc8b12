"""Write a 3D Slicer segmentation (``.seg.nrrd``) from an integer label map.

One segment per label value present, named from ``labels`` and coloured from
``colors`` (RGB 0..1); segments of a label map never overlap, so slicerio stores them in
one layer (3D). Slicer segmentations live in LPS: ``ijkToLPS = diag(-1,-1,1,1) · A_RAS``.
"""

from __future__ import annotations

import os

import numpy as np

from ..geometry.frames import RAS_TO_LPS
from .volume import Volume



def write_segmentation(path: str | os.PathLike, obstacles: Volume, labels: dict, colors: dict | None = None) -> None:
    """Write ``obstacles`` (integer labels, 0 = background) to ``path`` as a .seg.nrrd.

    ``labels``: {"1": "ventricles", ...}; ``colors``: {"1": (r, g, b)} in 0..1. The
    caller makes it atomic (io.atomic.atomic_path).
    """
    import slicerio

    data = np.asarray(obstacles.data)
    segmentation = slicerio.create_segmentation(data.shape, RAS_TO_LPS @ obstacles.affine, dtype="uint8")
    values = [int(v) for v in np.unique(data) if v != 0]
    for value in values:
        key = str(value)
        segment = {"id": f"Segment_{value}", "name": labels.get(key, f"label {value}")}
        if colors and key in colors:
            segment["color"] = [float(c) for c in colors[key]]
        slicerio.add_segment(segmentation, data == value, segment)
    slicerio.write_segmentation(str(path), segmentation)
