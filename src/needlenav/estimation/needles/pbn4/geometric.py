"""Geometric centre-line pose of the four-segment PBN (thesis §4.3.2), the EKF's yardstick.

Per sample k (offline: the whole log is known):

1. *Side by side?* The four current sensor positions must lie within ``pair_tol_mm``
   of one plane orthogonal to the insertion direction (their depths along v differ by at
   most that much). Otherwise the cross-section of the needle is not defined — the
   thesis: "impossible to define the geometrical pose when the 4 segments are not
   completely paired side by side" — and the sample is reported undefined for every
   segment (``defined = False``), as it is when a sensor is missing at k.
2. *Insertion direction v*: from the centre of the four sensors c_k to the mean centre
   over the next 12.5 mm of insertion (the sPBN method's window, 4.42-4.43); near the end
   of the log, from the mean over the previous 12.5 mm to c_k.
3. *Plane* Q_k through c_k orthogonal to v (4.44). Each sensor's trace is intersected
   with Q_k at the crossing nearest in time to k (linear between samples); no crossing
   within the window -> undefined.
4. *Frame*: origin the centre-line point c = mean of the four intersections; x = v; y
   along the projection of (I_4 - c) on Q_k, toward sensor 4's lumen; z = x cross y
   (toward sensor 1, whose lumen is on +z in the model's layout, so the frame is the tip
   frame of :mod:`.model` up to the segments' own roll).

Per sample the result says whether the pose is defined and, if not, why (``REASONS``;
the ``geometric_reason`` column of the track).

Each defined segment i is given the pose (q_i(k) - R d_i, R) — its current sensor reading
moved back by its lumen offset d_i, with the one centre-line orientation R (the method has
no per-segment orientation; the thesis says so too). Orientation and roll are comparable
with each segment's truth; the roll of R is the XZY Euler roll of the metrics module.
"""

from __future__ import annotations

import numpy as np

from ....geometry.frames import apply_inverse_transform, apply_transform, rotate_frames_inverse
from ....geometry.rotations import rotation_to_quaternion
from ...data import EstimationParams, GeometricResult, InsertionLog, PoseTrack
from ...metrics import euler_angles_deg
from .model import N_SEG

WINDOW_MM = 12.5
PAIR_TOL_MM = 2.5   # one needle diameter
#: why a sample has no pose: code (the ``geometric_reason`` column) -> text
REASONS = {0: "defined", 1: "a sensor is missing", 2: "too little insertion to define the direction",
           3: "no insertion direction", 4: "segments not side by side",
           5: "a sensor trace does not cross the plane", 6: "sensor 4 on the centre line"}
_CODE = {v: k for k, v in REASONS.items()}


def _crossing(trace: np.ndarray, ok: np.ndarray, c: np.ndarray, v: np.ndarray, k: int, lo: int, hi: int):
    """Point where ``trace`` crosses the plane (c, v) nearest in time to k, or None."""
    d = (trace - c) @ v
    best = None
    for j in range(lo, hi):
        if not (ok[j] and ok[j + 1]):
            continue
        a, b = d[j], d[j + 1]
        if a == 0.0:
            cand = (abs(j - k), trace[j])
        elif a * b < 0.0:
            f = a / (a - b)
            cand = (abs(j + f - k), trace[j] + f * (trace[j + 1] - trace[j]))
        else:
            continue
        if best is None or cand[0] < best[0]:
            best = cand
    return None if best is None else best[1]


def geometric_poses(sensors: np.ndarray, valid: np.ndarray, depth: np.ndarray, offsets: np.ndarray,
                    pair_tol_mm: float = PAIR_TOL_MM, window_mm: float = WINDOW_MM):
    """Centre-line method on sensor traces in one frame.

    sensors ndarray(T, 4, 3) mm, valid ndarray(T, 4) bool, depth ndarray(T) (rear insertion,
    mm), offsets ndarray(4, 3). Returns (tips ndarray(T, 4, 3), R ndarray(T, 3, 3),
    defined ndarray(T) bool, reason list[str]) — NaN where undefined.
    """
    T = sensors.shape[0]
    allv = valid.all(axis=1)
    centre = _centres(sensors, valid)
    tips = np.full((T, N_SEG, 3), np.nan)
    rot = np.full((T, 3, 3), np.nan)
    defined = np.zeros(T, dtype=bool)
    reason = ["" for _ in range(T)]
    for k in range(T):
        out = pose_at(k, sensors, valid, allv, centre, depth, offsets, pair_tol_mm, window_mm, causal=False)
        if isinstance(out, str):
            reason[k] = out
            continue
        tips[k], rot[k] = out
        defined[k] = True
    return tips, rot, defined, reason


def _centres(sensors, valid):
    allv = valid.all(axis=1)
    return np.where(allv[:, None], np.nanmean(np.where(valid[..., None], sensors, np.nan), axis=1), np.nan)


def pose_at(k, sensors, valid, allv, centre, depth, offsets, pair_tol_mm=PAIR_TOL_MM, window_mm=WINDOW_MM,
            causal=False):
    """(tips ndarray(4, 3), R ndarray(3, 3)) of row k, or the reason it is undefined (str).

    ``causal=False`` is the thesis's offline method (module docstring). ``causal=True`` (the
    on-line form, :class:`OnlineGeometricPbn4`) looks at rows <= k only: the direction from
    the mean centre of the past 12.5 mm to c_k (the offline method's own fallback at the end
    of a log), each sensor's crossing of the plane nearest in time among the past samples,
    and, when its trace has not crossed the plane yet (the sensor is still a little behind
    it), its current sample projected on the plane."""
    if not allv[k]:
        return "a sensor is missing"
    c = centre[k]
    fut = None if causal else allv & (depth > depth[k]) & (depth <= depth[k] + window_mm)
    if fut is not None and fut.sum() >= 2:
        v = centre[fut].mean(axis=0) - c
    else:
        past = allv & (depth < depth[k]) & (depth >= depth[k] - window_mm)
        if causal:
            past[k + 1:] = False
        if past.sum() < 2:
            return "too little insertion to define the direction"
        v = c - centre[past].mean(axis=0)
    nv = np.linalg.norm(v)
    if nv < 1e-9:
        return "no insertion direction"
    v = v / nv
    spread = (sensors[k] - c) @ v
    if spread.max() - spread.min() > pair_tol_mm:
        return "segments not side by side"
    T = sensors.shape[0] if not causal else k + 1
    win = np.flatnonzero(np.abs(depth[:T] - depth[k]) <= window_mm)
    lo, hi = int(win[0]), int(min(win[-1], T - 1))
    pts = []
    for i in range(N_SEG):
        p = _crossing(sensors[:, i], valid[:, i], c, v, k, lo, hi)
        if p is None and causal:
            # not crossed yet: the current sample projected on the plane (extending the line
            # through two samples 0.1 mm apart would multiply their noise)
            p = sensors[k, i] - ((sensors[k, i] - c) @ v) * v
        if p is None:
            return "a sensor trace does not cross the plane"
        pts.append(p)
    pts = np.array(pts)
    cl = pts.mean(axis=0)
    y = pts[3] - cl
    y = y - (y @ v) * v
    ny = np.linalg.norm(y)
    if ny < 1e-9:
        return "sensor 4 on the centre line"
    y /= ny
    z = np.cross(v, y)
    R = np.stack([v, y, z], axis=1)
    return sensors[k] - offsets @ R.T, R


def run_geometric_pbn4(log: InsertionLog, params: EstimationParams):
    """The registry's ``run_geometric`` for "pbn4": a :class:`GeometricResult` (tracker frame)."""
    M = np.asarray(params.insertion_frame, dtype=float)
    sens = apply_transform(M, np.where(log.valid[..., None], log.sensors, 0.0))
    sens[~log.valid] = np.nan
    depth = log.lengths.min(axis=1) - log.lengths[0].min()
    tips, rot, defined, reason = geometric_poses(sens, log.valid, depth, np.asarray(params.sensor_offsets_mm, float))
    code = np.array([_CODE[r or "defined"] for r in reason], dtype=float)
    T = len(log)
    pos_tr = apply_inverse_transform(M, tips)
    quat = np.full((T, N_SEG, 4), np.nan)
    roll = np.full((T, N_SEG), np.nan)
    if defined.any():
        q = rotation_to_quaternion(rotate_frames_inverse(M, rot[defined]))
        quat[defined] = q[:, None, :]
        roll[defined] = euler_angles_deg(rotation_to_quaternion(rot[defined]))[:, None, 0]
    track = PoseTrack(t=log.t, position=pos_tr, quaternion=quat, roll_deg=roll,
                      pos_std_mm=np.full((T, N_SEG), np.nan),
                      extras={"geometric_defined": defined.astype(float), "geometric_reason": code})
    return GeometricResult(track=track, defined=np.repeat(defined[:, None], N_SEG, axis=1))


class OnlineGeometricPbn4:
    """The causal geometric pose (:func:`pose_at` with ``causal=True``) one row at a time:
    ``step(t, lengths, sensors, directions=None) -> StepEstimate`` (tracker frame; NaN where
    undefined, extras ``geometric_defined`` and ``geometric_reason``; k None). Its batch
    twin is :func:`run_geometric_online`."""

    def __init__(self, params: EstimationParams):
        from ...online import RowChecker
        self.params = params
        self.rows = RowChecker(N_SEG)
        self.M = np.asarray(params.insertion_frame, dtype=float)
        self.offsets = np.asarray(params.sensor_offsets_mm, float)
        self.sens = np.full((64, N_SEG, 3), np.nan)
        self.valid = np.zeros((64, N_SEG), dtype=bool)
        self.depth = np.zeros(64)
        self.centre = np.full((64, 3), np.nan)
        self.k = 0
        self.l0 = None

    def _grow(self):
        n = self.depth.shape[0]
        self.sens = np.concatenate([self.sens, np.full((n, N_SEG, 3), np.nan)])
        self.valid = np.concatenate([self.valid, np.zeros((n, N_SEG), dtype=bool)])
        self.depth = np.concatenate([self.depth, np.zeros(n)])
        self.centre = np.concatenate([self.centre, np.full((n, 3), np.nan)])

    def step(self, t, lengths, sensors, directions=None):
        from ...online import StepEstimate
        row = self.rows.row(t, lengths, sensors, directions)
        k = self.k
        if k == self.depth.shape[0]:
            self._grow()
        s = apply_transform(self.M, np.where(row.valid[0][:, None], row.sensors[0], 0.0))
        s[~row.valid[0]] = np.nan
        self.sens[k], self.valid[k] = s, row.valid[0]
        if self.l0 is None:
            self.l0 = float(row.lengths[0].min())
        self.depth[k] = float(row.lengths[0].min()) - self.l0
        self.centre[k] = _centres(s[None], row.valid[0][None])[0]
        self.k = k + 1
        n = k + 1
        out = pose_at(k, self.sens[:n], self.valid[:n], self.valid[:n].all(axis=1), self.centre[:n],
                      self.depth[:n], self.offsets, causal=True)
        pos = np.full((N_SEG, 3), np.nan)
        quat = np.full((N_SEG, 4), np.nan)
        roll = np.full(N_SEG, np.nan)
        ok = not isinstance(out, str)
        if ok:
            tips, R = out
            pos = apply_inverse_transform(self.M, tips)
            quat[:] = rotation_to_quaternion(rotate_frames_inverse(self.M, R[None]))[0]
            roll[:] = euler_angles_deg(rotation_to_quaternion(R[None]))[0, 0]
        return StepEstimate(t=float(row.t[0]), position=pos, quaternion=quat, roll_deg=roll,
                            pos_std_mm=np.full(N_SEG, np.nan), k=None,
                            extras={"geometric_defined": float(ok),
                                    "geometric_reason": float(_CODE["defined" if ok else out])})


def run_geometric_online(log: InsertionLog, params: EstimationParams) -> GeometricResult:
    """The causal geometric pose over a whole log: the loop over :class:`OnlineGeometricPbn4`."""
    from ...online import run_online, track_of
    track = track_of(run_online(OnlineGeometricPbn4(params), log))
    defined = track.extras["geometric_defined"] > 0
    return GeometricResult(track=track, defined=np.repeat(defined[:, None], N_SEG, axis=1))
