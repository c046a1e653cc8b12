"""The true four-segment needle of the closed loop (CONTRACTS §6), stepped from commanded lengths.

:class:`TrueNeedle` is the needle the controller drives: each :meth:`TrueNeedle.advance`
takes the commanded segment lengths u ndarray(4) (mm) and the sample time dt (s), moves the
segments, and integrates the true pose of thesis §4.2.2 with the torsion of §4.3.1 —
disobeying the filters' model as a :class:`needlenav.estimation.mismatch.Mismatch` says.
It is the batch simulator (:mod:`.simulate`) run one sample at a time: both call the same
step functions, so stepping a :class:`TrueNeedle` through a batch simulation's lengths at
its sample times reproduces that simulation's truth (tests/test_pbn4_truth.py) — one
physics, two drivers.

One sample, in order (insertion frame; ``needle`` is the *nominal* needle the filter gets):

1. Saturation, command side. |delta| <= ``max_offset_mm`` (20 mm, CONTRACTS §6) for each
   pair (1, 3) and (2, 4): a command whose lead l_a - l_b exceeds it has its *leading*
   segment pulled back to l_b + 20 mm (the lagging one, which carries the cruise, is kept).
   The saturated command is what the actuators receive (:attr:`TrueNeedle.commanded`), so
   the actual offsets never exceed the limit either (the lag below is a convex average of
   its input).
2. Actuation lag (:meth:`Mismatch.lag_step`): the actual lengths l follow the command
   through tau l' = u - l, the command moving linearly from the previous sample's to this
   one over dt (the robot's interpolation between set-points) — solved exactly:
   l = u - tau g + (l_prev - u_prev + tau g) e^{-dt/tau}, g = (u - u_prev)/dt. Without lag
   l = u. :attr:`TrueNeedle.lengths` are these actual lengths: the encoders read where the
   segments are (unlike the batch simulator, whose log holds the commands).
3. Kinematics (4.24), :func:`.simulate.rear_step`: classical RK4 in the rear's arc length
   l_r = min_i l_i, ``substeps`` (4) steps per sample, the offsets delta_V = l1 - l3,
   delta_H = l2 - l4 linear between samples; steering coefficient
   k_true(s) = f_k k (1 + a sin(2 pi s / P + p0)) at each stage's depth s (mismatch
   steering ×f_k, curvature vs depth ±a).
4. Torsion (4.40)-(4.41), :class:`.simulate.FrontTwist` with the law's amplitude ×f_t
   (:meth:`Mismatch.torsion_params`): the leaders' increments, driven by
   ``sign_i delta_t,i`` (:func:`.simulate.torsion_drive`) at this sample's pose, build the
   twist Phi at the front, counted per mm of the front's advance; every segment has the
   twist the front had at its depth (follow-the-leader). The batch's
   :func:`.simulate.torsion_field` is a loop of the same ``FrontTwist.step`` over the rows,
   and a row uses only the previous row and the history laid down so far — so the
   causal, sample-by-sample torsion here is the batch's, term for term.
5. Slip (:meth:`Mismatch.slip_step`): a segment behind the front adds
   sigma_s sqrt(dl_i) z_i to its own random walk w_i (z ~ N(0, 1) from ``rng``, four per
   sample whether used or not, and four at construction for the first row — the same
   stream :func:`needlenav.estimation.mismatch.slip_walk` draws, so with ``rng`` =
   :func:`~needlenav.estimation.mismatch.child_rng` of a seed the slip equals the batch
   simulator's for that seed). phi_i = (Phi(l_i) + phi_0) + w_i, phi_0 the initial twist.
6. Tip poses (4.27)-(4.32), :func:`.simulate.row_truth`, with this sample's k_true(l_r);
   mapped to the tracker frame by ``tracker_from_insertion`` A (p_tr = A p_ins,
   R_tr = A_R R_ins).

The needle starts flush (every l_i = 0) at the insertion-frame origin heading +x
(CONTRACTS §4), at time 0.

Centre line. :meth:`TrueNeedle.centreline` is the track of the leading tip — the segment
tip furthest along the centre line, i.e. with the largest arc position
s_i = l_r + delta_t,i — which is where the needle has cut tissue. A point is recorded when
that arc position exceeds the last recorded one (the origin first), so the track is
monotone in depth: a pause adds nothing and a withdrawal leaves the path already cut (the
clearance of a withdrawn-and-reinserted needle along a new path is not modelled).

Not modelled here: sensor dropouts (the caller can blank samples) and 5-DoF axes.

Cost (measured, CPU time, warm): ~0.15 ms per :meth:`~TrueNeedle.advance` without
mismatch, ~0.22 ms with the nominal or severe preset (the depth-varying k is evaluated at
the 9 distinct RK4 stage depths of a sample); :meth:`~TrueNeedle.tips` plus
:meth:`~TrueNeedle.sense` ~0.04 ms. :meth:`~TrueNeedle.truth_row` costs ~0.2 ms (the
quaternion conversion's fixed overhead); :meth:`~TrueNeedle.truth_track` converts all rows
in one call (~6 ms for 1000 rows).
"""

from __future__ import annotations

import math

import numpy as np

from ....errors import BadInputError
from ....geometry.frames import apply_transform, rotate_frames_inverse
from ....geometry.rotations import rotation_to_quaternion
from ...data import PoseTrack
from ...mismatch import NONE as NO_MISMATCH
from ...mismatch import Mismatch
from ..torsion import TorsionParams
from .model import IDT, N_SEG, Pbn4Needle
from .simulate import FrontTwist, rear_step, row_truth, torsion_drive

#: the closed loop's needle (CONTRACTS §6): radius 1.25 mm, k = 9.25e-4 mm^-2 (Table 4.1's
#: largest), default sensor offsets — the nominal needle the filter and the truth share
LOOP_NEEDLE = Pbn4Needle(radius_mm=1.25, k=9.25e-4)
#: |delta_V|, |delta_H| limit of the loop's needle (mm), CONTRACTS §6
MAX_OFFSET_MM = 20.0
#: columns of :meth:`TrueNeedle.truth_row` per segment i (CONTRACTS §4 truth.csv)
POSE_FIELDS = ("x", "y", "z", "qw", "qx", "qy", "qz", "roll_deg")


def saturate_offsets(lengths: np.ndarray, max_offset_mm: float = MAX_OFFSET_MM) -> tuple[np.ndarray, bool]:
    """Lengths ndarray(4) with |l1 - l3|, |l2 - l4| <= ``max_offset_mm``: in a pair beyond
    the limit the leading segment is pulled back to the lagging one + the limit (the
    lagging segment is kept). Returns (lengths, whether anything was changed)."""
    out = lengths
    changed = False
    for a, b in ((0, 2), (1, 3)):
        d = out[a] - out[b]
        if abs(d) > max_offset_mm:
            if not changed:
                out = out.copy()
                changed = True
            if d > 0:
                out[a] = out[b] + max_offset_mm
            else:
                out[b] = out[a] + max_offset_mm
    return out, changed


def _rigid(A, name: str) -> np.ndarray:
    A = np.asarray(A, dtype=float)
    if A.shape != (4, 4) or not np.all(np.isfinite(A)):
        raise BadInputError(f"{name} must be a finite 4x4 matrix, got shape {A.shape}")
    R = A[:3, :3]
    if (not np.allclose(A[3], [0.0, 0.0, 0.0, 1.0], atol=0.0) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6)
            or np.linalg.det(R) < 0):
        raise BadInputError(f"{name} must be a rigid transform (rotation, translation, last row 0 0 0 1)")
    return A.copy()


class TrueNeedle:
    """The true four-segment PBN, stepped by :meth:`advance` (module docstring).

    needle: the nominal :class:`.model.Pbn4Needle` (k, eps, sensor offsets) the filter also
    gets; the truth applies ``mismatch`` to it. tracker_from_insertion ndarray(4, 4): rigid
    A with p_tracker = A p_insertion (``params.toml``'s ``[frame] insertion_frame`` is its
    inverse, :attr:`insertion_frame`). rng: Generator (or seed) for the slip random walk,
    the truth's only randomness (``np.random.default_rng`` once); give it its own stream
    — ``mismatch.child_rng(seed)``, as the batch simulator does — so the sensor noise
    drawn from ``seed`` is the same with and without slip.
    Keyword-only: ``max_offset_mm`` (20), ``torsion`` (the nominal law, Table 4.1),
    ``initial_twist_deg`` (a common start roll, 0), ``substeps`` (RK4 steps per sample, 4).
    """

    def __init__(self, needle: Pbn4Needle, mismatch: Mismatch = NO_MISMATCH, tracker_from_insertion=None,
                 rng=None, *, max_offset_mm: float = MAX_OFFSET_MM, torsion: TorsionParams = TorsionParams(),
                 initial_twist_deg: float = 0.0, substeps: int = 4):
        if not isinstance(needle, Pbn4Needle):
            raise BadInputError(f"needle must be a Pbn4Needle, got {type(needle).__name__}")
        if not isinstance(mismatch, Mismatch):
            raise BadInputError(f"mismatch must be a Mismatch, got {type(mismatch).__name__}")
        if not (max_offset_mm > 0 and math.isfinite(max_offset_mm)):
            raise BadInputError(f"max_offset_mm must be a finite number > 0, got {max_offset_mm!r}")
        if not (isinstance(substeps, int) and substeps >= 1):
            raise BadInputError(f"substeps must be an integer >= 1, got {substeps!r}")
        self.needle = needle
        self.mismatch = mismatch
        self.max_offset_mm = float(max_offset_mm)
        self.substeps = substeps
        A = np.eye(4) if tracker_from_insertion is None else tracker_from_insertion
        self._A = _rigid(A, "tracker_from_insertion")
        M = np.eye(4)
        M[:3, :3] = self._A[:3, :3].T
        M[:3, 3] = -self._A[:3, :3].T @ self._A[:3, 3]
        self._M = M
        self._rng = np.random.default_rng(rng)
        self._eps = needle.eps
        self._offs = needle.offsets()
        self._k = mismatch.true_k(needle.k)
        self._k_factor = mismatch.curvature_factor if mismatch.varies_with_depth else None
        self._slip = mismatch.slip_deg_per_sqrt_mm != 0.0
        self._twist0 = math.radians(initial_twist_deg)
        self._t = 0.0
        self._L = np.zeros(N_SEG)
        self._u = np.zeros(N_SEG)
        self._y = np.zeros(5)
        self._twist = FrontTwist(self._L, mismatch.torsion_params(torsion))
        self._w = np.zeros(N_SEG)
        self.saturated = False
        phi = np.zeros(N_SEG) + self._twist0
        if self._slip:
            self._rng.standard_normal(N_SEG)     # the first row's draws (slip_walk's stream)
            phi = phi + self._w
        self._set_row(phi)
        # the track in the insertion frame, mapped on request (one transform per call, not per step)
        self._track = [self._lead_point_insertion()]
        self._track_s = [self._lead_arc()]
        # every sample's truth (insertion frame; the arrays are never mutated, so references)
        self._hist = [self._sample()]

    # ------------------------------------------------------------------ stepping
    def advance(self, commanded_lengths: np.ndarray, dt: float) -> None:
        """Move to the commanded lengths ndarray(4) (mm) over ``dt`` seconds (module docstring,
        steps 1-6). BadInputError for a command of the wrong shape or not finite, or dt <= 0."""
        u = np.array(commanded_lengths, dtype=float)
        if u.shape != (N_SEG,) or not np.all(np.isfinite(u)):
            raise BadInputError(f"commanded_lengths must be 4 finite lengths (mm), got {commanded_lengths!r}")
        if not (dt > 0 and math.isfinite(dt)):
            raise BadInputError(f"dt must be a finite number of seconds > 0, got {dt!r}")
        u, self.saturated = saturate_offsets(u, self.max_offset_mm)
        L_prev = self._L
        L = self.mismatch.lag_step(L_prev, self._u, u, dt)
        self._y = rear_step(self._y, L_prev, L, self._k, self._eps, self.substeps, self._k_factor)
        drive, lead = torsion_drive(L, self._y[3], self._y[4], self._eps)
        phi = self._twist.step(L, drive, lead) + self._twist0
        if self._slip:
            z = self._rng.standard_normal(N_SEG)
            self._w = self._w + self.mismatch.slip_step(L_prev, L, z)
            phi = phi + self._w
        self._L, self._u = L, u
        self._t += dt
        self._set_row(phi)
        s = self._lead_arc()
        if s > self._track_s[-1]:
            self._track.append(self._lead_point_insertion())
            self._track_s.append(s)
        self._hist.append(self._sample())

    def _sample(self) -> tuple:
        return (self._t, self._L, self._u, self._pos, self._rot, self._phi, self._lead_arc(),
                self._lead_point_insertion())

    def _set_row(self, phi: np.ndarray) -> None:
        self._phi = phi
        self._state, self._pos, self._rot, self._sens = row_truth(self._y, self._L, phi, self.k_now, self._eps,
                                                                  self._offs)

    def _lead_arc(self) -> float:
        return float(self._L.min() + self._state[IDT:IDT + N_SEG].max())

    def _lead_point_insertion(self) -> np.ndarray:
        return self._pos[int(np.argmax(self._state[IDT:IDT + N_SEG]))]

    # ------------------------------------------------------------------ reading
    @property
    def t(self) -> float:
        """Time since the start (s), the sum of the advances' dt."""
        return self._t

    @property
    def lengths(self) -> np.ndarray:
        """Actual segment lengths ndarray(4) mm — what the encoders read (a copy)."""
        return self._L.copy()

    @property
    def commanded(self) -> np.ndarray:
        """The last command as the actuators received it, after saturation, ndarray(4) mm."""
        return self._u.copy()

    @property
    def k_now(self) -> float:
        """The truth's steering coefficient at the rear's current depth (mm^-2)."""
        if self._k_factor is None:
            return self._k
        return self._k * self._k_factor(float(self._L.min()))

    @property
    def state(self) -> np.ndarray:
        """The true 15-state of :mod:`.model` (insertion frame), ndarray(15) (a copy)."""
        return self._state.copy()

    @property
    def insertion_frame(self) -> np.ndarray:
        """M = A^-1 ndarray(4, 4), tracker -> insertion: ``params.toml``'s ``[frame] insertion_frame``."""
        return self._M.copy()

    @property
    def depth_mm(self) -> float:
        """Arc length of the leading tip along the centre line (mm): l_r + max_i delta_t,i."""
        return self._lead_arc()

    def tips(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tracker-frame tip positions ndarray(4, 3) mm, tip rotations ndarray(4, 3, 3) (torsion
        included, (4.32)) and torsion roll_deg ndarray(4)."""
        # rotate_frames_inverse(M, R) = M_R^T R = A_R R (M_R is A_R^T exactly)
        return (apply_transform(self._A, self._pos), rotate_frames_inverse(self._M, self._rot),
                np.degrees(self._phi))

    def leading_tip(self) -> np.ndarray:
        """Tracker-frame position ndarray(3) of the leading tip (the last point of the centre line
        while the needle advances)."""
        return apply_transform(self._A, self._lead_point_insertion())

    def sense(self, sigma_mm: float, rng=None) -> np.ndarray:
        """EM sensor positions ndarray(4, 3) mm, tracker frame: q_i + R'_i d_i (4.39) with d_i the
        nominal needle's sensor offsets in the tip frames, plus N(0, sigma_mm^2) on every
        coordinate (``rng``: Generator or seed, ``np.random.default_rng`` once; 12 draws
        per call, also for sigma 0)."""
        if not (sigma_mm >= 0 and math.isfinite(sigma_mm)):
            raise BadInputError(f"sigma_mm must be a finite number >= 0, got {sigma_mm!r}")
        rng = np.random.default_rng(rng)
        return apply_transform(self._A, self._sens) + rng.normal(0.0, sigma_mm, size=(N_SEG, 3))

    def centreline(self) -> np.ndarray:
        """The leading tip's track so far ndarray(M, 3) mm, tracker frame, from the entry point,
        monotone in depth (module docstring)."""
        return apply_transform(self._A, np.array(self._track))

    def centreline_depth(self) -> np.ndarray:
        """Arc length ndarray(M) mm of each :meth:`centreline` point (strictly increasing)."""
        return np.array(self._track_s)

    def history(self) -> dict:
        """Every sample so far (the start, then one per :meth:`advance`), tracker frame, as
        arrays over T samples: ``t`` (T,) s, ``lengths`` and ``commanded`` (T, 4) mm,
        ``position`` (T, 4, 3) mm, ``rotation`` (T, 4, 3, 3), ``roll_deg`` (T, 4),
        ``depth_mm`` (T,) (:attr:`depth_mm`) and ``tip`` (T, 3) (:meth:`leading_tip`)."""
        t, L, u, pos, rot, phi, depth, tip = (np.array(c) for c in zip(*self._hist))
        return {"t": t, "lengths": L, "commanded": u, "position": apply_transform(self._A, pos),
                "rotation": rotate_frames_inverse(self._M, rot), "roll_deg": np.degrees(phi),
                "depth_mm": depth, "tip": apply_transform(self._A, tip)}

    def truth_track(self) -> PoseTrack:
        """The truth so far as a :class:`~needlenav.estimation.data.PoseTrack` (tracker frame) —
        the §4 ``truth.csv`` columns of every sample, as the batch simulator gives them; the
        quaternions converted in one call (``rotation_to_quaternion`` costs ~0.1 ms a call
        however few rotations it gets, so this is the cheap way to a whole truth.csv)."""
        h = self.history()
        return PoseTrack(t=h["t"], position=h["position"], quaternion=rotation_to_quaternion(h["rotation"]),
                         roll_deg=h["roll_deg"])

    def truth_row(self) -> dict:
        """The current state as CONTRACTS §4 / §6 ``true_{i}_x, …, true_{i}_roll_deg`` columns
        (tracker frame, quaternion w, x, y, z with w >= 0, roll in degrees), i = 1..4 —
        the current row of :meth:`truth_track` (which is cheaper for many rows)."""
        pos, rot, roll = self.tips()
        quat = rotation_to_quaternion(rot)
        row = {}
        for i in range(N_SEG):
            vals = (*pos[i], *quat[i], roll[i])
            for name, v in zip(POSE_FIELDS, vals):
                row[f"true_{i + 1}_{name}"] = float(v)
        return row
