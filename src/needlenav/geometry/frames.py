"""Rigid frame changes with a 4x4 homogeneous transform ``M = [[R, t], [0, 1]]``.

The estimation's ``insertion_frame`` (CONTRACTS §4) is such an M, tracker -> insertion:
p_ins = M p_tr = R p_tr + t, and back p_tr = M^-1 p_ins = R^T (p_ins - t). Points,
vectors and frames carry any leading axes: ndarray(..., 3) and ndarray(..., 3, 3).

Each is one ``np.einsum`` (not ``nibabel.affines.apply_affine`` or ``@``, which round
differently): the filters' outputs depend on these exact operations.
"""

from __future__ import annotations

import numpy as np

#: world RAS -> LPS (3D Slicer's markups and segmentations): x and y negated, as a 4x4
#: transform (its diagonal's first three entries are the per-axis signs)
RAS_TO_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])


def apply_transform(M: np.ndarray, points: np.ndarray) -> np.ndarray:
    """M p = R p + t for points ndarray(..., 3)."""
    return np.einsum("ij,...j->...i", M[:3, :3], points) + M[:3, 3]


def apply_inverse_transform(M: np.ndarray, points: np.ndarray) -> np.ndarray:
    """M^-1 p = R^T (p - t) for points ndarray(..., 3)."""
    return np.einsum("ji,...j->...i", M[:3, :3], points - M[:3, 3])


def rotate_vectors(M: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """R v for directions ndarray(..., 3) (directions do not translate)."""
    return np.einsum("ij,...j->...i", M[:3, :3], vectors)


def rotate_frames_inverse(M: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """R^T F for orientations ndarray(..., 3, 3): a frame given in M's target frame,
    expressed in its source frame."""
    return np.einsum("ji,...jk->...ik", M[:3, :3], frames)


# ------------------------------------------------------------------ the chord frame (planning)
#
# The planners work in the frame of the chord EP -> TP: u along it, a and b across it, with
# (u, a, b) right-handed (b = u x a). ``a`` is u x h normalised for a helper axis h not
# parallel to u; ``helper`` names how h is chosen, and each caller keeps the rule its results
# were made with (the frames differ by a rotation about the chord):
#   "z":      world z, or world x when |u_z| >= 0.9 (the KSV planner's arc and Bezier families);
#   "least":  the world axis along which u has its smallest component (the OMPL Vana frame);
#   "z-or-x": world z, or world x when u x z (nearly) vanishes (the built-in brain's arcs).

_X = np.array([1.0, 0.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])
CHORD_HELPERS = ("z", "least", "z-or-x")


def chord_axis(entry: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, float]:
    """(u ndarray(3), D): the unit vector entry -> target and their distance (mm).

    Raises ValueError when the two points coincide.
    """
    chord = np.asarray(target, dtype=float) - np.asarray(entry, dtype=float)
    length = float(np.linalg.norm(chord))
    if length <= 0:
        raise ValueError("entry and target coincide")
    return chord / length, length


def chord_frame(entry: np.ndarray, target: np.ndarray, helper: str):
    """(u, a, b, D): the right-handed orthonormal frame of the chord entry -> target
    (ndarray(3) each) and its length D (mm); ``helper`` picks the axis a is built from."""
    u, length = chord_axis(entry, target)
    if helper == "z":
        a = np.cross(u, _Z if abs(u[2]) < 0.9 else _X)
    elif helper == "least":
        a = np.cross(u, np.eye(3)[int(np.argmin(np.abs(u)))])
    elif helper == "z-or-x":
        a = np.cross(u, _Z)
        if np.linalg.norm(a) < 1e-6:
            a = np.cross(u, _X)
    else:
        raise ValueError(f"unknown helper axis rule {helper!r}; one of {', '.join(CHORD_HELPERS)}")
    a /= np.linalg.norm(a)
    return u, a, np.cross(u, a), length


def chord_transform(entry: np.ndarray, target: np.ndarray, helper: str) -> np.ndarray:
    """ndarray(4,4) local->world: origin at entry, local x along entry -> target, y = a, z = b."""
    u, a, b, _ = chord_frame(entry, target, helper)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([u, a, b])
    T[:3, 3] = entry
    return T
