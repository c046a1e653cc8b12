"""Pose-estimation metrics of the thesis (§4.3.1): E_t, E_r per Euler angle, convergence length.

* E_t — Euclidean distance between true and estimated segment tip positions (mm).
* E_r — absolute error of each Euler angle, wrapped to [0, 180] deg. The angles are those
  of the model's own composition, ``R = R_x(phi) R_z(psi) R_y(theta)`` (sPBN: 4.11-4.12
  with theta = 0; PBN: 4.26 and 4.32), i.e. scipy's intrinsic ``"XZY"`` sequence giving
  (roll phi, yaw psi, pitch theta). The thesis names the three angles but not the
  sequence; this one makes roll equal the torsion state exactly.
* roll error — the torsion error ``wrap(phi_est - phi_true)`` in (-180, 180] deg
  (:func:`needlenav.geometry.rotations.wrap_deg`).
* orientation error — geodesic angle of ``R_true^T R_est`` (deg), sequence-free
  (:func:`needlenav.geometry.rotations.orientation_error_deg`, imported here).
* convergence length — the insertion depth (mm from the first row) after which the roll
  error stays within a tolerance (5 deg) to the end of the log; ``inf`` if the last sample
  is outside it.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry.rotations import orientation_error_deg, wrap_deg

__all__ = ["EULER_SEQ", "position_error", "euler_angles_deg", "angle_errors_deg", "orientation_error_deg",
           "roll_error_deg", "convergence_length"]

EULER_SEQ = "XZY"  # intrinsic: R = Rx(roll) Rz(yaw) Ry(pitch)


def position_error(est_pos: np.ndarray, true_pos: np.ndarray) -> np.ndarray:
    """E_t ndarray(...) mm for positions ndarray(..., 3)."""
    return np.linalg.norm(np.asarray(est_pos) - np.asarray(true_pos), axis=-1)


def euler_angles_deg(quat_wxyz: np.ndarray) -> np.ndarray:
    """(roll, yaw, pitch) ndarray(..., 3) in degrees from quaternions ndarray(..., 4) (w first)."""
    q = np.asarray(quat_wxyz, dtype=float)
    shape = q.shape[:-1]
    flat = q.reshape(-1, 4)
    out = np.full((flat.shape[0], 3), np.nan)
    ok = np.isfinite(flat).all(axis=1)
    if ok.any():
        r = Rotation.from_quat(flat[ok], scalar_first=True)
        out[ok] = r.as_euler(EULER_SEQ, degrees=True)
    return out.reshape(shape + (3,))


def angle_errors_deg(est_quat: np.ndarray, true_quat: np.ndarray) -> dict:
    """E_r per angle: {"roll", "yaw", "pitch"} -> |wrapped error| ndarray(...) in degrees."""
    e = euler_angles_deg(est_quat)
    t = euler_angles_deg(true_quat)
    d = np.abs(wrap_deg(e - t))
    return {"roll": d[..., 0], "yaw": d[..., 1], "pitch": d[..., 2]}


def roll_error_deg(est_roll_deg, true_roll_deg) -> np.ndarray:
    """Torsion error wrap(est - true) in (-180, 180] deg."""
    return wrap_deg(np.asarray(est_roll_deg) - np.asarray(true_roll_deg))


def convergence_length(depth_mm: np.ndarray, err_deg: np.ndarray, tol_deg: float = 5.0) -> float:
    """Depth (mm from the first sample) after which ``|err| <= tol`` to the end; inf if never.

    depth_mm ndarray(T) non-decreasing insertion depth; err_deg ndarray(T) (NaN = undefined,
    counted as outside the tolerance).
    """
    depth = np.asarray(depth_mm, dtype=float)
    bad = ~(np.abs(np.asarray(err_deg, dtype=float)) <= tol_deg)
    if not bad.any():
        return 0.0
    last_bad = int(np.flatnonzero(bad)[-1])
    if last_bad == depth.shape[0] - 1:
        return float("inf")
    return float(depth[last_bad + 1] - depth[0])
