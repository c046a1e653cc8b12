"""Path following for the four-segment PBN: estimated pose + path -> curvature -> segment lengths.

Everything here sees only what a real system sees: the estimate of one row (tracker frame,
torsion included), that row's encoder lengths and the path. Frames and the model are
those of :mod:`needlenav.estimation.needles.pbn4.model` (thesis (4.21)-(4.32)).

Two controllers share :class:`PathController`: the receding-horizon controller of
:mod:`.predictive` (the default: it steers the *leading tip*, predicting it through the
nominal model with the torsion law to the target plane), and the law below (§2-§3), which
steers the rear frame and is the predictive controller's starting point each solve and the
controller when no horizon is configured (``horizon=None``). Measured on the full loop bench
(nominal, ``feedback``, 57 insertions): target error median / p95 / max 0.14 / 1.74 / 3.46 mm
with the law, 0.09 / 0.26 / 1.67 mm with the horizon (docs/closed_loop.md).

1. The controlled pose: the rear frame X_r
------------------------------------------
The kinematics (4.24) act on the rear frame X_r (arc length l_r = min_i l_i): its position
moves along its x axis and its steering angles turn at dtheta/dl_r = kappa_V,
dpsi/dl_r = kappa_H. The leading tips are arcs of the current curvature ahead of it
(4.27)-(4.30), so they jump sideways whenever the offsets change — a direct feed-through
that would make a tip-based law chatter. The controller therefore steers X_r onto the path
(the body of a follow-the-leader needle then lies along it, and the leading tip sits on
the osculating arc ahead); the *stopping rule* uses the leading tip (CONTRACTS §6).

X_r is recovered from the estimate of the rear segment r = argmin_i l_i (its tip is
delta_t,r ~ 0 from X_r): with M the insertion frame (tracker -> insertion) and phi_r the
estimated torsion, the untwisted tip frame is R_u = R_x(-phi_r) M R_tr (choice 5 of the
model, T'_i = R_x(phi_i) T_i); removing the rear tip's own arc (4.28)-(4.30),
R_r = R_u R_arc(delta_t,r, kappa_V, kappa_H)^T, iterated twice because kappa depends on
(theta, psi) = (-asin R_r[2,0], atan2(R_r[1,0], R_r[0,0])) (R_r = R_z(psi) R_y(theta), 4.26).
The world pose of X_r is then p = M^-1 R_x(phi) (p_u - R_r p_arc), R = M^-1 R_x(phi) R_r.

Direction of travel. Torsion is a rotation about the insertion axis (4.32) of a needle
whose twist grows with depth (follow-the-leader: phi_r = Phi(l_r)), so X_r does not move
along its own x axis once it is off that axis: with p_u its untwisted position,

    d p / d l_r = M^-1 R_x(phi) ( x_r + (dphi/dl_r) e_x x p_u )

— a sideways sweep of (dphi/dl) rho per mm at a distance rho from the axis (0.55 deg/mm at
8 mm: 4.4 deg of apparent heading error). The law's heading is this direction of travel;
dphi/dl_r is the slope at the rear's depth of the twist profile the estimated rolls of the
four segments trace against their encoder depths (:class:`RollRate`). The same sweep turns the direction of travel:
with u = R_x(phi)(x_r + phi' e_x x p_u) and dp_u/dl = x_r, R_x commuting with e_x x,

    du/dl = R_x(phi) [ dx_r/dl  +  phi' (2 e_x x x_r + phi' e_x x (e_x x p_u)) + phi'' e_x x p_u ]

(the phi'' term is written here but the navigator passes phi'' = 0: estimated from
noisy rolls it cost more than it gave, docs/closed_loop.md) — the twist curvature (the
bracket's second term, mapped to the world) is as large as the
needle's own curvature when the needle runs 30 deg off the axis at 1 deg/mm of twist; the
inversion (§3) subtracts it from the desired curvature before it asks the offsets for the
rest.

Strategy ``feedback-no-roll`` (:func:`pose_from_estimate` with ``use_roll=False``): the
positions and the heading as estimated, the torsion taken as zero — the frame is built from
the heading alone, R_u = R_z(psi') R_y(theta') with (theta', psi') the heading's angles in
the insertion frame, which is what a system that tracks only the centre line must assume.

2. The law: linearised lateral / heading error, in the needle's normal plane
----------------------------------------------------------------------------
With P(s*), T, K the closest path point, its unit tangent and curvature vector
(:mod:`.path`), e = (I - T T^T)(p - P) the lateral error and eta = (I - T T^T) t the
heading error (t the needle's heading; |eta| = sin of the heading error), the desired
curvature vector (world, per mm of insertion) is

    c = (I - t t^T) [ K  -  e / L^2  -  2 eta / L ]                          (law)
    c <- c min(1, kappa_max / |c|),   kappa_max = k_hat * 20 mm               (saturation)

For the unicycle in 3D, p' = t, t' = c (per mm), the error dynamics linearised about the
path are e'' = c_perp - K = -e / L^2 - 2 e' / L: a critically damped second-order system
of natural length L in every normal direction — the classical linearised kinematic
path-following law of a car-like vehicle (Samson 1995; De Luca, Oriolo & Samson 1998,
"Feedback control of a nonholonomic car-like robot", §3.2) applied in the normal plane of a
3D curve, with the path's curvature as feed-forward. Secoli & Rodriguez y Baena (2013, 2016)
close the loop on the PBN's offsets with a kinematic model and an adaptive law; we do not
reproduce their adaptive law (its gains are not in the thesis) — the on-line k estimate of
the ``feedback`` strategy plays its part (the inversion below uses k_hat).

Gains from the needle: L is chosen so that 1 mm of lateral error asks for a quarter of
the curvature authority, 1 / L^2 = kappa_max / 4 per mm: L = 2 / sqrt(kappa_max)
= 14.7 mm for k = 9.25e-4 mm^-2 (kappa_max = 0.0185 mm^-1). The gains are per mm of
insertion, so the cruise speed (1 mm/s) only sets the step v / rate (0.1 mm at 10 Hz,
far below L) and the actuation lag's distance v tau (0.5-1 mm, also far below L: the
lag's phase loss at the loop's spatial frequency 1/L is ~ v tau / L = 4-7 %).

3. Inversion through the model: curvature -> offsets -> lengths
---------------------------------------------------------------
In the rear frame, (4.24) with R_r = R_z(psi) R_y(theta) gives the tangent's rate
dt/dl_r = -kappa_V z_r + kappa_H cos(theta) y_r (d t/d theta = -z_r,
d t/d psi = cos(theta) y_r). So for c_b = R^T c (body components),

    kappa_V = -c_b,z,     kappa_H = c_b,y / cos(theta)
    delta_V = kappa_V / k_hat + eps theta,   delta_H = kappa_H / k_hat + eps psi     (4.22 inverted)

— exactly :func:`needlenav.estimation.needles.pbn4.model.curvatures` inverted (tested).
Each offset is clipped to |delta| <= 20 mm (the needle's, CONTRACTS §6) and slewed at most
``max_offset_rate_mm_s`` (5 mm/s, a choice: a segment's actuator moves a few times the
cruise speed; it also keeps the estimate's noise from reaching the actuators row by row).
The commanded lengths follow :func:`needlenav.estimation.needles.pbn4.simulate.lengths_from_offsets`:
the lagging segment of each pair at the commanded rear depth d (advancing at the cruise speed
v = 1 mm/s, d(t + dt) = d(t) + v dt), the other ahead by |delta|.

A row whose estimate has no pose (the geometric method can be undefined) holds the last
offsets: nothing else is known.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ..estimation.needles.pbn4.model import arc_pose, curvatures, tip_offsets
from ..estimation.needles.pbn4.simulate import lengths_from_offsets
from ..geometry.frames import apply_inverse_transform, apply_transform
from ..geometry.rotations import quaternion_to_matrix, rot_x, rot_y, rot_z
from .path import Projection, ReferencePath
from .predictive import HorizonPrediction, HorizonSettings, HorizonSolver, HorizonState, command_profile

#: the closed loop's needle (CONTRACTS §6)
K_NEEDLE = 9.25e-4          # mm^-2, Table 4.1's largest
RADIUS_MM = 1.25
MAX_OFFSET_MM = 20.0
CRUISE_MM_S = 1.0


def kappa_max(k: float, max_offset_mm: float = MAX_OFFSET_MM) -> float:
    """The largest curvature the needle can be asked for: k * 20 mm (CONTRACTS §6), mm^-1."""
    return float(k) * max_offset_mm


@dataclass(frozen=True)
class Gains:
    """The law's natural length L (mm): k_e = 1 / L^2, k_h = 2 / L (critically damped).
    ``None``: L = 2 / sqrt(kappa_max) (module docstring, §2)."""

    length_mm: float | None = None
    max_offset_rate_mm_s: float = 5.0

    def natural_length(self, kmax: float) -> float:
        return float(self.length_mm) if self.length_mm is not None else 2.0 / math.sqrt(kmax)


@dataclass(frozen=True)
class ControlPose:
    """What the controller knows at one row (world = tracker frame, mm, rad).

    position ndarray(3) and rotation ndarray(3,3) of the rear frame X_r (torsion included;
    x axis = heading); theta, psi the untwisted steering angles (4.26) for the model's eps
    term; k the steering coefficient the inversion uses; lead_tip ndarray(3) the leading
    segment's estimated tip."""

    position: np.ndarray
    rotation: np.ndarray
    theta: float
    psi: float
    k: float
    lead_tip: np.ndarray
    motion: np.ndarray | None = None
    twist_curvature: np.ndarray | None = None
    rear_untwisted: np.ndarray | None = None
    front_twist: float = 0.0
    twist_gain: float = 1.0

    @property
    def heading(self) -> np.ndarray:
        """The direction X_r travels (unit, world): ``motion`` when known, else the frame's x axis."""
        return self.rotation[:, 0] if self.motion is None else self.motion


def _angles(R: np.ndarray) -> tuple[float, float]:
    """(theta, psi) of R = R_z(psi) R_y(theta) from its x axis (cos th cos ps, cos th sin ps, -sin th)."""
    x = R[:, 0]
    return -math.asin(float(np.clip(x[2], -1.0, 1.0))), math.atan2(float(x[1]), float(x[0]))


def pose_from_estimate(position: np.ndarray, quaternion: np.ndarray, roll_deg: np.ndarray, lengths: np.ndarray,
                       insertion_frame: np.ndarray, eps: float, k: float, use_roll: bool = True,
                       roll_rate: float = 0.0, roll_accel: float = 0.0) -> ControlPose | None:
    """The rear frame X_r from one row's estimate (module docstring, §1); None when undefined.

    position ndarray(N=4,3) tracker mm, quaternion ndarray(4,4) (w,x,y,z), roll_deg ndarray(4),
    lengths ndarray(4) the row's encoder lengths (mm), insertion_frame ndarray(4,4) M
    (tracker -> insertion), eps and k of the model. ``use_roll=False``: torsion taken as zero.
    ``roll_rate`` dphi_r/dl_r (rad per mm of the rear's depth) and ``roll_accel`` its
    derivative: the direction of travel then includes the twist's sweep (module docstring, §1).
    """
    L = np.asarray(lengths, dtype=float)
    r, lead = int(np.argmin(L)), int(np.argmax(L))
    M = np.asarray(insertion_frame, dtype=float)
    Rm = M[:3, :3]
    q = np.asarray(quaternion[r], dtype=float)
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(position[r])) and np.all(np.isfinite(position[lead]))):
        return None
    R_ins = Rm @ quaternion_to_matrix(q)
    p_ins = apply_transform(M, np.asarray(position[r], dtype=float))
    if use_roll:
        phi = math.radians(float(roll_deg[r])) if math.isfinite(float(roll_deg[r])) else 0.0
        Rx_inv = rot_x(-phi)
        R_u = Rx_inv @ R_ins
        p_u = Rx_inv @ p_ins
    else:
        phi = 0.0
        th, ps = _angles(R_ins)
        R_u = rot_z(ps) @ rot_y(th)
        p_u = p_ins
    dv, dh = L[0] - L[2], L[1] - L[3]
    R_r = R_u
    p_arc = np.zeros(3)
    for _ in range(2):
        th, ps = _angles(R_r)
        kv, kh = curvatures(dv, dh, th, ps, k, eps)
        s = float(tip_offsets(L, th, ps, eps)[r])
        p_arc, R_arc = arc_pose(s, kv, kh)
        R_r = R_u @ R_arc.T
    th, ps = _angles(R_r)
    Rx = rot_x(phi)
    p_r_u = p_u - R_r @ p_arc
    p_world = apply_inverse_transform(M, Rx @ p_r_u)
    R_world = Rm.T @ Rx @ R_r
    motion = twist = None
    if use_roll and roll_rate != 0.0:
        ex = np.array([1.0, 0.0, 0.0])
        v = Rm.T @ (Rx @ (R_r[:, 0] + roll_rate * np.cross(ex, p_r_u)))
        motion = v / np.linalg.norm(v)
        w = (roll_rate * (2.0 * np.cross(ex, R_r[:, 0]) + roll_rate * np.cross(ex, np.cross(ex, p_r_u)))
             + roll_accel * np.cross(ex, p_r_u))
        twist = Rm.T @ (Rx @ w)
    front = 0.0
    if use_roll and math.isfinite(float(roll_deg[lead])):
        front = math.radians(float(roll_deg[lead]))
    return ControlPose(position=p_world, rotation=R_world, theta=th, psi=ps, k=float(k),
                       lead_tip=np.asarray(position[lead], dtype=float).copy(), motion=motion,
                       twist_curvature=twist, rear_untwisted=np.array([*p_r_u, th, ps]), front_twist=front,
                       twist_gain=1.0 if use_roll else 0.0)


def desired_curvature(pose: ControlPose, proj: Projection, length_mm: float, kmax: float) -> np.ndarray:
    """The law of the module docstring (§2): desired curvature vector ndarray(3), world, mm^-1."""
    T = proj.t
    t = pose.heading
    e = pose.position - proj.p
    e = e - (e @ T) * T
    eta = t - (t @ T) * T
    c = proj.kappa - e / length_mm ** 2 - 2.0 * eta / length_mm
    c = c - (c @ t) * t
    n = float(np.linalg.norm(c))
    if n > kmax:
        c = c * (kmax / n)
    return c


def offsets_for_curvature(c_world: np.ndarray, pose: ControlPose, eps: float) -> tuple[float, float]:
    """(delta_V, delta_H) mm that give the curvature vector ``c_world`` through (4.22)/(4.24)
    at ``pose`` (module docstring, §3), before clipping."""
    c = np.asarray(c_world, dtype=float)
    if pose.twist_curvature is not None:
        c = c - pose.twist_curvature
    cb = pose.rotation.T @ c
    kv = -float(cb[2])
    kh = float(cb[1]) / max(math.cos(pose.theta), 1e-3)
    return kv / pose.k + eps * pose.theta, kh / pose.k + eps * pose.psi


def curvature_of_offsets(delta_v: float, delta_h: float, pose: ControlPose, eps: float) -> np.ndarray:
    """The forward model: world curvature vector ndarray(3) of offsets at ``pose`` (4.22)/(4.24)."""
    kv, kh = curvatures(delta_v, delta_h, pose.theta, pose.psi, pose.k, eps)
    c = pose.rotation @ np.array([0.0, kh * math.cos(pose.theta), -kv])
    return c if pose.twist_curvature is None else c + pose.twist_curvature


@dataclass(frozen=True)
class Command:
    """One row's command: lengths ndarray(4) mm, kappa ndarray(3) (desired, world, mm^-1; NaN
    when held), offsets (delta_V, delta_H) mm, lateral and heading error (mm, deg; NaN when
    unknown) and the path's arc length at the closest point s (mm)."""

    lengths: np.ndarray
    kappa: np.ndarray
    delta_v: float
    delta_h: float
    lateral_mm: float
    heading_deg: float
    s_mm: float


class PathController:
    """The path-following controller: the receding horizon of :mod:`.predictive` when
    ``horizon`` and ``insertion_frame`` are given (``obstacles``: a FieldLookup in the
    insertion frame, for the obstacle term), else the law (§2-§3). State: the last commanded
    offsets (slew limit) and the last solve (its knots, its prediction).

    ``step(pose, path, depth_next, dt, margin_mm)`` -> :class:`Command`; ``pose`` None holds
    the offsets. ``predict(pose, path, margin_mm)``: a solve on another path, state untouched.
    """

    def __init__(self, eps: float, k_nominal: float = K_NEEDLE, gains: Gains = Gains(),
                 max_offset_mm: float = MAX_OFFSET_MM, insertion_frame: np.ndarray | None = None,
                 horizon: HorizonSettings | None = None, speed_mm_s: float = CRUISE_MM_S, obstacles=None):
        self.eps = float(eps)
        self.k_nominal = float(k_nominal)
        self.gains = gains
        self.max_offset_mm = float(max_offset_mm)
        self.delta = (0.0, 0.0)
        self.M = None if insertion_frame is None else np.asarray(insertion_frame, float)
        self.speed = float(speed_mm_s)
        self.solver = None
        if horizon is not None and self.M is not None:
            self.solver = HorizonSolver(self.eps, self.max_offset_mm, gains.max_offset_rate_mm_s / self.speed, horizon,
                                        obstacles=obstacles)
        self._knots = None
        self._local: tuple | None = None
        self.prediction: HorizonPrediction | None = None   # the last solve's (world track)
        self._solved_from, self._solved_path, self._since_mm = (0.0, 0.0), None, 0.0

    def _slew(self, dv: float, dh: float, dt: float) -> tuple[float, float]:
        lim = self.max_offset_mm
        dv, dh = float(np.clip(dv, -lim, lim)), float(np.clip(dh, -lim, lim))
        step = self.gains.max_offset_rate_mm_s * dt
        pv, ph = self.delta
        return pv + float(np.clip(dv - pv, -step, step)), ph + float(np.clip(dh - ph, -step, step))

    def _in_insertion_frame(self, path: ReferencePath) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The path's points, target and end tangent in the insertion frame (the last path's kept)."""
        if self._local is None or self._local[0] is not path:
            R, o = self.M[:3, :3], self.M[:3, 3]
            self._local = (path, np.ascontiguousarray(path.points @ R.T + o), path.target @ R.T + o,
                           R @ path.end_tangent)
        return self._local[1:]

    def _solve(self, pose: ControlPose, path: ReferencePath, law: tuple[float, float],
               margin_mm: float) -> tuple[np.ndarray, HorizonPrediction]:
        """The receding-horizon solve (:mod:`.predictive`) on ``path`` from this row's state:
        (knots, their prediction, track mapped to the world). The controller's state is not changed."""
        pts, target, t_end = self._in_insertion_frame(path)
        lead = path.project(pose.lead_tip)
        j0 = int(np.clip(np.searchsorted(path.s, lead.s) - 1, 0, len(path.s) - 2))
        u0 = self.delta
        st = HorizonState(rear=pose.rear_untwisted, command=u0, front_lead_mm=max(abs(u0[0]), abs(u0[1])),
                          front_twist=pose.front_twist, k=pose.k, twist_gain=pose.twist_gain, margin_mm=margin_mm)
        # starts: the last row's knots, the law's offsets held, the path's curvature ahead inverted at this pose
        at = self.solver.at
        idx = np.minimum(np.searchsorted(path.s, lead.s + at), len(path.s) - 1)
        ahead = [offsets_for_curvature(path.kappa[i], pose, self.eps) for i in idx]
        starts = [np.tile(np.array(law, float), (len(at), 1)), np.array(ahead, float)]
        if self._knots is not None:
            starts.insert(0, self._knots)
        steps = self.solver.steps_for(path.length - lead.s)
        knots, _ = self.solver.solve(st, starts, pts, j0, target, t_end, steps)
        pred = self.solver.predict(st, knots, pts, j0, target, t_end, steps)
        world = apply_inverse_transform(self.M, pred.track) if len(pred.track) else pred.track
        return knots, dataclasses.replace(pred, track=world, heading=pred.heading @ self.M[:3, :3])

    def predict(self, pose: ControlPose, path: ReferencePath, margin_mm: float = 0.0) -> HorizonPrediction | None:
        """What the receding-horizon controller would do on ``path`` from ``pose`` (world track);
        None without the horizon (the law) or a pose. For the replanning policy's comparison."""
        if self.solver is None or pose is None or pose.rear_untwisted is None:
            return None
        return self._solve(pose, path, self._law(pose, path.project(pose.position))[1], margin_mm)[1]

    def _law(self, pose: ControlPose, proj: Projection) -> tuple[np.ndarray, tuple[float, float]]:
        """The law's desired curvature (§2) and its offsets (§3, before clipping and slew)."""
        c = desired_curvature(pose, proj, self.gains.natural_length(kappa_max(self.k_nominal)),
                              kappa_max(pose.k, self.max_offset_mm))
        return c, offsets_for_curvature(c, pose, self.eps)

    def hold(self, depth_next: float) -> Command:
        dv, dh = self.delta
        lengths = lengths_from_offsets(np.array([depth_next]), np.array([dv]), np.array([dh]))[0]
        return Command(lengths, np.full(3, np.nan), dv, dh, math.nan, math.nan, math.nan)

    def step(self, pose: ControlPose | None, path: ReferencePath, depth_next: float, dt: float,
             margin_mm: float = 0.0) -> Command:
        if pose is None:
            return self.hold(depth_next)
        proj = path.project(pose.position)
        if self.solver is not None and pose.rear_untwisted is not None:
            # solved again every solve_every_mm of insertion (and at once on a new path), from the
            # law's offsets among its starts; between solves the command follows the last profile
            if (self._knots is None or path is not self._solved_path
                    or self._since_mm >= self.solver.settings.solve_every_mm - 1e-9):
                self._knots, self.prediction = self._solve(pose, path, self._law(pose, proj)[1], margin_mm)
                self._solved_from, self._solved_path, self._since_mm = self.delta, path, 0.0
            self._since_mm += self.speed * dt
            dv, dh = command_profile(self._since_mm, float(self._solved_from[0]), float(self._solved_from[1]),
                                     self._knots, self.solver.at)
            c = curvature_of_offsets(dv, dh, pose, self.eps)
        else:
            c, (dv, dh) = self._law(pose, proj)
        dv, dh = self._slew(dv, dh, dt)
        self.delta = (dv, dh)
        lengths = lengths_from_offsets(np.array([depth_next]), np.array([dv]), np.array([dh]))[0]
        e = pose.position - proj.p
        lateral = float(np.linalg.norm(e - (e @ proj.t) * proj.t))
        heading = math.degrees(math.acos(float(np.clip(pose.heading @ proj.t, -1.0, 1.0))))
        return Command(lengths, c, dv, dh, lateral, heading, proj.s)


class RollRate:
    """dphi/dl (rad/mm) at the rear's depth from the estimated twist profile Phi(l).

    Follow-the-leader (the filter's model, thesis §4.3.1): segment i at depth l_i has the
    twist the front had there, phi_i = Phi(l_i); every row's four (l_i, phi_i) are samples
    of one profile, and the leaders laid it down ahead of the rear. The slope at the rear's
    depth l_r and its second derivative are those of the least-squares parabola through the
    samples within +-``half_window_mm`` of l_r (all rows kept while they can still fall in that window) — centred, so it does
    not lag a growing twist as a slope of the rear's own roll over time would. (0, 0) until
    the samples span 1 mm.
    """

    def __init__(self, half_window_mm: float = 3.0):
        self.h = float(half_window_mm)
        self.d: list[np.ndarray] = []
        self.p: list[np.ndarray] = []

    def push(self, lengths: np.ndarray, roll_rad: np.ndarray) -> tuple[float, float]:
        """Add a row's lengths ndarray(4) and rolls ndarray(4) (rad); (dphi/dl, d2phi/dl2) at l_r."""
        L = np.asarray(lengths, float)
        phi = np.asarray(roll_rad, float)
        ok = np.isfinite(phi)
        if ok.any():
            self.d.append(L[ok])
            self.p.append(phi[ok])
        lr = float(L.min())
        while self.d and self.d[0].max() < lr - self.h:
            self.d.pop(0)
            self.p.pop(0)
        if not self.d:
            return 0.0, 0.0
        d = np.concatenate(self.d)
        p = np.concatenate(self.p)
        sel = np.abs(d - lr) <= self.h
        d, p = d[sel], p[sel]
        if len(d) < 3 or d.max() - d.min() < 1.0:
            return 0.0, 0.0
        x = d - lr
        A = np.stack([np.ones_like(x), x, x * x], axis=1)
        coef, *_ = np.linalg.lstsq(A, p, rcond=None)
        return float(coef[1]), float(2.0 * coef[2])


class OffsetSchedule:
    """Open loop: offsets as a function of the rear's commanded depth (mm), linear between
    the samples ``depth`` ndarray(S) (increasing), ``delta_v``, ``delta_h`` ndarray(S); the
    last value is held past the end. The same slew and clipping as the feedback law."""

    def __init__(self, depth: np.ndarray, delta_v: np.ndarray, delta_h: np.ndarray, kappa: np.ndarray):
        self.depth = np.asarray(depth, float)
        self.delta_v = np.asarray(delta_v, float)
        self.delta_h = np.asarray(delta_h, float)
        self.kappa = np.asarray(kappa, float)

    def command(self, depth_now: float, depth_next: float) -> Command:
        dv = float(np.interp(depth_now, self.depth, self.delta_v))
        dh = float(np.interp(depth_now, self.depth, self.delta_h))
        kap = np.array([np.interp(depth_now, self.depth, self.kappa[:, a]) for a in range(3)])
        lengths = lengths_from_offsets(np.array([depth_next]), np.array([dv]), np.array([dh]))[0]
        return Command(lengths, kap, dv, dh, math.nan, math.nan, math.nan)
