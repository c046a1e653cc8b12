"""Simulated insertions of the four-segment PBN: encoder lengths, true tip poses, EM readings.

Protocol (the two-segment one of §4.3.1 carried over to the PBN): v1 = 1 mm/s, 110 mm,
10 Hz, white Gaussian noise sigma (mm, per coordinate) on every sensor coordinate, seeded.

Offsets. A profile gives the two base offsets as functions of the rear's insertion depth
s (mm): delta_V(s) = l1 - l3 and delta_H(s) = l2 - l4. The lagging segment of each pair
stays at l_r = s and the other one leads by |delta| (l1 = s + max(delta_V, 0),
l3 = s + max(-delta_V, 0), the same for 2/4), so min_i l_i = l_r and v1 = dl_r/dt (4.25).
Planar profiles vary only delta_H; helical ones drive delta_V and delta_H in quadrature,
so the curvature vector (kappa_V, kappa_H) turns and the needle follows a helix-like curve.

Kinematics. (4.24) is integrated in the rear's arc length with classical RK4 (four
sub-steps per sample, offsets linear between samples) — finer than the filter's Euler
step, so the filter does not see its own discretisation as the truth.

Torsion (per segment, thesis (4.40)-(4.41) via :mod:`needlenav.estimation.needles.torsion`).
Segment i's increment is driven by its own tip offset delta_t,i while it leads
(l_i > l_r). The sign of the twist is the sPBN's sgn(delta_t) carried to each orthogonal
pair: a lead of segment 1 (delta_V > 0) or 2 (delta_H > 0) twists toward +phi, a lead of 3
or 4 toward -phi, i.e. the drive is ``sign_i * delta_t,i`` (``SEG_SIGN``). The leaders'
increments build one twist profile along the depth, laid down at the needle's front;
every segment at depth l has the twist the front had at l — follow-the-leader
(phi_r(l) = phi_l(l)) generalised to four segments (:func:`torsion_field`, which also says
why this replaces per-segment accumulation: it keeps every segment's torsion continuous
when the leading role passes between segments). An optional common initial twist
``initial_twist_deg`` is added to every segment (a real needle's unknown start roll).

One physics, two drivers. The batch functions here are loops over per-sample steps —
:func:`rear_step` (the RK4 sample of (4.24)), :class:`FrontTwist` (the follow-the-leader
twist of one row), :func:`torsion_drive` (what drives it) and :func:`row_truth` (a row's
state, tip poses and sensors) — and the closed loop's :class:`.truth.TrueNeedle` steps
the same functions one command at a time, with the mismatch's one-sample forms
(:meth:`Mismatch.lag_step`, :meth:`Mismatch.slip_step`). Split this way the batch's
outputs are unchanged bit for bit.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ....errors import BadInputError
from ....geometry.frames import apply_inverse_transform, rotate_frames_inverse
from ....geometry.rotations import rotation_to_quaternion
from ...data import EstimationParams, InsertionLog, PoseTrack, Simulation
from ...mismatch import NONE as NO_MISMATCH
from ...mismatch import Mismatch, child_rng
from ..torsion import TorsionParams, saturated_increment
from .defaults import DEFAULT_QP
from .model import (
    DEFAULT_SENSOR_OFFSETS,
    N_SEG,
    SEG_SIGN,
    Pbn4Needle,
    segment_point,
    state_from_pose,
    tip_offsets,
)


def _ramp(s, s0, s1):
    return np.clip((np.asarray(s, dtype=float) - s0) / (s1 - s0), 0.0, 1.0)


def _smooth_ramp(s, s0, s1):
    r = _ramp(s, s0, s1)
    return r * r * (3.0 - 2.0 * r)


@dataclass(frozen=True)
class Pbn4Profile:
    """A named insertion: ``offsets(s)`` -> (delta_V(s), delta_H(s)) in mm for depth s (mm)."""

    name: str
    description: str
    k: float
    offsets: Callable
    planar: bool


def _planar_c(s):
    return 0.0 * s, 8.0 * _smooth_ramp(s, 5.0, 20.0)


def _planar_s(s):
    s = np.asarray(s, dtype=float)
    return 0.0 * s, 8.0 * _smooth_ramp(s, 5.0, 15.0) * np.cos(2.0 * math.pi * (s - 5.0) / 70.0)


def _helix(s):
    a = 6.0 * _smooth_ramp(s, 2.0, 12.0)
    ph = 2.0 * math.pi * np.asarray(s) / 60.0
    return a * np.sin(ph), a * np.cos(ph)


def _helix_tight(s):
    a = 8.0 * _smooth_ramp(s, 2.0, 12.0)
    ph = 2.0 * math.pi * np.asarray(s) / 40.0
    return a * np.sin(ph), a * np.cos(ph)


def _paired(s):
    s = np.asarray(s, dtype=float)
    a = 2.0 * _smooth_ramp(s, 5.0, 15.0)
    ph = 2.0 * math.pi * s / 80.0
    return a * np.sin(ph), a * np.cos(ph)


PROFILES: dict[str, Pbn4Profile] = {
    p.name: p for p in (
        Pbn4Profile("planar-c", "planar C-curve: delta_H ramps to +8 mm and holds, delta_V = 0, k = 1.85e-4",
                    1.85e-4, _planar_c, True),
        Pbn4Profile("planar-s", "planar S-curve: delta_H = 8 mm cos(2 pi (s-5)/70), delta_V = 0, k = 3.7e-4",
                    3.7e-4, _planar_s, True),
        Pbn4Profile("helix", "helical: delta_V, delta_H = 6 mm (sin, cos)(2 pi s/60), k = 3.7e-4",
                    3.7e-4, _helix, False),
        Pbn4Profile("helix-tight", "tight helix: 8 mm (sin, cos)(2 pi s/40), k = 9.25e-4",
                    9.25e-4, _helix_tight, False),
        Pbn4Profile("paired", "near-paired helix: 2 mm (sin, cos)(2 pi s/80), k = 9.25e-4 (segments "
                    "side by side within a diameter: the geometric method is defined throughout)",
                    9.25e-4, _paired, False),
    )
}
DEFAULT_PROFILE = "planar-c"


def lengths_from_offsets(depth: np.ndarray, delta_v: np.ndarray, delta_h: np.ndarray) -> np.ndarray:
    """Encoder lengths ndarray(T, 4): the lagging segment of each pair at the depth, the other ahead."""
    s = np.asarray(depth, dtype=float)
    dv, dh = np.asarray(delta_v, dtype=float), np.asarray(delta_h, dtype=float)
    return np.stack([s + np.maximum(dv, 0.0), s + np.maximum(dh, 0.0),
                     s + np.maximum(-dv, 0.0), s + np.maximum(-dh, 0.0)], axis=1)


def rear_step(y: np.ndarray, lengths_prev: np.ndarray, lengths: np.ndarray, k: float, eps: float,
              substeps: int = 4, k_factor=None) -> np.ndarray:
    """One sample of (4.24) for the rear frame: (x, y, z, theta, psi) ndarray(5) at the
    lengths ndarray(4) ``lengths_prev`` -> the pose ndarray(5) at ``lengths``.

    The rear advances ds = l_r - l_r,prev (l_r = min_i l_i) in ``substeps`` classical RK4
    steps of h = ds / substeps; delta_V = l1 - l3 and delta_H = l2 - l4 are linear in the
    rear's arc length between the two samples (the stage at fraction f of the interval
    sees delta_prev + f (delta - delta_prev)); ``k_factor`` (None, or depth s mm -> factor)
    makes the steering coefficient k k_factor(s) at each stage's depth s. ds < 0 (the rear
    withdrawn) integrates backwards along the same field; ds = 0 leaves the pose.
    :func:`integrate_rear_pose` (the batch) and :class:`~.truth.TrueNeedle` (the closed
    loop) both step with this one function.
    """
    lr0, lr1 = float(lengths_prev.min()), float(lengths.min())
    dv0, dv1 = float(lengths_prev[0] - lengths_prev[2]), float(lengths[0] - lengths[2])
    dh0, dh1 = float(lengths_prev[1] - lengths_prev[3]), float(lengths[1] - lengths[3])

    # plain floats, not 5-vectors: the same IEEE operations in the same order as NumPy's
    # elementwise ones (so the same numbers), at a fraction of the small-array overhead
    def rate(th, ps, a, b, kk):
        cth = math.cos(th)
        return (cth * math.cos(ps), cth * math.sin(ps), -math.sin(th), kk * (a - eps * th), kk * (b - eps * ps))

    def k_at(s):
        return k if k_factor is None else k * k_factor(s)

    x, yy, z, th, ps = (float(v) for v in y)
    ds = lr1 - lr0
    h = ds / substeps
    hh = 0.5 * h
    h6 = h / 6.0
    kk2 = k_at(lr0 + 0.0 * ds)
    for j in range(substeps):
        f0, f1 = j / substeps, (j + 0.5) / substeps
        f2 = (j + 1) / substeps
        a0, b0 = dv0 + f0 * (dv1 - dv0), dh0 + f0 * (dh1 - dh0)
        a1, b1 = dv0 + f1 * (dv1 - dv0), dh0 + f1 * (dh1 - dh0)
        a2, b2 = dv0 + f2 * (dv1 - dv0), dh0 + f2 * (dh1 - dh0)
        # k at the stages' depths lr0 + f ds; the end of one sub-step is the start of the next
        kk0, kk1, kk2 = kk2, k_at(lr0 + f1 * ds), k_at(lr0 + f2 * ds)
        k1 = rate(th, ps, a0, b0, kk0)
        k2 = rate(th + hh * k1[3], ps + hh * k1[4], a1, b1, kk1)
        k3 = rate(th + hh * k2[3], ps + hh * k2[4], a1, b1, kk1)
        k4 = rate(th + h * k3[3], ps + h * k3[4], a2, b2, kk2)
        x, yy, z, th, ps = (v + h6 * (c1 + 2 * c2 + 2 * c3 + c4)
                            for v, c1, c2, c3, c4 in zip((x, yy, z, th, ps), k1, k2, k3, k4))
    return np.array([x, yy, z, th, ps])


def integrate_rear_pose(lengths: np.ndarray, k: float, eps: float, substeps: int = 4,
                        k_factor=None) -> np.ndarray:
    """Integrate (4.24) for the rear frame; returns (x, y, z, theta, psi) ndarray(T, 5).

    lengths ndarray(T, 4) mm; the first row starts at the origin heading +x. Between rows
    the offsets are linear in the rear's arc length; RK4 with ``substeps`` steps per row
    (:func:`rear_step`, row after row).
    ``k_factor``: None, or a function of the rear's depth s (mm) -> factor, the steering
    coefficient being k k_factor(s) at each RK4 stage (mismatch: curvature with depth).
    """
    L = np.asarray(lengths, dtype=float)
    T = L.shape[0]
    out = np.zeros((T, 5))
    y = np.zeros(5)
    for t in range(1, T):
        y = rear_step(y, L[t - 1], L[t], k, eps, substeps, k_factor)
        out[t] = y
    return out


class FrontTwist:
    """The follow-the-leader twist of the four-segment needle, one sample at a time.

    State: the twist Phi at the needle's front (depth D = max_i l_i) and the history of
    (D, Phi) laid down as the front reached new depth. :meth:`step` takes one row — the
    lengths ndarray(N) mm, the signed tip offset of each segment ``drive`` ndarray(N)
    (``sign_i delta_t,i``) and ``leading`` ndarray(N) bool — and returns phi ndarray(N) rad:

        Phi += sum over leaders of  saturated_increment(Phi, drive_i) x (D - D_prev)+ / advance_ref_mm
        (D, Phi) appended when D exceeds the last recorded depth, else the last entry's Phi updated
        phi_i = interp(l_i; history)

    Only the previous row and the history enter, so stepping row after row *is*
    :func:`torsion_field` (which is a loop over this class): the closed loop's true needle
    and the batch simulator share the torsion bit for bit. The history is kept in
    doubling NumPy buffers (not lists re-converted every row), so a step costs O(log T)
    however long the insertion; ``np.interp`` returns the same numbers either way.
    """

    def __init__(self, lengths0: np.ndarray, params: TorsionParams = TorsionParams()):
        L0 = np.asarray(lengths0, dtype=float)
        self.params = params
        self._d = np.empty(64)
        self._p = np.empty(64)
        self._d[:2] = (float(L0.min()), float(L0.max()) + 1e-12)
        self._p[:2] = (0.0, 0.0)
        self._n = 2
        self._prev_max = L0.max()
        self.front = 0.0

    def step(self, lengths: np.ndarray, drive: np.ndarray, leading: np.ndarray) -> np.ndarray:
        params = self.params
        D = lengths.max()
        # torsion is made where the needle cuts new tissue: per mm of the front's advance
        advance = max(float(D - self._prev_max), 0.0)
        self._prev_max = D
        scale = advance / params.advance_ref_mm
        lead = np.flatnonzero(leading)
        if lead.size:
            self.front += float(np.sum(saturated_increment(np.full(lead.size, self.front), drive[lead],
                                                           params, scale)))
        D = float(D)
        n = self._n
        if D > self._d[n - 1]:
            if n == self._d.shape[0]:
                self._d = np.concatenate([self._d, np.empty(n)])
                self._p = np.concatenate([self._p, np.empty(n)])
            self._d[n] = D
            self._p[n] = self.front
            self._n = n + 1
        else:
            self._p[n - 1] = self.front
        return np.interp(lengths, self._d[:self._n], self._p[:self._n])


def torsion_field(lengths: np.ndarray, drive: np.ndarray, leading: np.ndarray,
                  params: TorsionParams = TorsionParams()) -> np.ndarray:
    """Per-segment torsion phi ndarray(T, 4) (rad): one twist profile along the depth.

    lengths ndarray(T, N) mm; drive ndarray(T, N) the signed tip offset of each segment
    (``sign_i delta_t,i``); leading ndarray(T, N) bool. Row 0 is zero; rows 1.. are
    :meth:`FrontTwist.step`.

    The front of the needle (depth D = max_i l_i) carries the current twist Phi. Each step
    it changes by the sum of the leaders' increments, each driven by its own offset
    (4.41), saturated on Phi (4.40) and scaled by the front's advance / advance_ref_mm
    (:mod:`needlenav.estimation.needles.torsion`: Table 4.1's increment is per 0.1 mm; the twist
    is made where the needle cuts new tissue, so it is counted per mm of the front's
    advance, which bounds the twist laid down per mm of depth by (4.41)'s maximum);
    (D, Phi) is recorded as the front reaches new depth. Every segment at depth l_i has the twist the front had at l_i —
    follow-the-leader (phi_r(l) = phi_l(l)) for all four segments at once.

    Why not :func:`needlenav.estimation.needles.torsion.simulate_torsion` per segment: with four
    segments the leading role passes between segments several times per insertion (every
    quarter turn of a helix); each segment accumulating its own increments while it leads
    and snapping to the history when it stops gives torsion *jumps* of several degrees
    within a millimetre, which no needle shows. Here every phi_i is continuous.
    """
    L = np.asarray(lengths, dtype=float)
    T, N = L.shape
    twist = FrontTwist(L[0], params)
    phi = np.zeros((T, N))
    for t in range(1, T):
        phi[t] = twist.step(L[t], drive[t], leading[t])
    return phi


def torsion_drive(lengths: np.ndarray, theta: float, psi: float, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """What drives the twist in one row (module docstring): ``sign_i delta_t,i`` ndarray(4)
    (mm, :func:`.model.tip_offsets`) and which segments lead, ndarray(4) bool
    (l_i - l_r > 1e-9 mm)."""
    drive = SEG_SIGN * tip_offsets(lengths, theta, psi, eps)
    return drive, (lengths - lengths.min()) > 1e-9


def torsion_for(lengths: np.ndarray, pose: np.ndarray, eps: float,
                params: TorsionParams = TorsionParams(), initial_twist: float = 0.0) -> np.ndarray:
    """Per-segment torsion phi ndarray(T, 4) (rad) for an insertion (module docstring)."""
    L = np.asarray(lengths, dtype=float)
    rows = [torsion_drive(L[t], pose[t, 3], pose[t, 4], eps) for t in range(L.shape[0])]
    drive = np.stack([r[0] for r in rows])
    lead = np.stack([r[1] for r in rows])
    return torsion_field(L, drive, lead, params) + initial_twist


def row_truth(pose5: np.ndarray, lengths: np.ndarray, phi: np.ndarray, k: float, eps: float,
              offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One row of the truth in the insertion frame, from the rear pose ndarray(5), the true
    lengths ndarray(4), the torsion ndarray(4) rad and this row's steering coefficient k:
    the 15-state (:func:`.model.state_from_pose`), tip positions ndarray(4, 3), tip
    rotations ndarray(4, 3, 3) (4.31)-(4.32) and noise-free sensor positions ndarray(4, 3)
    q_i + R'_i d_i (4.39)."""
    x = state_from_pose(pose5, lengths, phi, eps)
    tip_pos = np.empty((N_SEG, 3))
    tip_rot = np.empty((N_SEG, 3, 3))
    sensors = np.empty((N_SEG, 3))
    zero = np.zeros(3)
    for i in range(N_SEG):
        q, R = segment_point(x, i, k, eps, zero)
        tip_pos[i], tip_rot[i] = q, R
        sensors[i] = q + R @ offsets[i]
    return x, tip_pos, tip_rot, sensors


@dataclass(frozen=True)
class Pbn4Truth:
    """Ground truth of one insertion (insertion frame).

    t ndarray(T) s; lengths ndarray(T, 4) mm; states ndarray(T, 15); tip_pos ndarray(T, 4, 3);
    tip_rot ndarray(T, 4, 3, 3); phi ndarray(T, 4) rad; sensors ndarray(T, 4, 3) noise-free.
    """

    t: np.ndarray
    lengths: np.ndarray
    states: np.ndarray
    tip_pos: np.ndarray
    tip_rot: np.ndarray
    phi: np.ndarray
    sensors: np.ndarray


def truth_from_lengths(t: np.ndarray, lengths: np.ndarray, needle: Pbn4Needle,
                       torsion: TorsionParams = TorsionParams(), initial_twist: float = 0.0,
                       substeps: int = 4, k_factor=None, extra_roll=None) -> Pbn4Truth:
    """Everything the simulator knows, for given (true) segment lengths ndarray(T, 4).

    ``k_factor``: None or depth (mm) -> factor of the steering coefficient (curvature
    varying with depth, :mod:`needlenav.estimation.mismatch`; the leaders' transforms use
    k k_factor(l_r) of each row); ``extra_roll`` ndarray(T, 4) rad added to the
    follow-the-leader torsion (the mismatch's slip)."""
    L = np.asarray(lengths, dtype=float)
    eps, k = needle.eps, needle.k
    pose = integrate_rear_pose(L, k, eps, substeps, k_factor)
    phi = torsion_for(L, pose, eps, torsion, initial_twist)
    if extra_roll is not None:
        phi = phi + extra_roll
    k_rows = np.full(L.shape[0], k) if k_factor is None else k * k_factor(L.min(axis=1))
    T = L.shape[0]
    states = np.empty((T, 15))
    tip_pos = np.empty((T, N_SEG, 3))
    tip_rot = np.empty((T, N_SEG, 3, 3))
    sensors = np.empty((T, N_SEG, 3))
    offs = needle.offsets()
    for r in range(T):
        states[r], tip_pos[r], tip_rot[r], sensors[r] = row_truth(pose[r], L[r], phi[r], k_rows[r], eps, offs)
    return Pbn4Truth(t=np.asarray(t, dtype=float), lengths=L, states=states, tip_pos=tip_pos,
                     tip_rot=tip_rot, phi=phi, sensors=sensors)


@dataclass(frozen=True)
class Pbn4Simulation:
    """A simulated insertion: truth, noisy sensor readings ndarray(T, 4, 3) and the settings."""

    truth: Pbn4Truth
    readings: np.ndarray
    needle: Pbn4Needle
    profile: str
    sigma_mm: float
    seed: int
    initial_twist_deg: float
    #: the encoders' lengths ndarray(T, 4) when they differ from ``truth.lengths`` (actuation
    #: lag), else None; ``needle`` is the filter's (nominal) needle, ``k_true`` the truth's k
    encoder_lengths: np.ndarray | None = None
    mismatch: Mismatch = NO_MISMATCH
    k_true: float | None = None


def simulate_pbn4(profile: str = DEFAULT_PROFILE, sigma_mm: float = 0.07, seed=0, *,
                  length_mm: float = 110.0, rate_hz: float = 10.0, speed_mm_s: float = 1.0,
                  radius_mm: float = 1.25, sensor_offsets_mm=None, k: float | None = None,
                  torsion: TorsionParams = TorsionParams(), initial_twist_deg: float = 0.0,
                  mismatch: Mismatch = NO_MISMATCH) -> Pbn4Simulation:
    """Simulate one insertion of the named profile (``PROFILES``) with noise ``sigma_mm``.

    ``mismatch`` (:class:`needlenav.estimation.mismatch.Mismatch`, default none: today's
    insertion bit for bit): the truth's k is ``steering`` times the profile's (``needle``
    keeps the profile's, the filter's), varies with depth, its torsion amplitude is
    ×``torsion``, segments behind the front slip (a random walk on a child stream of
    ``seed``), and the segments follow the encoders through a first-order lag."""
    if not isinstance(mismatch, Mismatch):
        raise BadInputError(f"mismatch must be a Mismatch, got {type(mismatch).__name__}")
    if profile not in PROFILES:
        raise BadInputError(f"unknown pbn4 profile {profile!r} (known: {', '.join(PROFILES)})")
    if not (sigma_mm >= 0 and math.isfinite(sigma_mm)):
        raise BadInputError(f"sigma_mm must be a finite number >= 0, got {sigma_mm!r}")
    prof = PROFILES[profile]
    rng = np.random.default_rng(seed)
    n = int(round(length_mm / speed_mm_s * rate_hz)) + 1
    t = np.arange(n) / rate_hz
    depth = speed_mm_s * t
    dv, dh = prof.offsets(depth)
    L = lengths_from_offsets(depth, dv, dh)
    offs = DEFAULT_SENSOR_OFFSETS if sensor_offsets_mm is None else np.asarray(sensor_offsets_mm, float)
    needle = Pbn4Needle(radius_mm=radius_mm, k=prof.k if k is None else float(k), sensor_offsets_mm=offs)
    if mismatch.is_none:
        truth = truth_from_lengths(t, L, needle, torsion, math.radians(initial_twist_deg))
        enc, k_true = None, needle.k
    else:
        L_true = mismatch.lagged(t, L)
        k_true = mismatch.true_k(needle.k)
        true_needle = dataclasses.replace(needle, k=k_true)
        truth = truth_from_lengths(t, L_true, true_needle, mismatch.torsion_params(torsion),
                                   math.radians(initial_twist_deg),
                                   k_factor=mismatch.curvature_factor if mismatch.varies_with_depth else None,
                                   extra_roll=mismatch.slip(L_true, child_rng(seed)))
        enc = None if L_true is L else L
    readings = truth.sensors + rng.normal(0.0, sigma_mm, size=truth.sensors.shape)
    return Pbn4Simulation(truth=truth, readings=readings, needle=needle, profile=profile,
                          sigma_mm=float(sigma_mm), seed=int(seed) if seed is not None else 0,
                          initial_twist_deg=float(initial_twist_deg), encoder_lengths=enc,
                          mismatch=mismatch, k_true=k_true)


def simulate(profile: str = DEFAULT_PROFILE, sigma_mm: float = 0.07, seed=0, *,
             insertion_frame=None, drop_fraction: float = 0.0, initial_twist_deg: float = 0.0,
             **kwargs):
    """One insertion as a :class:`needlenav.estimation.data.Simulation` (log, truth, params).

    ``insertion_frame`` ndarray(4, 4) M (tracker -> insertion, default identity): the log and
    the truth are written in the tracker frame p_tr = M^-1 p_ins. ``drop_fraction`` removes
    that share of sensor samples at random (missing cells; never a whole sensor).
    Further keyword arguments go to :func:`simulate_pbn4`.
    """
    if not (0.0 <= drop_fraction < 1.0):
        raise BadInputError(f"drop_fraction must lie in [0, 1), got {drop_fraction!r}")
    sim = simulate_pbn4(profile, sigma_mm, seed, initial_twist_deg=initial_twist_deg, **kwargs)
    tr = sim.truth
    # a child stream for the dropouts, so the noise is the same with and without them
    rng = np.random.default_rng([int(sim.seed), 1])
    M = np.eye(4) if insertion_frame is None else np.asarray(insertion_frame, dtype=float)
    sensors = apply_inverse_transform(M, sim.readings)
    T = tr.t.shape[0]
    valid = np.ones((T, N_SEG), dtype=bool)
    if drop_fraction > 0:
        valid = rng.random((T, N_SEG)) >= drop_fraction
        valid[0, ~valid.any(axis=0)] = True
        sensors[~valid] = np.nan
    enc = tr.lengths if sim.encoder_lengths is None else sim.encoder_lengths
    log = InsertionLog(t=tr.t, lengths=enc, sensors=sensors, valid=valid,
                       source=f"simulated pbn4 {profile}")
    truth = PoseTrack(t=tr.t, position=apply_inverse_transform(M, tr.tip_pos),
                      quaternion=rotation_to_quaternion(rotate_frames_inverse(M, tr.tip_rot)),
                      roll_deg=np.degrees(tr.phi))
    prof = PROFILES[profile]
    params = EstimationParams(
        model="pbn4", radius_mm=sim.needle.radius_mm, k=sim.needle.k,
        sensor_offsets_mm=sim.needle.offsets(), insertion_frame=M, Qp=DEFAULT_QP.copy(),
        Qm_mm2=np.array(max(sim.sigma_mm ** 2, 1e-4)),
        simulation={"profile": profile, "description": prof.description, "sigma_mm": sim.sigma_mm,
                    "seed": sim.seed, "k_true": sim.needle.k, "rate_hz": 10.0, "length_mm": 110.0,
                    "v1_mm_s": 1.0, "initial_twist_deg": float(initial_twist_deg),
                    "drop_fraction": float(drop_fraction),
                    **({} if sim.mismatch.is_none else {"k_true": sim.k_true, "k_filter": sim.needle.k,
                                                        "mismatch": sim.mismatch.to_dict()})},
        source="simulated")
    return Simulation(log=log, truth=truth, params=params)
