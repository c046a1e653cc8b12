"""Small synthetic scenes for the planning tests (built in memory, 1 mm voxels)."""

import numpy as np

from needlenav.planning.problem import NeedleSpec, PlanningProblem
from needlenav.scene import Scene, Volume


def ball_scene(n=40, balls=((20, 20, 20, 4),), brain=False):
    """An n^3 mm box (voxel centres at integer mm) with ball obstacles (cx, cy, cz, r)."""
    ijk = np.indices((n, n, n)).transpose(1, 2, 3, 0).astype(float)
    labels = np.zeros((n, n, n), np.int16)
    for cx, cy, cz, r in balls:
        labels[np.linalg.norm(ijk - np.array([cx, cy, cz]), axis=-1) <= r] = 1
    mask = None
    if brain:
        c = (n - 1) / 2.0
        mask = Volume((np.linalg.norm(ijk - c, axis=-1) <= n / 2 - 1).astype(np.uint8), np.eye(4))
    return Scene.from_volumes(Volume(labels, np.eye(4)), mask, labels={"1": "ball"})


def problem(scene, entry, target, kmax=0.014, diameter=2.5):
    return PlanningProblem(scene, np.asarray(entry, float), np.asarray(target, float), NeedleSpec(kmax, diameter))


def box_scene(n=48, obstacle=None):
    """n^3 voxels of 1 mm centred on the origin; ``obstacle(world ndarray(M,3)) -> bool``."""
    affine = np.diag([1.0, 1.0, 1.0, 1.0])
    affine[:3, 3] = -(n - 1) / 2.0
    world = np.indices((n, n, n)).reshape(3, -1).T + affine[:3, 3]
    occ = np.zeros(len(world), dtype=np.int16)
    occ[world[:, 0] > (n - 1) / 2.0 - 0.5] = 2  # a far wall so the obstacle set is never empty
    if obstacle is not None:
        occ[obstacle(world)] = 1
    return Scene.from_volumes(Volume(occ.reshape(n, n, n), affine))
