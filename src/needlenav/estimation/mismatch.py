"""Model mismatch: how the simulated *truth* may disobey the filters' model (one home).

The filters of this package are built on the same rules the simulators use to make the
truth — (4.1)'s constant steering coefficient, (4.40)-(4.41)'s torsion law with
follow-the-leader, segments that sit where the encoders say. A :class:`Mismatch` is a set
of truth-side perturbations that the simulators (``needles/spbn/simulate.py``,
``needles/pbn4/simulate.py``, argument ``mismatch=``) apply while the filter keeps its
nominal model; :data:`NONE` (the default) changes nothing, bit for bit.

Perturbations (every one acts on the truth only; the log's encoder lengths and the
``params.toml`` the simulator writes keep the filter's nominal values):

* ``steering`` f_k — the truth's steering coefficient is f_k times the filter's:
  k_true = f_k k (``[needle] k`` stays k). ×0.5 / ×2 in the bench.
* ``torsion`` f_t — the torsion law's amplitude a of (4.41) times f_t (b, c, d, phi_max
  unchanged): every increment, hence the torsion below phi_max, scales by f_t exactly.
  The filters know the law only through their priors (the sPBN's torsion-rate bound, the
  PBN4's rate-state prior), so ×0.5 / ×1.5 tests what they assumed.
* ``slip_deg_per_sqrt_mm`` sigma_s — the rear segment slips away from follow-the-leader:
  a segment that is behind the front of the needle (l_i < max_j l_j) adds a random walk
  to its torsion, w_i += sigma_s sqrt(dl_i) N(0, 1) per row, dl_i its own advance in mm;
  w_i is held (not reset) while the segment leads, so its torsion stays continuous, and
  its total is phi_i = phi_FTL,i + w_i. Var w_i = sigma_s^2 x (mm advanced while behind).
  The random walk draws from its own stream (:func:`child_rng` of the simulator's seed), so
  the sensor noise and dropouts of a run are the same with and without slip.
* ``curvature_amplitude`` a, ``curvature_period_mm`` P, ``curvature_phase_rad`` p0 —
  tissue inhomogeneity, the steering coefficient varies with depth s (the rear's insertion
  length, mm): k(s) = k_true (1 + a sin(2 pi s / P + p0)). It enters the kinematics (4.1) /
  (4.24) at every integration sub-step and the leader's transform (4.6)-(4.9) at each row.
* ``lag_s`` tau — actuation lag: the segments follow the commanded (encoder) lengths u(t)
  through a first-order system tau l' = u - l, solved exactly for u linear between rows
  (:func:`first_order_lag`); the encoders report u, the needle moves with l. In steady
  cruise the needle is v1 tau behind its encoders (0.5 mm at 1 mm/s, tau = 0.5 s).

Presets (CONTRACTS §6, the closed loop's ``--mismatch``), drawn per seed by :func:`draw`:

| preset | steering | torsion | slip | curvature vs depth | lag |
|---|---|---|---|---|---|
| ``none`` | ×1 | ×1 | 0 | 0 | 0 |
| ``nominal`` | ×U(0.8, 1.2) | ×U(0.5, 1.5) | 0.05 °/√mm | ±15 %, 50 mm, phase U(0, 2 pi) | 0.5 s |
| ``severe`` | ×U(0.6, 1.4) | ×U(0.3, 2.0) | 0.15 °/√mm | ±30 %, 50 mm, phase U(0, 2 pi) | 1.0 s |

Choices where CONTRACTS §6 is silent: the curvature's "±15 %" is the amplitude a of the
sine (not a uniform draw); its period is 50 mm for both presets; the phase is uniform on
[0, 2 pi); the draws are independent and in the order steering, torsion, phase.
:meth:`Mismatch.to_dict` is what the simulators (and the closed loop) write into
``params.toml`` ``[simulation] mismatch``; :func:`from_dict` reads it back;
:meth:`Mismatch.simulation_table` gives the whole ``[simulation]`` entries of a run, and
:func:`draw_for_seed` draws a preset on its own child stream of a run's seed.

Sample by sample. The closed loop's true needle (``needles/pbn4/truth.py``) applies the
same perturbations one command at a time: :meth:`Mismatch.lag_step` (:func:`lag_step`,
one interval of :func:`first_order_lag`) and :meth:`Mismatch.slip_step`
(:func:`slip_increment`, one row of :func:`slip_walk`). The batch functions are loops
over these, so the two agree bit for bit on the same samples and draws.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ..errors import BadInputError

__all__ = ["Mismatch", "NONE", "PRESETS", "draw", "draw_for_seed", "from_dict", "first_order_lag", "lag_step",
           "slip_walk", "slip_increment", "child_rng"]

#: stream key of the slip random walk (a child of the simulator's seed)
SLIP_STREAM = 0x511
#: stream key of :func:`draw_for_seed` (the closed loop's per-seed draw of a preset)
DRAW_STREAM = 0x3D5


@dataclass(frozen=True)
class Mismatch:
    """Truth-side perturbations (module docstring). Defaults: no mismatch."""

    steering: float = 1.0
    torsion: float = 1.0
    slip_deg_per_sqrt_mm: float = 0.0
    curvature_amplitude: float = 0.0
    curvature_period_mm: float = 50.0
    curvature_phase_rad: float = 0.0
    lag_s: float = 0.0

    def __post_init__(self):
        for name in ("steering", "torsion", "curvature_period_mm"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise BadInputError(f"mismatch: {name} must be a finite number > 0, got {v!r}")
        for name in ("slip_deg_per_sqrt_mm", "lag_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise BadInputError(f"mismatch: {name} must be a finite number >= 0, got {v!r}")
        a = self.curvature_amplitude
        if not (isinstance(a, (int, float)) and math.isfinite(a) and 0 <= a < 1):
            raise BadInputError(f"mismatch: curvature_amplitude must lie in [0, 1), got {a!r}")
        if not (isinstance(self.curvature_phase_rad, (int, float)) and math.isfinite(self.curvature_phase_rad)):
            raise BadInputError(f"mismatch: curvature_phase_rad must be finite, got {self.curvature_phase_rad!r}")

    @property
    def is_none(self) -> bool:
        """True when the truth is the nominal model (the simulators then take today's path)."""
        return self == NONE

    # --- the perturbations, as the simulators use them ----------------------------------
    def true_k(self, k: float) -> float:
        """The truth's steering coefficient for the filter's ``k`` (mm^-2)."""
        return float(k) if self.steering == 1.0 else float(k) * self.steering

    def curvature_factor(self, depth_mm):
        """1 + a sin(2 pi s / P + p0) at depth(s) s (mm): float for a float, else ndarray."""
        if self.curvature_amplitude == 0.0:
            return 1.0 if np.ndim(depth_mm) == 0 else np.ones(np.shape(depth_mm))
        arg = 2.0 * np.pi * np.asarray(depth_mm, dtype=float) / self.curvature_period_mm + self.curvature_phase_rad
        out = 1.0 + self.curvature_amplitude * np.sin(arg)
        return float(out) if np.ndim(depth_mm) == 0 else out

    @property
    def varies_with_depth(self) -> bool:
        return self.curvature_amplitude != 0.0

    def torsion_params(self, torsion):
        """The torsion law's parameters (a :class:`..needles.torsion.TorsionParams`) with the
        amplitude a scaled by ``torsion`` (the same object when ×1)."""
        if self.torsion == 1.0:
            return torsion
        return dataclasses.replace(torsion, a_deg=torsion.a_deg * self.torsion)

    def lagged(self, t: np.ndarray, commanded: np.ndarray) -> np.ndarray:
        """The lengths the needle really has for commanded (encoder) lengths ndarray(T, N):
        :func:`first_order_lag` with tau = ``lag_s``; the input itself when tau = 0."""
        if self.lag_s == 0.0:
            return commanded
        return first_order_lag(t, commanded, self.lag_s)

    def slip(self, lengths: np.ndarray, rng) -> np.ndarray | None:
        """The slip random walk ndarray(T, N) rad for the true lengths ndarray(T, N), or None
        without slip (:func:`slip_walk`)."""
        if self.slip_deg_per_sqrt_mm == 0.0:
            return None
        return slip_walk(lengths, math.radians(self.slip_deg_per_sqrt_mm), rng)

    # --- the same perturbations one sample at a time (the closed loop's true needle) -----
    def lag_step(self, actual: np.ndarray, commanded_prev: np.ndarray, commanded: np.ndarray,
                 h: float) -> np.ndarray:
        """One sample of :meth:`lagged`: the lengths ndarray(N) after ``h`` seconds for the
        command moving linearly from ``commanded_prev`` to ``commanded`` (:func:`lag_step`);
        ``commanded`` itself when tau = 0. Stepping it through a log's rows gives
        :meth:`lagged` of that log bit for bit."""
        if self.lag_s == 0.0:
            return commanded
        return lag_step(actual, commanded_prev, commanded, h, self.lag_s)

    @property
    def slip_rad_per_sqrt_mm(self) -> float:
        """sigma_s in rad / sqrt(mm) (the walk's unit inside the code)."""
        return math.radians(self.slip_deg_per_sqrt_mm)

    def slip_step(self, lengths_prev: np.ndarray, lengths: np.ndarray, z: np.ndarray) -> np.ndarray:
        """One row of :meth:`slip`'s random walk: the increment ndarray(N) rad of each
        segment from the previous true lengths to these, for standard normals ``z``
        ndarray(N) (:func:`slip_increment`). Without slip: zeros."""
        if self.slip_deg_per_sqrt_mm == 0.0:
            return np.zeros(np.shape(lengths))
        return slip_increment(lengths_prev, lengths, self.slip_rad_per_sqrt_mm, z)

    def simulation_table(self, k_filter: float, **settings) -> dict:
        """The ``params.toml`` ``[simulation]`` entries of a run with this mismatch: the
        caller's ``settings`` (e.g. ``preset="nominal", seed=3``; None values dropped, TOML
        has no null), ``k_true`` (:meth:`true_k`), ``k_filter`` and ``mismatch``
        (:meth:`to_dict`) — the keys the batch simulators write."""
        out = {key: v for key, v in settings.items() if v is not None}
        out.update({"k_true": self.true_k(k_filter), "k_filter": float(k_filter), "mismatch": self.to_dict()})
        return out

    def to_dict(self) -> dict:
        """Plain floats, for ``params.toml`` ``[simulation] mismatch`` (round trip: :func:`from_dict`)."""
        return {f.name: float(getattr(self, f.name)) for f in dataclasses.fields(self)}

    def label(self) -> str:
        """A short name of what differs from the nominal model, e.g. ``torsion×0.5`` (``none``)."""
        parts = []
        if self.steering != 1.0:
            parts.append(f"k×{self.steering:g}")
        if self.torsion != 1.0:
            parts.append(f"torsion×{self.torsion:g}")
        if self.slip_deg_per_sqrt_mm:
            parts.append(f"slip{self.slip_deg_per_sqrt_mm:g}")
        if self.curvature_amplitude:
            parts.append(f"curv±{100 * self.curvature_amplitude:g}%")
        if self.lag_s:
            parts.append(f"lag{self.lag_s:g}s")
        return "+".join(parts) or "none"


NONE = Mismatch()


def from_dict(d: dict) -> Mismatch:
    """:class:`Mismatch` from :meth:`Mismatch.to_dict`'s dict; BadInputError for unknown keys."""
    names = {f.name for f in dataclasses.fields(Mismatch)}
    extra = sorted(set(d) - names)
    if extra:
        raise BadInputError(f"mismatch: unknown key(s) {', '.join(extra)} (known: {', '.join(sorted(names))})")
    return Mismatch(**{k: float(v) for k, v in d.items()})


#: CONTRACTS §6 presets: (steering range, torsion range, slip deg/sqrt(mm), curvature
#: amplitude, period mm, lag s); a range (lo, hi) is drawn uniformly, a number is fixed
PRESETS = {
    "none": {"steering": 1.0, "torsion": 1.0, "slip": 0.0, "curvature": 0.0, "period_mm": 50.0, "lag_s": 0.0},
    "nominal": {"steering": (0.8, 1.2), "torsion": (0.5, 1.5), "slip": 0.05, "curvature": 0.15,
                "period_mm": 50.0, "lag_s": 0.5},
    "severe": {"steering": (0.6, 1.4), "torsion": (0.3, 2.0), "slip": 0.15, "curvature": 0.30,
               "period_mm": 50.0, "lag_s": 1.0},
}


def draw(preset: str, rng=None) -> Mismatch:
    """A concrete :class:`Mismatch` of ``preset`` (``none``, ``nominal``, ``severe``).

    ``rng``: a numpy Generator or a seed (``np.random.default_rng(rng)`` once); the draws
    are steering, torsion, curvature phase, in that order (``none`` draws nothing).
    Deterministic per seed. BadInputError for an unknown preset.
    """
    if preset not in PRESETS:
        raise BadInputError(f"unknown mismatch preset {preset!r} (known: {', '.join(PRESETS)})")
    p = PRESETS[preset]
    if preset == "none":
        return NONE
    rng = np.random.default_rng(rng)
    steering = float(rng.uniform(*p["steering"]))
    torsion = float(rng.uniform(*p["torsion"]))
    phase = float(rng.uniform(0.0, 2.0 * math.pi))
    return Mismatch(steering=steering, torsion=torsion, slip_deg_per_sqrt_mm=p["slip"],
                    curvature_amplitude=p["curvature"], curvature_period_mm=p["period_mm"],
                    curvature_phase_rad=phase, lag_s=p["lag_s"])


def draw_for_seed(preset: str, seed) -> Mismatch:
    """:func:`draw` of ``preset`` on the child stream :data:`DRAW_STREAM` of ``seed`` (an int,
    SeedSequence or Generator; :func:`child_rng`), so that a run that draws its sensor
    noise (or anything else) from ``seed`` itself gets a mismatch independent of it — the
    closed loop's per-seed draw (CONTRACTS §6). Deterministic per seed."""
    return draw(preset, child_rng(seed, DRAW_STREAM))


def lag_step(l_prev: np.ndarray, u_prev: np.ndarray, u: np.ndarray, h: float, tau: float) -> np.ndarray:
    """One sample of :func:`first_order_lag`: tau l' = u - l over ``h`` seconds with the input
    linear from ``u_prev`` to ``u`` (slope g = (u - u_prev) / h, 0 when h = 0), from
    l(0) = ``l_prev``:  l = u - tau g + (l_prev - u_prev + tau g) e^{-h / tau}  (tau > 0)."""
    g = (u - u_prev) / h if h > 0 else 0.0
    e = math.exp(-h / tau)
    return u - tau * g + (l_prev - u_prev + tau * g) * e


def first_order_lag(t: np.ndarray, u: np.ndarray, tau: float) -> np.ndarray:
    """Response l ndarray(T, ...) of tau l' = u - l to the input u ndarray(T, ...), l(t0) = u(t0).

    Exact for u linear between the samples t ndarray(T) s (slope g = du/dt on the interval
    of length h): l_k = u_k - tau g + (l_{k-1} - u_{k-1} + tau g) e^{-h / tau}. So a held
    input is approached as e^{-t/tau} and a ramp of speed v is followed v tau behind.
    """
    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float)
    if not tau > 0:
        return u.copy()
    out = np.empty_like(u)
    out[0] = u[0]
    for k in range(1, t.shape[0]):
        out[k] = lag_step(out[k - 1], u[k - 1], u[k], t[k] - t[k - 1], tau)
    return out


def slip_walk(lengths: np.ndarray, sigma_rad_per_sqrt_mm: float, rng) -> np.ndarray:
    """The rear segments' slip ndarray(T, N) rad: a random walk per segment that moves only
    while the segment is behind the front (l_i < max_j l_j - 1e-9), by
    sigma sqrt(max(l_i(k) - l_i(k-1), 0)) N(0, 1) per row; 0 at the first row.
    ``rng``: Generator or seed (``np.random.default_rng`` once)."""
    L = np.asarray(lengths, dtype=float)
    rng = np.random.default_rng(rng)
    T, N = L.shape
    noise = rng.standard_normal((T, N))
    steps = np.zeros((T, N))
    steps[1:] = slip_increment(L[:-1], L[1:], sigma_rad_per_sqrt_mm, noise[1:])
    return np.cumsum(steps, axis=0)


def slip_increment(lengths_prev: np.ndarray, lengths: np.ndarray, sigma_rad_per_sqrt_mm: float,
                   z: np.ndarray) -> np.ndarray:
    """One row of :func:`slip_walk` (any leading axes, segments last): sigma sqrt(max(l_i -
    l_i,prev, 0)) z_i for a segment behind the front (l_i < max_j l_j - 1e-9), else 0.
    The walk's N(0, 1) draws ``z`` are the caller's: :func:`slip_walk` draws one per row and
    segment, the first row's unused, and so does a stepper that wants the same stream."""
    adv = np.maximum(lengths - lengths_prev, 0.0)
    behind = lengths < lengths.max(axis=-1, keepdims=True) - 1e-9
    return np.where(behind, sigma_rad_per_sqrt_mm * np.sqrt(adv) * z, 0.0)


def child_rng(seed, key: int = SLIP_STREAM) -> np.random.Generator:
    """A Generator on a child stream of ``seed`` (int, SeedSequence, Generator or None) that
    does not disturb the streams the simulator draws from ``seed`` itself."""
    if isinstance(seed, np.random.Generator):
        ss = seed.bit_generator.seed_seq
    elif isinstance(seed, np.random.SeedSequence):
        ss = seed
    else:
        ss = np.random.SeedSequence(seed)
    return np.random.default_rng(np.random.SeedSequence(entropy=ss.entropy, spawn_key=tuple(ss.spawn_key) + (key,)))
