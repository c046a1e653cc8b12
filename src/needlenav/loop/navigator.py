"""The side of the loop a real system has: the streamed log and the plan in, commands out.

:class:`Navigator` is fed one log row at a time (t, encoder lengths, sensor positions) and
returns that row's :class:`NavStep`: the estimate for ``est.csv`` (the on-line EKF), the
command (lengths for the actuators, the desired curvature), whether the insertion stops,
and a replan event. It holds the estimators, the controller, the replanning policy and the
stopping rule — and nothing of the truth, so the commands of an insertion can be
recomputed from ``log.csv`` and the plan alone (:func:`replay`; tests/test_loop_cli.py).

Time and depth. Row j is at t_j = j / rate. The rear segment's commanded depth advances at
the cruise speed, d_{j+1} = v (j + 1) / rate (v = 1 mm/s); the command of row j is for
d_{j+1} (:mod:`.controller`, §3).

Stopping rule (CONTRACTS §6): the insertion stops at the first row whose *estimated*
leading tip (the segment with the longest encoder length, in the on-line EKF's estimate —
for every strategy, so that the strategies differ in their steering only, and the
geometric pose's undefined rows cannot run an insertion past its target) has reached the
target or passed it: (p_lead - target) . T_end
>= 0, T_end the followed path's end tangent (the plane through the target normal to the
path's end). That row's command holds the needle (the encoder lengths, no curvature). A
safety stop ends an insertion whose commanded depth exceeds 1.5 x the plan's length + 20 mm
(``stop_reason`` "overrun"); a row without a controlling estimate never stops it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..estimation.data import EstimationParams
from ..estimation.needles.pbn4.defaults import DEFAULT_QP
from ..estimation.needles.pbn4.model import DEFAULT_SENSOR_OFFSETS, Pbn4Needle
from ..estimation.online import StepEstimate, make_online
from .controller import (
    CRUISE_MM_S,
    K_NEEDLE,
    RADIUS_MM,
    Command,
    Gains,
    OffsetSchedule,
    PathController,
    RollRate,
    kappa_max,
    pose_from_estimate,
)
from .path import ReferencePath
from .predictive import HorizonSettings
from .replan import ReplanEvent, ReplanPolicy, ReplanSettings
from .strategies import Strategy

#: the closed loop's nominal needle (CONTRACTS §6), shared by the filter and the truth
LOOP_NEEDLE = Pbn4Needle(radius_mm=RADIUS_MM, k=K_NEEDLE, sensor_offsets_mm=DEFAULT_SENSOR_OFFSETS.copy())
#: the on-line filter of est.csv: ``needlenav estimate``'s default for "pbn4" (k estimated on line)
LOOP_FILTER = "ekf"


def insertion_frame_for(entry: np.ndarray, tangent: np.ndarray) -> np.ndarray:
    """tracker_from_insertion A ndarray(4,4): origin at the path's entry, x along its initial
    tangent, y = normalise(e_S x x) (e_S = world z; world y when x is within 25 deg of z),
    z = x x y — a right-handed rigid transform, p_tracker = A p_insertion."""
    x = np.asarray(tangent, float)
    x = x / np.linalg.norm(x)
    up = np.array([0.0, 0.0, 1.0]) if abs(x[2]) < math.cos(math.radians(25.0)) else np.array([0.0, 1.0, 0.0])
    y = np.cross(up, x)
    y /= np.linalg.norm(y)
    A = np.eye(4)
    A[:3, :3] = np.stack([x, y, np.cross(x, y)], axis=1)
    A[:3, 3] = np.asarray(entry, float)
    return A


def invert_rigid(A: np.ndarray) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = A[:3, :3].T
    M[:3, 3] = -A[:3, :3].T @ A[:3, 3]
    return M


def loop_params(insertion_frame: np.ndarray, sigma_mm: float, simulation: dict | None = None) -> EstimationParams:
    """The ``params.toml`` of a loop run: the nominal needle, the frame, the pbn4 defaults
    (Qp as the simulator's, Qm = max(sigma^2, 1e-4) mm^2), ``[simulation]``."""
    return EstimationParams(model="pbn4", radius_mm=LOOP_NEEDLE.radius_mm, k=LOOP_NEEDLE.k,
                            sensor_offsets_mm=LOOP_NEEDLE.offsets(), insertion_frame=np.asarray(insertion_frame, float),
                            Qp=DEFAULT_QP.copy(), Qm_mm2=np.array(max(float(sigma_mm) ** 2, 1e-4)),
                            simulation=dict(simulation or {}), source="closed loop")


@dataclass(frozen=True)
class NavSettings:
    strategy: Strategy
    rate_hz: float = 10.0
    seed: int = 0
    gains: Gains = Gains()
    replan: ReplanSettings = field(default_factory=ReplanSettings)
    speed_mm_s: float = CRUISE_MM_S
    horizon: HorizonSettings | None = field(default_factory=HorizonSettings)


@dataclass(frozen=True)
class NavStep:
    estimate: StepEstimate          # the on-line EKF (est.csv)
    control: StepEstimate | None    # the estimate the controller used (None: open loop)
    command: Command
    stop: bool
    stop_reason: str
    replan: ReplanEvent | None
    path_index: int                 # which path is followed (0 = the plan, i = the i-th successful replan)


class Navigator:
    """Estimators + controller + replanning + stopping rule, row by row (module docstring).

    ``path``: the plan's best candidate as a :class:`ReferencePath`; ``params``: the run's
    EstimationParams; ``scene``: needed by ``replan`` only; ``schedule``: the open loop's
    :class:`OffsetSchedule` (strategy ``open``); ``kmax_per_mm``: the plan's needle.
    """

    def __init__(self, path: ReferencePath, params: EstimationParams, settings: NavSettings, *, scene=None,
                 schedule: OffsetSchedule | None = None, kmax_per_mm: float = 0.014):
        self.paths = [path]
        self.params = params
        self.settings = settings
        self.strategy = settings.strategy
        self.M = np.asarray(params.insertion_frame, float)
        self.ekf = make_online(params, LOOP_FILTER, settings.seed)
        est = self.strategy.control_estimator
        self.control = None if est in (None, LOOP_FILTER) else make_online(params, est, settings.seed)
        obstacles = None
        if self.strategy.replan and scene is not None and settings.horizon is not None:
            from ..planning.validity import FieldLookup

            obstacles = FieldLookup(scene, LOOP_NEEDLE.radius_mm, transform=invert_rigid(self.M))
        self.controller = PathController(LOOP_NEEDLE.eps, LOOP_NEEDLE.k, settings.gains, insertion_frame=self.M,
                                         horizon=settings.horizon, speed_mm_s=settings.speed_mm_s, obstacles=obstacles)
        self.roll_rate = RollRate()
        self.schedule = schedule
        if not self.strategy.feedback and schedule is None:
            raise ValueError("the open loop needs its offset schedule")
        self.policy = (ReplanPolicy(scene, path.target, kmax_per_mm, LOOP_NEEDLE.radius_mm, settings.seed,
                                    settings.replan) if self.strategy.replan else None)
        self.pending: ReplanEvent | None = None
        self.events: list[ReplanEvent] = []
        self.row = 0
        self.limit_mm = 1.5 * path.length + 20.0

    @property
    def path(self) -> ReferencePath:
        return self.paths[-1]

    def depth_next(self) -> float:
        return self.settings.speed_mm_s * (self.row + 1) / self.settings.rate_hz

    def step(self, t: float, lengths: np.ndarray, sensors: np.ndarray) -> NavStep:
        lengths = np.asarray(lengths, float)
        est = self.ekf.step(t, lengths, sensors)
        ctl = est if self.control is None else self.control.step(t, lengths, sensors)
        ctl_for_stop = est
        depth_now = self.settings.speed_mm_s * self.row / self.settings.rate_hz
        depth_next = self.depth_next()
        dt = 1.0 / self.settings.rate_hz
        # a pending replan's path is followed once its latency (insertion) has passed
        if self.pending is not None and depth_now >= self.pending.switch_depth_mm - 1e-9:
            p = self.pending
            self.paths.append(ReferencePath.from_candidate(p.points, p.curve))
            self.pending = None
        stop, reason = self._stop(ctl_for_stop, lengths, depth_now)
        event = None
        if stop:
            cmd = Command(lengths.copy(), np.full(3, np.nan), *self.controller.delta, math.nan, math.nan, math.nan)
        elif not self.strategy.feedback:
            cmd = self.schedule.command(depth_now, depth_next)
        else:
            k_hat = LOOP_NEEDLE.k
            if self.strategy.use_k_hat and ctl.k is not None and math.isfinite(ctl.k) and ctl.k > 0:
                k_hat = float(ctl.k)
            # the twist's second derivative from estimated rolls is too noisy to use (measured:
            # 14.5 mm target error with it, 3.2 mm without, R3-stn nominal seed 0): rate only
            rate, _ = self.roll_rate.push(lengths, np.radians(np.asarray(ctl.roll_deg, float)))
            accel = 0.0
            pose = pose_from_estimate(ctl.position, ctl.quaternion, ctl.roll_deg, lengths, self.M, LOOP_NEEDLE.eps,
                                      k_hat, use_roll=self.strategy.use_roll, roll_rate=rate, roll_accel=accel)
            pos_std = float(ctl.pos_std_mm[int(np.argmin(lengths))])   # the rear segment's
            margin = 0.0 if self.policy is None else self.policy.margin(pos_std)
            cmd = self.controller.step(pose, self.path, depth_next, dt, margin)
            pred = self.controller.prediction
            if self.policy is not None and pose is not None and self.pending is None and pred is not None:
                remaining = self.path.length - self.path.project(pose.lead_tip).s
                event = self.policy.consider(t, depth_now, self.path, pred, remaining, pos_std, kappa_max(k_hat),
                                             lambda p: self.controller.predict(pose, p, margin))
                if event is not None:
                    self.events.append(event)
                    if event.ok:
                        self.pending = event
        self.row += 1
        return NavStep(estimate=est, control=None if self.strategy.control_estimator is None else ctl, command=cmd,
                       stop=stop, stop_reason=reason, replan=event, path_index=len(self.paths) - 1)

    def _stop(self, est: StepEstimate, lengths: np.ndarray, depth_now: float) -> tuple[bool, str]:
        if depth_now > self.limit_mm:
            return True, "overrun"
        lead = int(np.argmax(lengths))
        p = np.asarray(est.position[lead], float)
        if not np.all(np.isfinite(p)) or self.row == 0:
            return False, ""
        path = self.path
        if (p - path.target) @ path.end_tangent >= 0.0:
            return True, "target reached"
        return False, ""


def open_loop_schedule(path: ReferencePath, tracker_from_insertion: np.ndarray, rate_hz: float,
                       gains: Gains = Gains(), speed_mm_s: float = CRUISE_MM_S,
                       horizon: HorizonSettings | None = HorizonSettings()) -> OffsetSchedule:
    """The ``open`` strategy's offsets (:mod:`.strategies`): the feedback controller (the
    receding horizon of :mod:`.predictive`, or the law with ``horizon`` None) following ``path``
    on the nominal needle (no mismatch) with its exact pose, recorded against the commanded
    rear depth until its leading tip reaches the target plane (or 1.5 x the length + 20 mm)."""
    from ..estimation.needles.pbn4.truth import TrueNeedle

    needle = TrueNeedle(LOOP_NEEDLE, tracker_from_insertion=tracker_from_insertion, rng=0)
    M = invert_rigid(tracker_from_insertion)
    ctrl = PathController(LOOP_NEEDLE.eps, LOOP_NEEDLE.k, gains, insertion_frame=M, horizon=horizon,
                          speed_mm_s=speed_mm_s)
    roll_rate = RollRate()
    from ..geometry.rotations import rotation_to_quaternion

    dt = 1.0 / rate_hz
    depth, dv, dh, kap = [], [], [], []
    limit = 1.5 * path.length + 20.0
    j = 0
    while True:
        pos, rot, roll = needle.tips()
        L = needle.lengths
        d_now = speed_mm_s * j / rate_hz
        lead = int(np.argmax(L))
        if j > 0 and ((pos[lead] - path.target) @ path.end_tangent >= 0 or d_now > limit):
            break
        rate, _ = roll_rate.push(L, np.radians(roll))
        accel = 0.0
        pose = pose_from_estimate(pos, rotation_to_quaternion(rot), roll, L, M, LOOP_NEEDLE.eps, LOOP_NEEDLE.k,
                                  roll_rate=rate, roll_accel=accel)
        cmd = ctrl.step(pose, path, speed_mm_s * (j + 1) / rate_hz, dt)
        depth.append(d_now)
        dv.append(cmd.delta_v)
        dh.append(cmd.delta_h)
        kap.append(cmd.kappa)
        needle.advance(cmd.lengths, dt)
        j += 1
    return OffsetSchedule(np.array(depth), np.array(dv), np.array(dh), np.array(kap))


def replay(log, plan, params: EstimationParams, strategy: Strategy, rate_hz: float, seed: int, scene=None,
           gains: Gains = Gains(), replan: ReplanSettings = ReplanSettings(),
           horizon: HorizonSettings | None = HorizonSettings()) -> list[Command]:
    """The commands a :class:`Navigator` issues on a recorded ``log`` (an InsertionLog) for
    ``plan``'s best path — the log and the plan only (the scene for ``replan``)."""
    path = ReferencePath.from_candidate(plan.best.points, plan.best.curve)
    A = invert_rigid(np.asarray(params.insertion_frame, float))
    schedule = open_loop_schedule(path, A, rate_hz, gains, horizon=horizon) if not strategy.feedback else None
    settings = NavSettings(strategy, rate_hz, int(seed), gains, replan, horizon=horizon)
    nav = Navigator(path, params, settings, scene=scene, schedule=schedule,
                    kmax_per_mm=float(plan.needle["kmax_per_mm"]))
    out = []
    for r in range(len(log)):
        ns = nav.step(float(log.t[r]), log.lengths[r], log.sensors[r])
        out.append(ns.command)
        if ns.stop:
            break
    return out
