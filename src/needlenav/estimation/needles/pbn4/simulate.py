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


def integrate_rear_pose(lengths: np.ndarray, k: float, eps: float, substeps: int = 4,
                        k_factor=None) -> np.ndarray:
    """Integrate (4.24) for the rear frame; returns (x, y, z, theta, psi) ndarray(T, 5).

    lengths ndarray(T, 4) mm; the first row starts at the origin heading +x. Between rows
    the offsets are linear in the rear's arc length; RK4 with ``substeps`` steps per row.
    ``k_factor``: None, or a function of the rear's depth s (mm) -> factor, the steering
    coefficient being k k_factor(s) at each RK4 stage (mismatch: curvature with depth).
    """
    L = np.asarray(lengths, dtype=float)
    T = L.shape[0]
    lr = L.min(axis=1)
    dv = L[:, 0] - L[:, 2]
    dh = L[:, 1] - L[:, 3]
    out = np.zeros((T, 5))
    y = np.zeros(5)

    def rate(y, a, b, s):
        th, ps = y[3], y[4]
        kk = k if k_factor is None else k * k_factor(s)
        return np.array([math.cos(th) * math.cos(ps), math.cos(th) * math.sin(ps), -math.sin(th),
                         kk * (a - eps * th), kk * (b - eps * ps)])

    for t in range(1, T):
        ds = lr[t] - lr[t - 1]
        h = ds / substeps
        for j in range(substeps):
            f0, f1 = j / substeps, (j + 0.5) / substeps
            f2 = (j + 1) / substeps
            a0, b0 = dv[t - 1] + f0 * (dv[t] - dv[t - 1]), dh[t - 1] + f0 * (dh[t] - dh[t - 1])
            a1, b1 = dv[t - 1] + f1 * (dv[t] - dv[t - 1]), dh[t - 1] + f1 * (dh[t] - dh[t - 1])
            a2, b2 = dv[t - 1] + f2 * (dv[t] - dv[t - 1]), dh[t - 1] + f2 * (dh[t] - dh[t - 1])
            s0, s1, s2 = (lr[t - 1] + f * ds for f in (f0, f1, f2))
            k1 = rate(y, a0, b0, s0)
            k2 = rate(y + 0.5 * h * k1, a1, b1, s1)
            k3 = rate(y + 0.5 * h * k2, a1, b1, s1)
            k4 = rate(y + h * k3, a2, b2, s2)
            y = y + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        out[t] = y
    return out


def torsion_field(lengths: np.ndarray, drive: np.ndarray, leading: np.ndarray,
                  params: TorsionParams = TorsionParams()) -> np.ndarray:
    """Per-segment torsion phi ndarray(T, 4) (rad): one twist profile along the depth.

    lengths ndarray(T, N) mm; drive ndarray(T, N) the signed tip offset of each segment
    (``sign_i delta_t,i``); leading ndarray(T, N) bool.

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
    hist_d = [float(L[0].min()), float(L[0].max()) + 1e-12]
    hist_p = [0.0, 0.0]
    phi = np.zeros((T, N))
    front = 0.0
    for t in range(1, T):
        # torsion is made where the needle cuts new tissue: per mm of the front's advance
        advance = max(float(L[t].max() - L[t - 1].max()), 0.0)
        scale = advance / params.advance_ref_mm
        lead = np.flatnonzero(leading[t])
        if lead.size:
            front += float(np.sum(saturated_increment(np.full(lead.size, front), drive[t, lead], params, scale)))
        D = float(L[t].max())
        if D > hist_d[-1]:
            hist_d.append(D)
            hist_p.append(front)
        else:
            hist_p[-1] = front
        phi[t] = np.interp(L[t], hist_d, hist_p)
    return phi


def torsion_for(lengths: np.ndarray, pose: np.ndarray, eps: float,
                params: TorsionParams = TorsionParams(), initial_twist: float = 0.0) -> np.ndarray:
    """Per-segment torsion phi ndarray(T, 4) (rad) for an insertion (module docstring)."""
    L = np.asarray(lengths, dtype=float)
    dt = np.stack([tip_offsets(L[t], pose[t, 3], pose[t, 4], eps) for t in range(L.shape[0])])
    lead = (L - L.min(axis=1, keepdims=True)) > 1e-9
    return torsion_field(L, SEG_SIGN[None, :] * dt, lead, params) + initial_twist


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
    zero = np.zeros(3)
    for r in range(T):
        x = state_from_pose(pose[r], L[r], phi[r], eps)
        states[r] = x
        for i in range(N_SEG):
            q, R = segment_point(x, i, k_rows[r], eps, zero)
            tip_pos[r, i], tip_rot[r, i] = q, R
            sensors[r, i] = q + R @ offs[i]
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
