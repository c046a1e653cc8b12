"""Simulated sPBN insertions: the thesis's protocol (§4.3.1, Table 4.1, Fig. 4.3).

Four insertions p1..p4 with k1 = 1.85e-4, 3.7e-4, 9.25e-4, 1.85e-4 mm^-2; v1 = 1 mm/s,
110 mm, 10 Hz; torsion (4.40)-(4.41) with a = 0.06 deg, b = 0.5, c = 5, d = 0.2,
phi_max = 60 deg; white Gaussian noise of std ``sigma`` (mm, per axis) on the sensors.

Offset-velocity profiles (Fig. 4.3a shows four distinct v2(t) traces but its values are
not given; these are ours, piecewise constant v2 in mm/s, in the figure's spirit: offsets
of up to ~15 mm, both signs, leader switches):

* p1: +1 for 0-10 s (delta -> +10), hold, -1 for 50-70 s (-> -10), hold.
* p2: delta = 10 sin(2 pi t / 80 s) (v2 a cosine): a smooth double switch.
* p3: +1 for 0-6 s (+6), hold, -1 for 40-46 s (0), hold, -1 for 60-66 s (-6), hold.
* p4: +0.4 for 0-40 s (+16), -0.4 for 40-80 s (0), -0.3 for 80-110 s (-9).

The rear segment moves at v1 (l_r = v1 t), the leading one is ahead by |delta|:
l1 = l_r + max(delta, 0), l2 = l_r + max(-delta, 0) — so min(l) = l_r and l1 - l2 = delta
as CONTRACTS §4 reads them.

Ground truth integrates the continuous model (4.1) with ``substeps`` midpoint steps per
sample (the filter uses the one-step Euler form 4.18, as a real filter would), so the
filter's model is not the simulator's bit for bit. Torsion: :func:`torsion.simulate_torsion`
with the signed tip offset delta_t driving the leader (A when delta_t > 0, B when < 0)
and follow-the-leader by encoder depth.
"""

from __future__ import annotations

import math

import numpy as np

from ....errors import BadInputError
from ....geometry.frames import apply_inverse_transform
from ...data import EstimationParams, InsertionLog, PoseTrack, Simulation
from ...mismatch import NONE as NO_MISMATCH
from ...mismatch import Mismatch, child_rng
from ..torsion import TorsionParams, simulate_torsion
from . import model as sm
from .defaults import DEFAULT_QP

PROFILES = ("p1", "p2", "p3", "p4")
K1_NOMINAL = 1.85e-4
PROFILE_K1 = {"p1": K1_NOMINAL, "p2": 2 * K1_NOMINAL, "p3": 5 * K1_NOMINAL, "p4": K1_NOMINAL}
DEFAULT_OFFSETS_MM = np.array([[-1.0, 0.6, 0.0], [-1.0, -0.6, 0.0]])
DEFAULT_RADIUS_MM = 1.25

_PIECEWISE = {  # (start time s, v2 mm/s) knots, v2 held until the next knot
    "p1": [(0, 1.0), (10, 0.0), (50, -1.0), (70, 0.0)],
    "p3": [(0, 1.0), (6, 0.0), (40, -1.0), (46, 0.0), (60, -1.0), (66, 0.0)],
    "p4": [(0, 0.4), (40, -0.4), (80, -0.3)],
}


def offset_profile(name: str, t: np.ndarray) -> np.ndarray:
    """delta(t) mm of profile ``name`` at times ``t`` ndarray(T) s (delta(0) = 0)."""
    t = np.asarray(t, dtype=float)
    if name == "p2":
        return 10.0 * np.sin(2.0 * np.pi * t / 80.0)
    if name not in _PIECEWISE:
        raise BadInputError(f"unknown spbn profile {name!r} (known: {', '.join(PROFILES)})")
    knots = _PIECEWISE[name]
    out = np.zeros_like(t)
    for j, (t0, v) in enumerate(knots):
        t1 = knots[j + 1][0] if j + 1 < len(knots) else np.inf
        out += v * np.clip(t - t0, 0.0, t1 - t0)
    return out


def integrate_planar(t, lr, delta, k1, eps, substeps=10, k_factor=None):
    """(x, y, psi) ndarray(T, 3) of the rear tip by midpoint integration of (4.1).

    delta and the rear length lr are linearly interpolated inside each sample interval.
    ``k_factor``: None (k1 constant) or a function of the rear's depth s (mm) -> factor, so
    that the steering coefficient is k1 k_factor(s), evaluated at each sub-step's midpoint
    (the mismatch's curvature varying with depth, :mod:`needlenav.estimation.mismatch`).
    """
    T = t.shape[0]
    out = np.zeros((T, 3))
    x = y = psi = 0.0
    for k in range(1, T):
        dl = (lr[k] - lr[k - 1]) / substeps
        for j in range(substeps):
            f_mid = (j + 0.5) / substeps
            d_mid = delta[k - 1] + f_mid * (delta[k] - delta[k - 1])
            kk = k1 if k_factor is None else k1 * k_factor(lr[k - 1] + f_mid * (lr[k] - lr[k - 1]))
            psi_mid = psi + 0.5 * kk * (d_mid - eps * psi) * dl
            x += math.cos(psi_mid) * dl
            y += math.sin(psi_mid) * dl
            psi += kk * (d_mid - eps * psi_mid) * dl
        out[k] = (x, y, psi)
    return out


def simulate_spbn(profile: str = "p1", sigma_mm: float = 0.07, seed=0, *,
                  sensor_offsets_mm=DEFAULT_OFFSETS_MM, radius_mm: float = DEFAULT_RADIUS_MM,
                  torsion: TorsionParams = TorsionParams(), rate_hz: float = 10.0,
                  length_mm: float = 110.0, v1_mm_s: float = 1.0, substeps: int = 10,
                  insertion_frame=None, drop_fraction: float = 0.0, k1: float | None = None,
                  mismatch: Mismatch = NO_MISMATCH):
    """One simulated insertion; returns a :class:`needlenav.estimation.data.Simulation`.

    ``insertion_frame`` ndarray(4, 4) M (tracker -> insertion; default identity): the log
    and the truth are written in the tracker frame p_tr = M^-1 p_ins. ``drop_fraction``
    removes that share of sensor samples at random (missing cells). ``k1`` overrides the
    profile's steering coefficient.

    ``mismatch`` (:class:`needlenav.estimation.mismatch.Mismatch`; default none — today's
    insertion bit for bit): the truth disobeys the model — its k1 is ``steering`` times the
    profile's (``params.k`` stays the profile's: the filter's value) and varies with depth,
    k1(s) = k1_true (1 + a sin(2 pi s / P + p0)), in the integration and in the truth's k1
    state row by row; the torsion amplitude a is ×``torsion``; a segment behind the other
    slips by a random walk (its own stream, so the noise is unchanged); the segments move
    with the encoder lengths through a first-order lag (the log keeps the encoders'). The
    mismatch is written to ``params.simulation["mismatch"]`` (absent when none).
    """
    if profile not in PROFILES:
        raise BadInputError(f"unknown spbn profile {profile!r} (known: {', '.join(PROFILES)})")
    if not (sigma_mm >= 0 and math.isfinite(sigma_mm)):
        raise BadInputError(f"sigma_mm must be a finite number >= 0, got {sigma_mm!r}")
    if not isinstance(mismatch, Mismatch):
        raise BadInputError(f"mismatch must be a Mismatch, got {type(mismatch).__name__}")
    rng = np.random.default_rng(seed)
    k1 = PROFILE_K1[profile] if k1 is None else float(k1)
    offsets = np.asarray(sensor_offsets_mm, dtype=float)
    eps = sm.epsilon(radius_mm)
    n = int(round(length_mm / v1_mm_s * rate_hz)) + 1
    t = np.arange(n) / rate_hz
    lr = v1_mm_s * t
    delta = offset_profile(profile, t)
    lengths = np.stack([lr + np.maximum(delta, 0.0), lr + np.maximum(-delta, 0.0)], axis=1)
    # the truth: the segments' real lengths (actuation lag), steering and torsion law
    true_len = mismatch.lagged(t, lengths)
    if true_len is not lengths:
        lr_true, delta_true = true_len.min(axis=1), true_len[:, 0] - true_len[:, 1]
    else:
        lr_true, delta_true = lr, delta
    k1_true = mismatch.true_k(k1)
    k_factor = mismatch.curvature_factor if mismatch.varies_with_depth else None
    planar = integrate_planar(t, lr_true, delta_true, k1_true, eps, substeps, k_factor)
    dtip = delta_true - eps * planar[:, 2]
    phi = simulate_torsion(true_len, np.stack([dtip, dtip], axis=1),
                           np.stack([dtip > 0, dtip < 0], axis=1), mismatch.torsion_params(torsion))
    slip = mismatch.slip(true_len, child_rng(seed))
    if slip is not None:
        phi = phi + slip
    xs = np.zeros((n, sm.N_STATES))
    xs[:, sm.IX], xs[:, sm.IY], xs[:, sm.IPSI] = planar.T
    xs[:, sm.IDELTA] = delta_true
    xs[:, sm.IK1] = k1_true if k_factor is None else k1_true * k_factor(lr_true)
    xs[:, sm.IPHI_A] = phi[:, 0]
    xs[:, sm.IPHI_B] = phi[:, 1]
    meas = np.array([sm.measurement(xs[k], eps, offsets) for k in range(n)]).reshape(n, 2, 3)
    meas = meas + rng.normal(0.0, sigma_mm, size=meas.shape)
    M = np.eye(4) if insertion_frame is None else np.asarray(insertion_frame, dtype=float)
    sensors = apply_inverse_transform(M, meas)
    valid = np.ones((n, 2), dtype=bool)
    if drop_fraction > 0:
        valid = rng.random((n, 2)) >= drop_fraction
        valid[0, ~valid.any(axis=0)] = True  # never drop a whole sensor (that is bad input)
        sensors[~valid] = np.nan
    log = InsertionLog(t=t, lengths=lengths, sensors=sensors, valid=valid, source=f"simulated spbn {profile}")
    truth: PoseTrack = sm.states_to_track(t, xs, eps, M)
    qm = max(sigma_mm ** 2, 1e-4)
    params = EstimationParams(
        model="spbn", radius_mm=radius_mm, k=k1, sensor_offsets_mm=offsets, insertion_frame=M,
        Qp=DEFAULT_QP.copy(), Qm_mm2=np.array(qm),
        simulation={"profile": profile, "sigma_mm": float(sigma_mm),
                    "seed": int(seed) if np.isscalar(seed) else str(seed),
                    "k1_true": k1, "rate_hz": rate_hz, "length_mm": length_mm, "v1_mm_s": v1_mm_s,
                    "torsion": {"a_deg": torsion.a_deg, "b": torsion.b, "c": torsion.c, "d": torsion.d,
                                "phi_max_deg": torsion.phi_max_deg, "advance_ref_mm": torsion.advance_ref_mm},
                    "drop_fraction": float(drop_fraction),
                    **({} if mismatch.is_none else {"k1_true": k1_true, "k1_filter": k1,
                                                    "mismatch": mismatch.to_dict()})},
        source="simulated")
    return Simulation(log=log, truth=truth, params=params)
