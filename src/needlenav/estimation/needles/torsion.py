"""The thesis's simulated needle torsion, eqs. (4.40)-(4.41), for any number of segments.

Increment of the leading segment per step (4.41), with ``|delta_t|`` inside the sigmoid::

    dphi(delta_t) = sgn(delta_t) * [ a / (1 + exp(-b (|delta_t| - c))) - a / (1 + exp(b c)) ]

The thesis writes ``delta_t`` inside the sigmoid; with a signed argument a negative offset
would give a *positive* increment of the wrong size, contradicting its own text ("symmetric
about the y axis, positive values of delta_t twist toward positive phi and vice-versa",
Fig. 4.3b). With ``|delta_t|`` the function is odd, zero at 0 and saturates at
``a (1 - 1/(1 + e^{bc}))`` for ``|delta_t| >~ 15 mm``, as the text describes.

Saturation (4.40)::

    phi(t) = phi(t-1) + dphi                              if |phi(t-1)| <  phi_max
    phi(t) = phi(t-1) + dphi * exp(-d |phi(t-1)| - phi_max|)   otherwise

The thesis writes ``|phi - phi_max|``; that is only right for positive ``phi``. We use
``|phi| - phi_max`` so the needle saturates symmetrically. ``a`` and ``phi_max`` are in
degrees in Table 4.1 and ``d = 0.2`` is per degree; the functions here take and return
radians and convert internally.

Step size: (4.40) is per simulation step of Table 4.1 (10 Hz at v1 = 1 mm/s, i.e. one
step per 0.1 mm of cruise). So that a different sample rate or speed gives the same
torsion per millimetre, each increment is scaled by ``(advance of the rear segment) /
advance_ref_mm`` with ``advance_ref_mm = 0.1``.

Follow-the-leader: the rear segment at insertion length ``l`` has the torsion the leading
segment had when it was at ``l`` (phi_r(l) = phi_l(l)). The leader's (depth, phi) history
is recorded as it advances into new depth and the followers interpolate it at their own
depth. Which segments lead, and the signed offset that drives each one, are the caller's
(the needle model's) business: :func:`simulate_torsion` takes them per step and segment.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit


@dataclass(frozen=True)
class TorsionParams:
    """Torsion-function parameters (Table 4.1), in the thesis's units.

    a_deg: sigmoid amplitude (deg per reference step); b: slope (1/mm); c: centre (mm);
    d: decay past phi_max (1/deg); phi_max_deg: torsion where the needle stiffens (deg);
    advance_ref_mm: cruise advance of one reference step (v1 / f = 1 mm/s / 10 Hz).
    """

    a_deg: float = 0.06
    b: float = 0.5
    c: float = 5.0
    d: float = 0.2
    phi_max_deg: float = 60.0
    advance_ref_mm: float = 0.1

    def as_tuple(self) -> tuple[float, float, float, float, float]:
        """(a_deg, b, c, d, phi_max_deg): the arguments of :func:`increment_rad`."""
        return (float(self.a_deg), float(self.b), float(self.c), float(self.d), float(self.phi_max_deg))


def delta_phi(delta_t, params: TorsionParams = TorsionParams()) -> np.ndarray:
    """Eq. (4.41): torsion increment (radians) per reference step for tip offset ``delta_t`` (mm)."""
    dt = np.asarray(delta_t, dtype=float)
    a, b, c = params.a_deg, params.b, params.c
    step_deg = np.sign(dt) * (a / (1.0 + np.exp(-b * (np.abs(dt) - c))) - a / (1.0 + np.exp(b * c)))
    return np.deg2rad(step_deg)


def saturated_increment(phi_prev, delta_t, params: TorsionParams = TorsionParams(), scale=1.0):
    """Eq. (4.40): the increment added to ``phi_prev`` (radians), saturated past phi_max."""
    phi_prev = np.asarray(phi_prev, dtype=float)
    inc = delta_phi(delta_t, params) * scale
    over_deg = np.rad2deg(np.abs(phi_prev)) - params.phi_max_deg
    decay = np.where(over_deg >= 0.0, np.exp(-params.d * np.abs(over_deg)), 1.0)
    return inc * decay


@njit(cache=True)
def increment_rad(phi_prev, delta_t, a_deg, b, c, d, phi_max_deg, scale):
    """:func:`saturated_increment` for one scalar, compiled (a controller's prediction calls
    it inside its own compiled loop): the same (4.40)-(4.41), radians in and out, the
    parameters those of :class:`TorsionParams` (:meth:`TorsionParams.as_tuple`)."""
    mag = abs(delta_t)
    if mag == 0.0:
        return 0.0
    step = a_deg / (1.0 + math.exp(-b * (mag - c))) - a_deg / (1.0 + math.exp(b * c))
    if delta_t < 0.0:
        step = -step
    over = abs(phi_prev) * 180.0 / math.pi - phi_max_deg
    if over >= 0.0:
        step *= math.exp(-d * over)
    return step * math.pi / 180.0 * scale


def simulate_torsion(depth_mm: np.ndarray, drive_mm: np.ndarray, leading: np.ndarray,
                     params: TorsionParams = TorsionParams()) -> np.ndarray:
    """Torsion of every segment over an insertion; returns phi ndarray(T, N) in radians.

    depth_mm ndarray(T, N): insertion length of each segment (encoder lengths, mm);
    drive_mm ndarray(T, N): the signed tip offset that drives segment i when it leads
      (4.41's delta_t; for the two-segment needle the same delta_t for both segments);
    leading ndarray(T, N) bool: which segments lead at each step (ahead of the rear).

    At t = 0 every segment has zero torsion. At each step every leading segment adds
    :func:`saturated_increment` (scaled by the rear's advance / advance_ref_mm); the
    front-most leader's (depth, phi) is appended to the history whenever it reaches a new
    depth; every other segment takes the history's torsion at its own depth
    (follow-the-leader). When no segment leads (all aligned) all keep following the
    history, whose last value is the front-most torsion.
    """
    depth = np.asarray(depth_mm, dtype=float)
    drive = np.asarray(drive_mm, dtype=float)
    lead = np.asarray(leading, dtype=bool)
    T, N = depth.shape
    if drive.shape != (T, N) or lead.shape != (T, N):
        raise ValueError("depth_mm, drive_mm and leading must have the same shape (T, N)")
    phi = np.zeros((T, N))
    hist_d = [float(depth[0].min()), float(depth[0].max()) + 1e-12]
    hist_p = [0.0, 0.0]
    cur = np.zeros(N)
    for t in range(1, T):
        advance = max(float(depth[t].min() - depth[t - 1].min()), 0.0)
        scale = advance / params.advance_ref_mm
        new = cur.copy()
        leaders = np.flatnonzero(lead[t])
        if leaders.size:
            new[leaders] = cur[leaders] + saturated_increment(cur[leaders], drive[t, leaders],
                                                              params, scale)
            front = leaders[np.argmax(depth[t, leaders])]
            if depth[t, front] > hist_d[-1]:
                hist_d.append(float(depth[t, front]))
                hist_p.append(float(new[front]))
        followers = np.flatnonzero(~lead[t])
        if followers.size:
            new[followers] = np.interp(depth[t, followers], hist_d, hist_p)
        cur = new
        phi[t] = cur
    return phi
