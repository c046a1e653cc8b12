"""The receding-horizon controller (needlenav.loop.predictive) and the replanning policy that reads it."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from needlenav.estimation.needles.pbn4.model import epsilon_pbn4
from needlenav.estimation.needles.pbn4.simulate import lengths_from_offsets
from needlenav.estimation.needles.pbn4.truth import TrueNeedle
from needlenav.estimation.needles.torsion import TorsionParams, increment_rad, saturated_increment
from needlenav.loop.controller import K_NEEDLE, MAX_OFFSET_MM
from needlenav.loop.navigator import LOOP_NEEDLE
from needlenav.loop.path import ReferencePath
from needlenav.loop.predictive import (
    HorizonPrediction,
    HorizonSettings,
    HorizonSolver,
    HorizonState,
    command_profile,
)
from needlenav.loop.replan import ReplanPolicy, ReplanSettings
from needlenav.planning.validity import FieldLookup

sys.path.insert(0, str(Path(__file__).parent))
from _planning_scenes import ball_scene  # noqa: E402

EPS = epsilon_pbn4(1.25)
SLEW = 5.0      # mm of offset per mm of insertion (5 mm/s at 1 mm/s)


def line(a, b, n=281):
    return ReferencePath.from_candidate(np.linspace(np.asarray(a, float), np.asarray(b, float), n))


def state(rear=(0.0, 0.0, 0.0, 0.0, 0.0), command=(0.0, 0.0), twist=0.0, gain=1.0, margin=0.0):
    return HorizonState(rear=np.asarray(rear, float), command=command, front_lead_mm=max(map(abs, command)),
                        front_twist=twist, k=K_NEEDLE, twist_gain=gain, margin_mm=margin)


def solver(obstacles=None, **kw):
    return HorizonSolver(EPS, MAX_OFFSET_MM, SLEW, HorizonSettings(**kw), obstacles=obstacles)


def local(path):
    return np.ascontiguousarray(path.points), path.target, path.end_tangent


# ------------------------------------------------------------------ the model inside


@pytest.mark.parametrize("phi", [0.0, 0.4, 1.2, -1.1])
def test_the_compiled_torsion_increment_is_the_law(phi):
    P = TorsionParams(a_deg=0.08)
    for dt in (-14.0, -3.0, 0.0, 0.5, 6.0, 25.0):
        ref = float(saturated_increment(np.array(phi), np.array(dt), P, 0.7))
        assert increment_rad(phi, dt, *P.as_tuple(), 0.7) == pytest.approx(ref, rel=1e-13, abs=1e-18)


def test_the_prediction_is_the_true_needle_when_the_needle_obeys_the_model():
    """Same commands (a profile slower than the slew limit): the predicted leading tip is the
    true needle's (TrueNeedle, no mismatch: (4.24) by RK4, the torsion law, follow-the-leader)."""
    knots = np.array([[1.0, 2.0], [4.0, 6.0], [8.0, 4.0], [6.0, -3.0], [-2.0, -8.0], [-6.0, -6.0]])
    sol = solver()
    at = sol.at
    path = line((0, 0, 0), (200, 0, 0), 801)     # far target: the prediction runs its whole horizon
    pred = sol.predict(state(), knots, *local(path)[:1], 0, *local(path)[1:], 120)
    assert len(pred.track) == 120
    truth = TrueNeedle(LOOP_NEEDLE, rng=0)
    tips = []
    for j in range(1, 601):     # 0.1 mm of rear depth per sample, commands as the profile
        d = 0.1 * j
        dv, dh = command_profile(d, 0.0, 0.0, knots, at)
        truth.advance(lengths_from_offsets(np.array([d]), np.array([dv]), np.array([dh]))[0], 0.1)
        if j % 5 == 0:
            tips.append(truth.leading_tip())
    err = np.linalg.norm(np.array(tips) - pred.track, axis=1)
    assert np.max(np.abs(truth.tips()[2])) > 5.0      # degrees: the twist matters here
    assert np.max(err) < 0.05, np.max(err)


# ------------------------------------------------------------------ the solve


def test_the_solve_brings_the_leading_tip_back_onto_the_path_and_to_the_target():
    path = line((0, 0, 0), (80, 0, 0))
    sol = solver()
    pts, target, t_end = local(path)
    st = state(rear=(20.0, 1.0, -0.5, 0.0, 0.0))
    steps = sol.steps_for(60.0)
    hold = np.zeros((len(sol.at), 2))
    before = sol.predict(st, hold, pts, 80, target, t_end, steps)
    knots, cost = sol.solve(st, [hold], pts, 80, target, t_end, steps, iterations=20)
    after = sol.predict(st, knots, pts, 80, target, t_end, steps)
    assert after.reached
    assert after.terminal_error_mm < 0.2 < before.terminal_error_mm
    assert np.linalg.norm(after.track[-1, 1:]) < 0.2
    assert np.all(np.abs(knots) <= MAX_OFFSET_MM)


def test_the_obstacle_term_keeps_the_predicted_track_its_margin_from_an_obstacle():
    # a ball whose nearest voxel centre is 1 mm from the path's centre line (clearance 1 - 1.25 < 0 for the needle)
    scene = ball_scene(n=90, balls=((45, 50, 45, 4),))
    path = line((5, 45, 45), (85, 45, 45))
    pts, target, t_end = local(path)
    st = state(rear=(5.0, 45.0, 45.0, 0.0, 0.0), margin=0.5)
    blind, seeing = solver(), solver(FieldLookup(scene, 1.25))
    steps = blind.steps_for(80.0)
    results = []
    for sol in (blind, seeing):
        knots, _ = sol.solve(st, [np.zeros((len(sol.at), 2))], pts, 0, target, t_end, steps, iterations=20)
        pred = sol.predict(st, knots, pts, 0, target, t_end, steps)
        results.append(np.min(scene.surface_clearance(pred.track, 1.25)))
        assert pred.reached and pred.terminal_error_mm < 0.3
    assert results[0] < 0.0            # following the path touches
    assert results[1] > 0.2            # the margin (0.5 mm) kept, up to the interpolation


# ------------------------------------------------------------------ the policy


def prediction(track, terminal=0.1, target_cost=0.0, obstacle_cost=0.0, reached=True):
    track = np.asarray(track, float)
    heading = np.tile([1.0, 0.0, 0.0], (len(track), 1))
    return HorizonPrediction(track=track, heading=heading, step_mm=0.5, reached=reached, terminal_error_mm=terminal,
                             path_cost=0.0, target_cost=target_cost, obstacle_cost=obstacle_cost)


def track_from(x0, y, n=60):
    return np.stack([x0 + 0.5 * np.arange(1, n + 1), np.full(n, y), np.full(n, 45.0)], axis=1)


def test_the_policy_replans_when_the_controller_predicts_a_miss_and_adopts_only_what_it_predicts_better():
    scene = ball_scene(n=90, balls=((45, 70, 45, 4),))
    path = line((10, 45, 45), (80, 45, 45))
    settings = ReplanSettings()
    policy = ReplanPolicy(scene, path.target, 0.014, 1.25, seed=0, settings=settings)
    good = prediction(track_from(30.0, 45.0))
    calls = []

    def evaluate(p):     # on the new path the controller does well, on the current one it misses
        calls.append(p)
        if p is path:
            return prediction(track_from(35.0, 47.0), terminal=3.0, target_cost=180.0)
        return prediction(track_from(30.0, 45.0), terminal=0.05, target_cost=0.01)

    assert policy.consider(20.0, 20.0, path, good, 50.0, 0.05, 0.0185, evaluate) is None
    miss = prediction(track_from(35.0, 47.0), terminal=3.0, target_cost=180.0)
    ev = policy.consider(25.0, 25.0, path, miss, 45.0, 0.05, 0.0185, evaluate)
    assert ev is not None and "predicted terminal error" in ev.trigger
    assert ev.ok and np.allclose(ev.points[-1], path.target, atol=1e-6)
    assert np.allclose(ev.tip, miss.track[1]) and ev.switch_depth_mm == pytest.approx(26.0)
    assert len(calls) == 2 and calls[1] is path     # the new path and the current one, from the same state
    # not again within 10 mm
    assert policy.consider(30.0, 30.0, path, miss, 40.0, 0.05, 0.0185, evaluate) is None
    # a new path the controller predicts no better: kept the current one
    worse = ReplanPolicy(scene, path.target, 0.014, 1.25, seed=0, settings=settings)
    ev2 = worse.consider(25.0, 25.0, path, miss, 45.0, 0.05, 0.0185,
                         lambda p: miss if p is path else prediction(track_from(35.0, 47.0), terminal=4.0,
                                                                     target_cost=320.0))
    assert ev2 is not None and not ev2.ok and "kept the current path" in ev2.reason and ev2.points is None


def test_the_policy_replans_when_the_predicted_track_runs_short_of_the_margin():
    scene = ball_scene(n=90, balls=((60, 50, 45, 4),))    # its nearest voxel centre 1 mm from the line y = 45
    path = line((10, 45, 45), (80, 45, 45))
    policy = ReplanPolicy(scene, path.target, 0.014, 1.25, seed=0, settings=ReplanSettings())
    near = prediction(track_from(30.0, 45.0))
    assert policy.shortfall(near.track, 0.5) == pytest.approx(0.5 - (1.0 - 1.25), abs=1e-9)
    seen = []
    ev = policy.consider(25.0, 25.0, path, near, 45.0, 0.1, 0.0185, lambda p: seen.append(p) or None)
    assert ev is not None and "predicted clearance" in ev.trigger


def test_a_failed_replan_is_recorded_and_is_no_error():
    scene = ball_scene(n=90, balls=((45, 70, 45, 4),))
    path = line((10, 45, 45), (80, 45, 45))
    policy = ReplanPolicy(scene, path.target, 0.014, 1.25, seed=0, settings=ReplanSettings())
    # heading away from the target: the prediction never reaches its plane
    back = prediction(np.stack([40.0 - 0.5 * np.arange(1, 41), np.full(40, 60.0), np.full(40, 45.0)], axis=1),
                      terminal=math.inf, target_cost=0.0, reached=False)
    back = HorizonPrediction(**{**back.__dict__, "heading": np.tile([-1.0, 0.0, 0.0], (40, 1))})
    ev = policy.consider(40.0, 40.0, path, back, 30.0, 0.05, 0.0185, lambda p: None)
    assert ev is not None and "does not reach" in ev.trigger
    assert not ev.ok and ev.reason
    assert json.loads(json.dumps(ev.to_json(), allow_nan=False))["predicted_error_mm"] is None
