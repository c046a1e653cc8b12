"""The offline geometric (cross-plane) pose method of the thesis, eqs. (4.42)-(4.47).

For segment A at sample k (and symmetrically for B) with sensor point P_k:

1. (4.42)-(4.43) direction v = unit(P_bar - P_k), P_bar the mean of the *future* samples
   of the same sensor over the next ``window_mm`` of insertion. The thesis uses n = 25
   samples at 2 Hz and 1 mm/s, i.e. 12.5 mm; we define the window by insertion depth
   (rear encoder length) so it means the same at any sample rate (125 samples at 10 Hz).
2. (4.44) the cross-plane Q_k through P_k with normal v.
3. (4.45)-(4.46) the other sensor's sample closest to Q_k over the whole log, i.e.
   argmin_i |v . (P_i^other - P_k)| — (4.45) is garbled in the thesis (it dots the
   difference with P_k); the distance to the plane is what the text describes.
4. (4.47) its projection P_hat on Q_k gives x = v, y = unit(P_hat - P_k), z = x × y.

On line (:class:`OnlineGeometricSpbn`, ``make_online(params, "geometric")``) only rows <= k
exist, so the causal variant (:func:`causal_frame`) takes v = unit(P_k - P_bar) with P_bar the
mean of the *past* samples over the previous ``window_mm`` (the same window behind instead of
ahead) and searches the other sensor's samples of rows <= k only. The rear segment's plane
has been crossed by the leader's past trace, so its pose is as defined as offline; the
leader's plane has not been reached by the rear yet, so the leader's pose is undefined
unless the segments are within ``plane_tol_mm`` of each other — the method's causal limit,
not a defect of the port. :func:`run_geometric_online` is the loop over the step.

Where it cannot define a pose (``defined`` False, NaN in the track): fewer than 3
future samples in the window (the end of the insertion), |P_bar - P_k| < 1 mm, the
other sensor's trace never comes within ``plane_tol_mm`` of Q_k (the segments are not
side by side: the leader's tip beyond the rear's final depth), |P_hat - P_k| < 0.2 mm,
or the sensor sample itself is missing.

The frame (x, y, z) is the *sensor's* frame, its y pointing at the other segment. In the
model's tip frame that direction is the angle alpha of (offset_other - offset_self) in
the tip's y-z plane (the segments are side by side, so their tip frames nearly agree),
hence R_tip = [x y z] R_x(-alpha) and the tip position P_k - R_tip offset_self. The
method works in the insertion frame (M of the parameters) and reports in the tracker frame.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ....geometry.frames import apply_transform, rotate_frames_inverse
from ....geometry.rotations import rot_x, rotation_to_quaternion
from ...data import EstimationParams, GeometricResult, InsertionLog, PoseTrack
from ...metrics import EULER_SEQ

WINDOW_MM = 12.5

def geometric_frames(points, valid, other_points, other_valid, depth, window_mm=WINDOW_MM,
                     plane_tol_mm=1.0):
    """Cross-plane frames of one sensor: (R ndarray(T, 3, 3) sensor frames, defined ndarray(T))."""
    T = points.shape[0]
    R = np.full((T, 3, 3), np.nan)
    defined = np.zeros(T, dtype=bool)
    P = np.where(valid[:, None], points, 0.0)
    csum = np.concatenate([np.zeros((1, 3)), np.cumsum(P, axis=0)])
    ccount = np.concatenate([[0], np.cumsum(valid.astype(int))])
    end = np.searchsorted(depth, depth + window_mm, side="right")  # samples k+1 .. end-1
    Q = other_points[other_valid]
    for k in range(T):
        if not valid[k]:
            continue
        n = ccount[end[k]] - ccount[k + 1]
        if n < 3:
            continue
        pbar = (csum[end[k]] - csum[k + 1]) / n
        d = pbar - points[k]
        dn = np.linalg.norm(d)
        if dn < 1.0:
            continue
        v = d / dn
        dist = (Q - points[k]) @ v
        i = int(np.argmin(np.abs(dist)))
        if abs(dist[i]) > plane_tol_mm:
            continue
        phat = Q[i] - dist[i] * v
        yv = phat - points[k]
        yn = np.linalg.norm(yv)
        if yn < 0.2:
            continue
        y = yv / yn
        z = np.cross(v, y)
        R[k] = np.stack([v, y, z], axis=1)
        defined[k] = True
    return R, defined


def run_geometric_spbn(log: InsertionLog, params: EstimationParams, window_mm: float = WINDOW_MM):
    """The geometric baseline on a 2-segment log; returns a :class:`GeometricResult`."""
    M = np.asarray(params.insertion_frame, dtype=float)
    Rm, tm = M[:3, :3], M[:3, 3]
    pts = apply_transform(M, np.nan_to_num(log.sensors))
    depth = log.lengths.min(axis=1)
    offsets = np.asarray(params.sensor_offsets_mm, dtype=float)
    T = len(log)
    pos = np.full((T, 2, 3), np.nan)
    quat = np.full((T, 2, 4), np.nan)
    roll = np.full((T, 2), np.nan)
    defined = np.zeros((T, 2), dtype=bool)
    for i in range(2):
        o = 1 - i
        Rs, ok = geometric_frames(pts[:, i], log.valid[:, i], pts[:, o], log.valid[:, o], depth, window_mm)
        rel = offsets[o] - offsets[i]
        alpha = np.arctan2(rel[2], rel[1])
        Rtip = Rs[ok] @ rot_x(-alpha)
        ptip = pts[ok, i] - np.einsum("tij,j->ti", Rtip, offsets[i])
        # Rm^T (p - t) row-wise, as a matrix product (frames.apply_inverse_transform's einsum
        # rounds differently; this baseline's numbers are kept as they were)
        pos[ok, i] = (ptip - tm) @ Rm
        if ok.any():
            quat[ok, i] = rotation_to_quaternion(rotate_frames_inverse(M, Rtip))
            roll[ok, i] = Rotation.from_matrix(Rtip).as_euler(EULER_SEQ, degrees=True)[:, 0]
        defined[:, i] = ok
    track = PoseTrack(t=log.t.copy(), position=pos, quaternion=quat, roll_deg=roll, pos_std_mm=None,
                      extras={"1_defined": defined[:, 0].astype(float), "2_defined": defined[:, 1].astype(float)})
    return GeometricResult(track=track, defined=defined)


def causal_frame(k, points, valid, other_points, other_valid, depth, window_mm=WINDOW_MM, plane_tol_mm=1.0):
    """The sensor frame ndarray(3, 3) at row k from rows <= k only (module docstring), or None.
    points/other_points ndarray(>=k+1, 3), valid/other_valid ndarray(>=k+1) bool, depth ndarray(>=k+1)."""
    if not valid[k]:
        return None
    past = valid[:k] & (depth[:k] >= depth[k] - window_mm)
    if past.sum() < 3:
        return None
    d = points[k] - points[:k][past].mean(axis=0)
    dn = np.linalg.norm(d)
    if dn < 1.0:
        return None
    v = d / dn
    Q = other_points[:k + 1][other_valid[:k + 1]]
    if Q.shape[0] == 0:
        return None
    dist = (Q - points[k]) @ v
    i = int(np.argmin(np.abs(dist)))
    if abs(dist[i]) > plane_tol_mm:
        return None
    yv = Q[i] - dist[i] * v - points[k]
    yn = np.linalg.norm(yv)
    if yn < 0.2:
        return None
    y = yv / yn
    return np.stack([v, y, np.cross(v, y)], axis=1)


class OnlineGeometricSpbn:
    """The causal geometric pose of the two-segment needle one row at a time (module
    docstring): ``step(t, lengths, sensors, directions=None) -> StepEstimate`` (tracker frame,
    NaN where undefined, extras ``1_defined``, ``2_defined``; k None)."""

    def __init__(self, params: EstimationParams, window_mm: float = WINDOW_MM):
        from ...online import RowChecker
        self.rows = RowChecker(2)
        self.params = params
        self.M = np.asarray(params.insertion_frame, dtype=float)
        self.offsets = np.asarray(params.sensor_offsets_mm, dtype=float)
        self.window = float(window_mm)
        self.pts = np.zeros((64, 2, 3))
        self.valid = np.zeros((64, 2), dtype=bool)
        self.depth = np.zeros(64)
        self.k = 0

    def step(self, t, lengths, sensors, directions=None):
        from ...online import StepEstimate
        row = self.rows.row(t, lengths, sensors, directions)
        k = self.k
        if k == self.depth.shape[0]:
            self.pts = np.concatenate([self.pts, np.zeros_like(self.pts)])
            self.valid = np.concatenate([self.valid, np.zeros_like(self.valid)])
            self.depth = np.concatenate([self.depth, np.zeros_like(self.depth)])
        self.pts[k] = apply_transform(self.M, np.nan_to_num(row.sensors[0]))
        self.valid[k] = row.valid[0]
        self.depth[k] = float(row.lengths[0].min())
        self.k = n = k + 1
        pos = np.full((2, 3), np.nan)
        quat = np.full((2, 4), np.nan)
        roll = np.full(2, np.nan)
        ok = np.zeros(2, dtype=bool)
        Rm, tm = self.M[:3, :3], self.M[:3, 3]
        for i in range(2):
            o = 1 - i
            Rs = causal_frame(k, self.pts[:n, i], self.valid[:n, i], self.pts[:n, o], self.valid[:n, o],
                              self.depth[:n], self.window)
            if Rs is None:
                continue
            rel = self.offsets[o] - self.offsets[i]
            Rtip = Rs @ rot_x(-np.arctan2(rel[2], rel[1]))
            pos[i] = (self.pts[k, i] - Rtip @ self.offsets[i] - tm) @ Rm
            quat[i] = rotation_to_quaternion(rotate_frames_inverse(self.M, Rtip[None]))[0]
            roll[i] = Rotation.from_matrix(Rtip).as_euler(EULER_SEQ, degrees=True)[0]
            ok[i] = True
        return StepEstimate(t=float(row.t[0]), position=pos, quaternion=quat, roll_deg=roll,
                            pos_std_mm=np.full(2, np.nan), k=None,
                            extras={"1_defined": float(ok[0]), "2_defined": float(ok[1])})


def run_geometric_online(log: InsertionLog, params: EstimationParams) -> GeometricResult:
    """The causal geometric pose over a whole log: the loop over :class:`OnlineGeometricSpbn`."""
    from ...online import run_online, track_of
    track = track_of(run_online(OnlineGeometricSpbn(params), log))
    defined = np.stack([track.extras["1_defined"] > 0, track.extras["2_defined"] > 0], axis=1)
    return GeometricResult(track=track, defined=defined)
