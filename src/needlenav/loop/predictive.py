"""Receding-horizon steering of the four-segment PBN's *leading tip* (model-predictive control).

Why the leading tip, and why predictive
---------------------------------------
What the loop is judged on is the leading tip: it cuts the tissue (the true track whose
clearance is measured is its centre line) and it is the point that must reach the target
(CONTRACTS §6). In the model (thesis (4.24)-(4.32)) it is not a point the kinematics move
directly: the rear frame X_r moves by (4.24), the leading tip is the end of the arc of the
*current* curvature ``lead`` = max_i delta_t,i ahead of it (4.27)-(4.30), and it is turned
about the insertion axis by the twist the front has made (4.32). Steering X_r onto the
path (the law of :mod:`.controller`) leaves the leading tip ``lead`` mm ahead on the
osculating arc — off the path wherever its curvature changes within ``lead`` (up to 20 mm),
and swept sideways by the twist (measured: 3.5 mm at the target on L4-hippocampus tilt 12
with the rear within 0.2 mm of the path all along). Both effects are in the nominal model,
so the controller predicts them: it chooses the offsets whose predicted leading-tip track
stays on the path and ends on the target.

The prediction (the nominal model, what the controller knows)
-------------------------------------------------------------
Insertion frame; the rear's depth d counted from now. State: the *untwisted* rear pose
y = (x, y, z, theta, psi) (:func:`.controller.pose_from_estimate` removes the estimated
twist of the rear segment and the rear tip's own arc), the offsets (delta_V, delta_H), the
front's depth D and its twist Phi_f (the estimated roll of the leading segment:
follow-the-leader, the front carries the newest twist). Per step h of rear depth:

* offsets: the commanded profile u(d), moved at most ``slew`` mm per mm (the actuators'
  5 mm/s at 1 mm/s) and clipped to |delta| <= 20 mm; no actuation lag (the nominal model
  has none);
* rear (4.24), explicit midpoint, offsets linear over the step, k = k_hat (the EKF's):
  p' = (cos th cos ps, cos th sin ps, -sin th), theta' = k (delta_V - eps theta),
  psi' = k (delta_H - eps psi);
* front: D = d + max(|delta_V|, |delta_H|) (each pair's lagging segment at the rear,
  :func:`~needlenav.estimation.needles.pbn4.simulate.lengths_from_offsets`); where D passes
  its largest value so far the leaders add the torsion increments (4.40)-(4.41)
  (:func:`~needlenav.estimation.needles.torsion.increment_rad`) scaled by the advance /
  0.1 mm, driven by sign_i delta_t,i = delta_V - (eps/2) theta (the vertical pair's
  leader, either sign) and delta_H - (eps/2) psi; times ``twist_gain`` (1: the nominal
  law; 0 for the strategy that takes the torsion as zero);
* leading tip: the segment with the largest delta_t,i = l_i - l_r - (eps/2) sign_i angle_i
  (:func:`~needlenav.estimation.needles.pbn4.model.tip_offsets`), its tip
  R_x(Phi_f) (p_r + R_r arc(delta_t, kappa_V, kappa_H)) (4.28)-(4.32).

The choice: a least-squares fit over the horizon
-------------------------------------------------
The commanded profile is piecewise linear in d from the offsets commanded when the solve
starts (d = 0) through knots u_1..u_n at ``knots_mm`` ahead (2, 5, 10, 18, 30, 50 mm), held
after the last: 12 unknowns. They minimise

    J = sum_j w h |tip_j - P(tip_j)|^2 + W |tip_stop - target|^2
        + w_o h sum_j max(0, m_j - c(tip_j))^2 + lam sum_i |u_i - u_{i-1}|^2

over the horizon — to the target plane and ``beyond_target_mm`` (10 mm) past the leading
tip's remaining path, at most ``horizon_mm`` (150 mm), in steps h = 0.5 mm: P the closest
point of the path (polyline, local search), tip_stop the predicted leading tip where it
crosses the target plane (the stopping rule's plane through the target normal to the
path's end tangent, interpolated between steps; the prediction ends there; no term when it
does not get there). The obstacle term is on only where the scene is known (the ``replan``
strategy): c the scene's trilinearly interpolated surface clearance
(:func:`needlenav.planning.validity.lookup_point`) less the needle radius and the field's
overestimate bound E (so the exact clearance keeps the margin), m_j the margin (the
replanning policy's 2 sigma + 0.25 mm) relaxed to half the distance to the path's first
point or to the target near them (a target may lie closer than m to an obstacle).

Solved by Levenberg-Marquardt (forward-difference Jacobian, 6 iterations, knots projected
onto |u| <= 20 mm), started from the best of: the previous solve's knots, the law of
:mod:`.controller` held, and the path's curvature at the knots ahead inverted through the
model at this pose (a long horizon from a held command predicts the twist a path-shaped
profile avoids; measured: a cold start from the law alone fell into a zig-zag minimum on
L3-stn tilt 12 and touched). Solved again every ``solve_every_mm`` (0.5 mm) of insertion
and at once on a new path; between solves the command follows the profile, then the next
solve starts from the next estimate (receding horizon) — which is what corrects the model's
errors (k, the torsion constants, the lag, the curvature's variation with depth, the slip:
the nominal model knows none of them). k is the estimate's k_hat, so the on-line k of the
filter enters the prediction.

Receding-horizon control: Mayne, Rawlings, Rao & Scokaert (2000), "Constrained model
predictive control: stability and optimality", Automatica 36, 789-814.

Choices: w = 1 per mm, W = 20 (the target error is worth 20 mm of path at 1 mm off),
w_o = 100 per mm, lam = 0.01 mm^-2 (a 10 mm change of offset costs as much as 1 mm off the
path over 1 mm). Costs (measured with both cores busy, so upper bounds): a prediction
~0.9 us per step (147 us for 160 steps, with the call's overhead), a 160-step solve ~9 ms;
an insertion of 70 mm solves ~140 times.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from ..estimation.needles.pbn4.model import arc_series
from ..estimation.needles.torsion import TorsionParams, increment_rad
from ..planning.validity import lookup_point


@dataclass(frozen=True)
class HorizonSettings:
    """The receding-horizon controller's settings (module docstring)."""

    horizon_mm: float = 150.0
    beyond_target_mm: float = 10.0
    step_mm: float = 0.5
    knots_mm: tuple = (2.0, 5.0, 10.0, 18.0, 30.0, 50.0)
    path_weight_per_mm: float = 1.0
    target_weight: float = 20.0
    smoothness: float = 0.01
    obstacle_weight_per_mm: float = 100.0
    iterations: int = 6
    solve_every_mm: float = 0.5
    difference_mm: float = 1e-3


@njit(cache=True)
def command_profile(s, u0v, u0h, knots, at):
    """The commanded profile at depth s ahead: piecewise linear from (u0v, u0h) at 0 through
    the knots ndarray(n, 2) at ``at`` ndarray(n) mm, held after the last."""
    prev_s, pv, ph = 0.0, u0v, u0h
    for i in range(at.shape[0]):
        if s <= at[i]:
            f = (s - prev_s) / (at[i] - prev_s)
            return pv + f * (knots[i, 0] - pv), ph + f * (knots[i, 1] - ph)
        prev_s, pv, ph = at[i], knots[i, 0], knots[i, 1]
    return pv, ph


@njit(cache=True)
def _closest(pts, j, qx, qy, qz, back, ahead):
    """The closest point of the polyline ``pts`` ndarray(S, 3) to q among the segments
    j - back .. j + ahead: (segment index, x, y, z)."""
    n = pts.shape[0]
    lo = max(0, j - back)
    hi = min(n - 2, j + ahead)
    best, bj = 1e300, lo
    bx, by, bz = pts[lo, 0], pts[lo, 1], pts[lo, 2]
    for i in range(lo, hi + 1):
        a0, a1, a2 = pts[i, 0], pts[i, 1], pts[i, 2]
        e0, e1, e2 = pts[i + 1, 0] - a0, pts[i + 1, 1] - a1, pts[i + 1, 2] - a2
        ee = e0 * e0 + e1 * e1 + e2 * e2
        f = 0.0
        if ee > 1e-18:
            f = ((qx - a0) * e0 + (qy - a1) * e1 + (qz - a2) * e2) / ee
            f = min(max(f, 0.0), 1.0)
        c0, c1, c2 = a0 + f * e0, a1 + f * e1, a2 + f * e2
        d = (c0 - qx) ** 2 + (c1 - qy) ** 2 + (c2 - qz) ** 2
        if d < best:
            best, bj, bx, by, bz = d, i, c0, c1, c2
    return bj, bx, by, bz


@njit(cache=True)
def _lead_tip(x, y, z, th, ps, dv, dh, phi, k, eps):
    """The leading tip (insertion frame) of the rear pose (x, y, z, th, ps) with offsets
    (dv, dh) and front twist phi: R_x(phi) (p_r + R_z(ps) R_y(th) arc) — scalars, no arrays."""
    h = 0.5 * eps
    s = max(max(dv, 0.0) - h * th, max(dh, 0.0) - h * ps, max(-dv, 0.0) + h * th, max(-dh, 0.0) + h * ps)
    xv, xh = k * (dv - eps * th) * s, k * (dh - eps * ps) * s
    S, C, _, _, _ = arc_series(xv * xv + xh * xh)
    p0, p1, p2 = s * S, s * xh * C, -s * xv * C          # arc_pose's position (4.28)-(4.30)
    ct, st, cp, sp = math.cos(th), math.sin(th), math.cos(ps), math.sin(ps)
    a = ct * p0 + st * p2                                  # R_y(theta) p
    c = -st * p0 + ct * p2
    u0 = x + cp * a - sp * p1                              # p_r + R_z(psi)(...)
    u1 = y + sp * a + cp * p1
    u2 = z + c
    cf, sf = math.cos(phi), math.sin(phi)
    return u0, cf * u1 - sf * u2, sf * u1 + cf * u2


@njit(cache=True)
def _lead_heading(th, ps, dv, dh, phi, k, eps):
    """The leading tip's unit tangent (insertion frame): R_x(phi) R_z(ps) R_y(th) R_arc e_x,
    R_arc e_x = (1 - C w, S xi_H, -S xi_V) for the arc's rotation vector (0, xi_V, xi_H)."""
    h = 0.5 * eps
    s = max(max(dv, 0.0) - h * th, max(dh, 0.0) - h * ps, max(-dv, 0.0) + h * th, max(-dh, 0.0) + h * ps)
    xv, xh = k * (dv - eps * th) * s, k * (dh - eps * ps) * s
    w = xv * xv + xh * xh
    S, C, _, _, _ = arc_series(w)
    p0, p1, p2 = 1.0 - C * w, S * xh, -S * xv
    ct, st, cp, sp = math.cos(th), math.sin(th), math.cos(ps), math.sin(ps)
    a = ct * p0 + st * p2
    c = -st * p0 + ct * p2
    u0 = cp * a - sp * p1
    u1 = sp * a + cp * p1
    cf, sf = math.cos(phi), math.sin(phi)
    return u0, cf * u1 - sf * c, sf * u1 + cf * c


@njit(cache=True)
def rollout(knots, at, y0, u0v, u0h, front0, phi0, k, eps, twist_gain, tors, ref_mm, pts, j0, target, t_end,
            step, n_steps, slew, umax, w_path, w_target, entry, margin, w_clear, grid, inv, has_mask, mask, radius,
            res, track, heading):
    """One prediction (module docstring); writes the residuals into ``res`` ndarray(>= 4 n_steps + 3):
    the path terms of the steps [0, 3 n), the target term [3 n, 3 n + 3), the obstacle terms
    [3 n + 3, 4 n + 3); zeros where the prediction has stopped — and the predicted leading
    tips and their unit tangents into ``track`` and ``heading`` ndarray(>= n_steps, 3).
    Returns the number of steps predicted (n_steps when the target plane was not reached)."""
    x, y, z, th, ps = y0[0], y0[1], y0[2], y0[3], y0[4]
    dv, dh = u0v, u0h
    dmax = front0
    phi = phi0
    j = j0
    sw = math.sqrt(w_path * step)
    tw = math.sqrt(w_target)
    res[:4 * n_steps + 3] = 0.0
    cw = math.sqrt(w_clear * step)
    px, py, pz = _lead_tip(x, y, z, th, ps, dv, dh, phi, k, eps)
    g_prev = (px - target[0]) * t_end[0] + (py - target[1]) * t_end[1] + (pz - target[2]) * t_end[2]
    a_deg, b, c, dd, phimax = tors[0], tors[1], tors[2], tors[3], tors[4]
    lim = slew * step
    for n in range(n_steps):
        tv, th_ = command_profile((n + 1) * step, u0v, u0h, knots, at)
        nv = min(max(dv + min(max(tv - dv, -lim), lim), -umax), umax)
        nh = min(max(dh + min(max(th_ - dh, -lim), lim), -umax), umax)
        # (4.24), explicit midpoint, offsets linear over the step
        mth = th + 0.5 * step * k * (dv - eps * th)
        mps = ps + 0.5 * step * k * (dh - eps * ps)
        mct = math.cos(mth)
        x += step * mct * math.cos(mps)
        y += step * mct * math.sin(mps)
        z -= step * math.sin(mth)
        th += step * k * (0.5 * (dv + nv) - eps * mth)
        ps += step * k * (0.5 * (dh + nh) - eps * mps)
        dv, dh = nv, nh
        front = (n + 1) * step + max(abs(dv), abs(dh))
        if front > dmax and twist_gain != 0.0:
            scale = (front - dmax) / ref_mm
            inc = 0.0
            if abs(dv) > 1e-9:
                inc += increment_rad(phi, dv - 0.5 * eps * th, a_deg, b, c, dd, phimax, scale)
            if abs(dh) > 1e-9:
                inc += increment_rad(phi, dh - 0.5 * eps * ps, a_deg, b, c, dd, phimax, scale)
            phi += twist_gain * inc
        dmax = max(dmax, front)
        tx, ty, tz = _lead_tip(x, y, z, th, ps, dv, dh, phi, k, eps)
        g = (tx - target[0]) * t_end[0] + (ty - target[1]) * t_end[1] + (tz - target[2]) * t_end[2]
        if g >= 0.0:
            f = g_prev / (g_prev - g) if g_prev < 0.0 else 0.0
            m = 3 * n_steps
            res[m] = tw * (px + f * (tx - px) - target[0])
            res[m + 1] = tw * (py + f * (ty - py) - target[1])
            res[m + 2] = tw * (pz + f * (tz - pz) - target[2])
            track[n, 0], track[n, 1], track[n, 2] = tx, ty, tz
            heading[n, 0], heading[n, 1], heading[n, 2] = _lead_heading(th, ps, dv, dh, phi, k, eps)
            return n + 1
        track[n, 0], track[n, 1], track[n, 2] = tx, ty, tz
        heading[n, 0], heading[n, 1], heading[n, 2] = _lead_heading(th, ps, dv, dh, phi, k, eps)
        j, cx, cy, cz = _closest(pts, j, tx, ty, tz, 4, 16)
        res[3 * n] = sw * (tx - cx)
        res[3 * n + 1] = sw * (ty - cy)
        res[3 * n + 2] = sw * (tz - cz)
        if w_clear > 0.0:
            _, clear = lookup_point(tx, ty, tz, grid, inv, has_mask, mask)
            near = min(math.sqrt((tx - entry[0]) ** 2 + (ty - entry[1]) ** 2 + (tz - entry[2]) ** 2),
                       math.sqrt((tx - target[0]) ** 2 + (ty - target[1]) ** 2 + (tz - target[2]) ** 2))
            short = min(margin, 0.5 * near) - (clear - radius)
            if short > 0.0:
                res[3 * n_steps + 3 + n] = cw * short
        px, py, pz, g_prev = tx, ty, tz, g
    return n_steps


@dataclass(frozen=True)
class HorizonState:
    """What one solve starts from (insertion frame): the untwisted rear pose y ndarray(5), the
    offsets last commanded (delta_V, delta_H), the front's lead ahead of the rear (mm) and its
    twist (rad), k_hat, and the twist's gain (1 nominal law, 0 none)."""

    rear: np.ndarray
    command: tuple
    front_lead_mm: float
    front_twist: float
    k: float
    twist_gain: float
    margin_mm: float = 0.0


class HorizonSolver:
    """The least-squares choice of the knots (module docstring) for one needle, in the
    insertion frame: ``solve(state, starts, path points, j0, target, end tangent, steps)`` ->
    (knots ndarray(n, 2), cost)."""

    def __init__(self, eps: float, max_offset_mm: float, slew_per_mm: float,
                 settings: HorizonSettings = HorizonSettings(), torsion: TorsionParams = TorsionParams(),
                 obstacles=None):
        self.eps = float(eps)
        self.umax = float(max_offset_mm)
        self.slew = float(slew_per_mm)
        self.settings = settings
        self.tors = np.array(torsion.as_tuple())
        self.ref = float(torsion.advance_ref_mm)
        self.at = np.asarray(settings.knots_mm, float)
        self.max_steps = int(round(settings.horizon_mm / settings.step_mm))
        self._res = np.empty(4 * self.max_steps + 3)
        self.track = np.zeros((self.max_steps, 3))
        self.heading = np.zeros((self.max_steps, 3))
        if obstacles is None:   # no scene: weight 0 turns the obstacle term off; tiny arrays fill its arguments
            self._obst = (0.0, np.zeros((2, 2, 2), np.float32), np.eye(4), False, np.zeros((1, 1, 1), np.bool_), 0.0)
        else:
            # the interpolated clearance may exceed the exact one by the field's band: ask for it on top
            self._obst = (settings.obstacle_weight_per_mm, obstacles.grid, obstacles.inv, obstacles.has_mask,
                          obstacles.mask, obstacles.radius + obstacles.band)

    def steps_for(self, remaining_mm: float) -> int:
        """Steps of the horizon for a leading tip ``remaining_mm`` of path short of the target."""
        s = self.settings
        return int(min(self.max_steps, max(4, math.ceil((remaining_mm + s.beyond_target_mm) / s.step_mm))))

    def residuals(self, x: np.ndarray, st: HorizonState, pts, j0, target, t_end,
                  n_steps: int) -> tuple[np.ndarray, int]:
        """The residual vector of knots ``x`` over ``n_steps`` steps, and the steps predicted."""
        s = self.settings
        knots = x.reshape(-1, 2)
        w_clear, grid, inv, has_mask, mask, radius = self._obst
        n = rollout(knots, self.at, st.rear, float(st.command[0]), float(st.command[1]), float(st.front_lead_mm),
                    float(st.front_twist), float(st.k), self.eps, float(st.twist_gain), self.tors, self.ref, pts,
                    int(j0), target, t_end, s.step_mm, int(n_steps), self.slew, self.umax, s.path_weight_per_mm,
                    s.target_weight, pts[0], float(st.margin_mm), w_clear, grid, inv, has_mask, mask, radius,
                    self._res, self.track, self.heading)
        prev = np.concatenate([np.array(st.command, float), x])
        smooth = math.sqrt(s.smoothness) * (prev[2:] - prev[:-2])
        return np.concatenate([self._res[:4 * n_steps + 3], smooth]), n

    def solve(self, st: HorizonState, starts: list, pts: np.ndarray, j0: int, target: np.ndarray,
              t_end: np.ndarray, n_steps: int, iterations: int | None = None) -> tuple[np.ndarray, float]:
        """Levenberg-Marquardt from the best of ``starts`` (knot arrays ndarray(n, 2)),
        ``iterations`` (default: the settings') steps."""
        s = self.settings
        n_steps = int(n_steps)
        x = r = None
        cost = math.inf
        for k0 in starts:
            xk = np.clip(np.asarray(k0, float).ravel(), -self.umax, self.umax)
            rk, _ = self.residuals(xk, st, pts, j0, target, t_end, n_steps)
            if float(rk @ rk) < cost:
                x, r, cost = xk, rk, float(rk @ rk)
        mu = 1e-3
        h = s.difference_mm
        for _ in range(s.iterations if iterations is None else iterations):
            J = np.empty((r.size, x.size))
            for i in range(x.size):
                xi = x.copy()
                xi[i] += h
                ri, _ = self.residuals(xi, st, pts, j0, target, t_end, n_steps)
                J[:, i] = (ri - r) / h
            A = J.T @ J
            g = J.T @ r
            improved = False
            for _ in range(4):
                dx = np.linalg.solve(A + mu * (np.diag(np.diag(A)) + 1e-9 * np.eye(x.size)), -g)
                xn = np.clip(x + dx, -self.umax, self.umax)
                rn, _ = self.residuals(xn, st, pts, j0, target, t_end, n_steps)
                cn = float(rn @ rn)
                if cn < cost:
                    x, r, cost = xn, rn, cn
                    mu = max(mu * 0.3, 1e-6)
                    improved = True
                    break
                mu *= 10.0
            if not improved:
                break
        return x.reshape(-1, 2), cost

    def predict(self, st: HorizonState, knots: np.ndarray, pts, j0, target, t_end,
                n_steps: int) -> "HorizonPrediction":
        """The prediction of ``knots`` over ``n_steps`` steps: its track and its terms."""
        r, n = self.residuals(np.asarray(knots, float).ravel(), st, pts, j0, target, t_end, n_steps)
        m = 3 * n_steps
        tgt = r[m:m + 3]
        reached = n < n_steps
        return HorizonPrediction(track=self.track[:n].copy(), heading=self.heading[:n].copy(),
                                 step_mm=self.settings.step_mm, reached=reached,
                                 terminal_error_mm=float(np.linalg.norm(tgt)) / math.sqrt(self.settings.target_weight)
                                 if reached else math.inf,
                                 path_cost=float(r[:m] @ r[:m]), target_cost=float(tgt @ tgt),
                                 obstacle_cost=float(r[m + 3:m + 3 + n_steps] @ r[m + 3:m + 3 + n_steps]))


@dataclass(frozen=True)
class HorizonPrediction:
    """A solve's prediction: the leading tip's track and unit tangents ndarray(n, 3) (insertion
    frame in the solver, world from the controller; point i after (i + 1) steps of ``step_mm``
    of rear depth), whether it reaches the target plane within the horizon, the predicted
    target error there (mm; inf when it does not reach it) and the cost's three terms."""

    track: np.ndarray
    heading: np.ndarray
    step_mm: float
    reached: bool
    terminal_error_mm: float
    path_cost: float
    target_cost: float
    obstacle_cost: float

    @property
    def outcome_cost(self) -> float:
        """What a different path is judged on: the target and obstacle terms (a path's own
        deviation term is relative to that path)."""
        return self.target_cost + self.obstacle_cost
