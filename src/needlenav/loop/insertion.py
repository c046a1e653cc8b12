"""One closed-loop insertion (CONTRACTS §6): plan -> true needle -> sensors -> estimate -> steer.

::

    result = run_insertion(plan, scene, strategy="replan", mismatch="nominal", sigma_mm=0.14,
                           rate_hz=10.0, seed=0)

Per row j (t_j = j / rate):

1. sensors = truth.sense(sigma) — the EM positions of the true needle
   (:class:`needlenav.estimation.needles.pbn4.truth.TrueNeedle`), tracker frame = world RAS;
2. the log row (t_j, encoder lengths = the true segments' lengths, sensors), every number
   rounded to the 10 significant digits ``log.csv`` keeps, so that what the navigator saw
   is exactly what the file holds (``needlenav estimate`` reproduces ``est.csv`` bit for bit);
3. the :class:`.navigator.Navigator` (estimate, control, replanning, stopping rule — the log
   and the plan only);
4. unless it stops: truth.advance(command, 1 / rate).

The true needle: the nominal needle of CONTRACTS §6 (r_n = 1.25 mm, k = 9.25e-4 mm^-2,
|delta| <= 20 mm) disobeying it as the mismatch preset drawn for the seed says
(:func:`needlenav.estimation.mismatch.draw`); it starts at the path's entry along its initial
tangent (:func:`.navigator.insertion_frame_for`), segments flush.

Randomness: one ``SeedSequence(seed)`` and its children — 0 the mismatch draw, 1 the sensor
noise, 2 the slip random walk; the filters' and the replans' seeds derive from ``seed``. The
result is the same on any number of workers (bench) and any machine, the replans' measured
milliseconds excepted.

Evaluation (truth side, after the insertion): the true leading tip at every row; the
target error |tip_final - target|; the deviation of each row's true tip from the path
followed at that row (:meth:`ReferencePath.distance`); the exact surface clearance
(CONTRACTS §2, :meth:`Scene.surface_clearance`) along the true track (the leading tip's
centre line, :meth:`TrueNeedle.centreline`) resampled every 0.1 mm; the estimate's tip error
(median over rows and segments) and torsion error (95th percentile).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import BadInputError
from ..estimation.data import InsertionLog, PoseTrack
from ..estimation.faults import FaultStream
from ..estimation.metrics import position_error, roll_error_deg
from ..estimation.mismatch import Mismatch, draw
from ..estimation.online import track_of
from ..geometry import polyline
from .controller import K_NEEDLE, MAX_OFFSET_MM, RADIUS_MM, Gains
from .navigator import (
    LOOP_NEEDLE,
    Navigator,
    NavSettings,
    NavStep,
    insertion_frame_for,
    invert_rigid,
    loop_params,
    open_loop_schedule,
)
from .path import ReferencePath
from .predictive import HorizonSettings
from .replan import ReplanSettings
from .strategies import get_strategy

#: the largest plan curvature the loop accepts: 0.8 k 20 mm (CONTRACTS §6)
KMAX_ACCEPTED = 0.8 * K_NEEDLE * MAX_OFFSET_MM
DIAMETER_MM = 2.0 * RADIUS_MM
SIGMA_RANGE = (0.0, 2.0)
RATE_RANGE = (1.0, 200.0)


def check_plan_needle(plan, where: str = "plan.json") -> None:
    """BadInputError unless the plan is for the loop's needle (CONTRACTS §6)."""
    d = float(plan.needle["diameter_mm"])
    k = float(plan.needle["kmax_per_mm"])
    if abs(d - DIAMETER_MM) > 1e-9:
        raise BadInputError(f"{where}: the plan is for a needle of diameter {d:g} mm; the closed loop's needle is "
                            f"{DIAMETER_MM:g} mm (CONTRACTS §6)")
    if k > KMAX_ACCEPTED + 1e-12:
        raise BadInputError(f"{where}: the plan's kmax_per_mm {k:g} exceeds 0.8 k 20 mm = {KMAX_ACCEPTED:.4g} mm^-1, "
                            "what the closed loop's needle can follow (CONTRACTS §6)")


def check_settings(sigma_mm: float, rate_hz: float) -> None:
    if not (math.isfinite(sigma_mm) and SIGMA_RANGE[0] <= sigma_mm <= SIGMA_RANGE[1]):
        raise BadInputError(f"--sigma must lie in [0, 2] mm, got {sigma_mm:g}")
    if not (math.isfinite(rate_hz) and RATE_RANGE[0] <= rate_hz <= RATE_RANGE[1]):
        raise BadInputError(f"--rate must lie in [1, 200] Hz, got {rate_hz:g}")


def quantise(a):
    """Round to the 10 significant digits of log.csv (``io.insertion_log``), NaN kept."""
    a = np.asarray(a, dtype=float)
    out = np.array([float(f"{v:.10g}") if math.isfinite(v) else v for v in a.ravel()])
    return out.reshape(a.shape)


def path_of(plan) -> ReferencePath:
    best = plan.best
    return ReferencePath.from_candidate(best.points, best.curve)


@dataclass(eq=False)
class LoopResult:
    """Everything an insertion produced (arrays per row j = 0..T-1)."""

    strategy: str
    mismatch_preset: str
    mismatch: Mismatch
    seed: int
    sigma_mm: float
    rate_hz: float
    params: object                 # EstimationParams (params.toml)
    log: InsertionLog
    estimate: PoseTrack            # est.csv
    control: PoseTrack | None      # the controlling estimate when it is not the EKF (geometric)
    truth: PoseTrack               # true_{i}_... (world)
    depth_mm: np.ndarray           # ndarray(T) true leading tip's arc length
    tip: np.ndarray                # ndarray(T,3) true leading tip (world)
    commands: np.ndarray           # ndarray(T,4)
    kappa: np.ndarray              # ndarray(T,3)
    path_index: np.ndarray         # ndarray(T) int
    paths: list                    # ReferencePath per path followed (0 = the plan)
    replans: list                  # ReplanEvent
    centreline: np.ndarray         # ndarray(M,3) the true track
    stop_reason: str
    summary: dict = field(default_factory=dict)


def run_insertion(plan, scene, strategy: str = "replan", mismatch: str = "nominal", sigma_mm: float = 0.14,
                  rate_hz: float = 10.0, seed: int = 0, *, gains: Gains = Gains(),
                  replan: ReplanSettings = ReplanSettings(), faults: FaultStream | None = None,
                  on_row=None, horizon: HorizonSettings | None = HorizonSettings()) -> LoopResult:
    """Run one insertion of ``plan``'s best path (module docstring); a :class:`LoopResult`.

    ``scene``: the plan's scene (replanning, and the clearance of the true track);
    ``faults``: EM dropouts and outliers on the sensor rows (:class:`FaultStream`; None: none);
    ``on_row(depth_mm, target_depth_mm)``: progress callback; ``horizon``: the receding-horizon
    controller's settings (:mod:`.predictive`; None: the law of :mod:`.controller` alone).
    """
    from ..estimation.needles.pbn4.truth import TrueNeedle

    strat = get_strategy(strategy)
    check_settings(float(sigma_mm), float(rate_hz))
    if plan.best is None:
        raise BadInputError("the plan has no candidate")
    check_plan_needle(plan)
    ss = np.random.SeedSequence(int(seed))
    s_mis, s_noise, s_slip, s_faults = ss.spawn(4)  # the first three as before: faults change nothing else
    mis = draw(mismatch, np.random.default_rng(s_mis))
    path = path_of(plan)
    A = insertion_frame_for(path.points[0], path.tangents[0])
    M = invert_rigid(A)
    simulation = {"strategy": strat.name, "mismatch_preset": mismatch, "mismatch": mis.to_dict(),
                  "k_true": mis.true_k(LOOP_NEEDLE.k), "sigma_mm": float(sigma_mm), "rate_hz": float(rate_hz),
                  "seed": int(seed), "v1_mm_s": 1.0, "max_offset_mm": MAX_OFFSET_MM}
    faults = faults or FaultStream()
    if faults.active:
        simulation["faults"] = faults.to_dict()
    fault_rng = np.random.default_rng(s_faults)
    params = loop_params(M, sigma_mm, simulation)
    schedule = open_loop_schedule(path, A, rate_hz, gains, horizon=horizon) if not strat.feedback else None
    settings = NavSettings(strat, rate_hz, int(seed), gains, replan, horizon=horizon)
    nav = Navigator(path, params, settings, scene=scene,
                    schedule=schedule, kmax_per_mm=float(plan.needle["kmax_per_mm"]))
    truth = TrueNeedle(LOOP_NEEDLE, mis, A, np.random.default_rng(s_slip))
    noise = np.random.default_rng(s_noise)
    dt = 1.0 / rate_hz
    rows_t, rows_L, rows_S, steps, ctl_steps, truth_rows = [], [], [], [], [], []
    depth, tips, cmds, kaps, pidx = [], [], [], [], []
    j = 0
    while True:
        t = quantise(j / rate_hz)[()]
        sensors = quantise(faults.apply(truth.sense(float(sigma_mm), noise), fault_rng))  # as log.csv stores it
        L = quantise(truth.lengths)
        ns: NavStep = nav.step(float(t), L, sensors)
        pos, rot, roll = truth.tips()
        truth_rows.append((pos, rot, roll))
        rows_t.append(float(t))
        rows_L.append(L)
        rows_S.append(sensors)
        steps.append(ns.estimate)
        if ns.control is not None and nav.control is not None:
            ctl_steps.append(ns.control)
        depth.append(truth.depth_mm)
        tips.append(truth.leading_tip())
        cmds.append(ns.command.lengths)
        kaps.append(ns.command.kappa)
        pidx.append(ns.path_index)
        if on_row is not None:
            on_row(float(truth.depth_mm), path.length)
        if ns.stop:
            stop_reason = ns.stop_reason
            break
        truth.advance(ns.command.lengths, dt)
        j += 1
    replans = list(nav.events)
    from ..geometry.rotations import rotation_to_quaternion

    tt = np.array(rows_t)
    S = np.array(rows_S)
    log = InsertionLog(t=tt, lengths=np.array(rows_L), sensors=S, valid=np.isfinite(S).all(axis=2),
                       source="closed loop")
    truth_track = PoseTrack(t=tt, position=np.array([r[0] for r in truth_rows]),
                            quaternion=rotation_to_quaternion(np.array([r[1] for r in truth_rows])),
                            roll_deg=np.array([r[2] for r in truth_rows]))
    res = LoopResult(strategy=strat.name, mismatch_preset=mismatch, mismatch=mis, seed=int(seed),
                     sigma_mm=float(sigma_mm), rate_hz=float(rate_hz), params=params, log=log,
                     estimate=track_of(steps), control=track_of(ctl_steps) if ctl_steps else None,
                     truth=truth_track, depth_mm=np.array(depth), tip=np.array(tips), commands=np.array(cmds),
                     kappa=np.array(kaps), path_index=np.array(pidx, int), paths=list(nav.paths), replans=replans,
                     centreline=truth.centreline(), stop_reason=stop_reason)
    res.summary = summarise(res, scene, path.target)
    return res


def summarise(res: LoopResult, scene, target: np.ndarray) -> dict:
    """The summary.json of CONTRACTS §6 (plus ``stop_reason``, ``rows``, ``depth_mm``)."""
    err = float(np.linalg.norm(res.tip[-1] - target))
    dev = 0.0
    for i, path in enumerate(res.paths):
        rows = res.path_index == i
        if rows.any():
            dev = max(dev, float(np.max(path.distance(res.tip[rows]))))
    track = res.centreline
    if len(track) >= 2:
        _, pts = polyline.resample(track, 0.1)
    else:
        pts = track
    clear = float(np.min(scene.surface_clearance(pts, RADIUS_MM)))
    ms = np.array([e.ms for e in res.replans], float)
    e_t = position_error(res.estimate.position, res.truth.position)
    roll = np.abs(roll_error_deg(res.estimate.roll_deg, res.truth.roll_deg))

    def q(v, p):
        v = np.asarray(v, float)
        v = v[np.isfinite(v)]
        return float(np.percentile(v, p)) if len(v) else None

    return {"strategy": res.strategy, "mismatch": res.mismatch_preset, "seed": res.seed,
            "target_error_mm": err, "max_deviation_mm": dev, "min_true_surface_clearance_mm": clear,
            "collided": bool(clear < 0.0), "replans": len(res.replans),
            "replan_ms": {"median": q(ms, 50), "p95": q(ms, 95), "max": float(ms.max()) if len(ms) else None},
            "estimate": {"e_t_median_mm": q(e_t, 50), "roll_p95_deg": q(roll, 95)},
            "replans_ok": int(sum(e.ok for e in res.replans)), "stop_reason": res.stop_reason,
            "rows": int(len(res.log)), "depth_mm": float(res.depth_mm[-1]),
            "mismatch_drawn": res.mismatch.to_dict()}
