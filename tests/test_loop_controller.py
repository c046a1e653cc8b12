"""The path-following controller on synthetic poses (needlenav.loop.controller)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needlenav.estimation.needles.pbn4.model import epsilon_pbn4, rear_rotation
from needlenav.geometry.rotations import rot_x, rotation_to_quaternion
from needlenav.loop.controller import (
    K_NEEDLE,
    ControlPose,
    Gains,
    PathController,
    curvature_of_offsets,
    desired_curvature,
    kappa_max,
    offsets_for_curvature,
    pose_from_estimate,
)
from needlenav.loop.path import ReferencePath

EPS = epsilon_pbn4(1.25)


def straight_path(length=80.0):
    pts = np.stack([np.linspace(0, length, 321), np.zeros(321), np.zeros(321)], axis=1)
    return ReferencePath.from_candidate(pts)


def arc_path(kappa=0.01, length=80.0):
    s = np.linspace(0, length, 401)
    r = 1.0 / kappa
    pts = np.stack([r * np.sin(s / r), r * (1 - np.cos(s / r)), np.zeros_like(s)], axis=1)
    return ReferencePath.from_candidate(pts)


def pose(p=(0, 0, 0), theta=0.0, psi=0.0, phi=0.0, k=K_NEEDLE):
    R = rot_x(phi) @ rear_rotation(theta, psi)
    return ControlPose(position=np.asarray(p, float), rotation=R, theta=theta, psi=psi, k=k,
                       lead_tip=np.asarray(p, float))


def test_zero_error_on_a_straight_path_gives_zero_curvature():
    path = straight_path()
    c = desired_curvature(pose((10, 0, 0)), path.project(np.array([10.0, 0, 0])), 15.0, kappa_max(K_NEEDLE))
    assert np.allclose(c, 0.0, atol=1e-12)
    ctrl = PathController(EPS)
    cmd = ctrl.step(pose((10, 0, 0)), path, 10.1, 0.1)
    assert cmd.delta_v == pytest.approx(0.0, abs=1e-12) and cmd.delta_h == pytest.approx(0.0, abs=1e-12)
    assert np.allclose(cmd.lengths, 10.1)


@pytest.mark.parametrize("offset", [np.array([0, 1.0, 0]), np.array([0, 0, -1.5]), np.array([0, 0.7, 0.7])])
def test_a_lateral_offset_asks_for_curvature_toward_the_path(offset):
    path = straight_path()
    p = np.array([20.0, 0, 0]) + offset
    c = desired_curvature(pose(p), path.project(p), 15.0, kappa_max(K_NEEDLE))
    assert c @ offset < 0                      # toward the path
    assert abs(c[0]) < 1e-12                   # perpendicular to the heading
    assert np.linalg.norm(c) == pytest.approx(np.linalg.norm(offset) / 15.0 ** 2)


def test_heading_error_is_damped():
    path = straight_path()
    th = math.radians(3.0)          # heading toward -z (theta > 0)
    c = desired_curvature(pose((20, 0, 0), theta=th), path.project(np.array([20.0, 0, 0])), 15.0, 1.0)
    assert c[2] > 0                  # turn back up
    assert np.linalg.norm(c) == pytest.approx(2 * math.sin(th) * math.cos(th) / 15.0, rel=1e-9)  # normal to t


def test_feed_forward_on_an_arc_is_the_path_curvature():
    path = arc_path(0.01)
    s = 30.0
    p = np.array([100 * math.sin(s / 100), 100 * (1 - math.cos(s / 100)), 0.0])
    c = desired_curvature(pose(p, psi=s / 100), path.project(p), 15.0, kappa_max(K_NEEDLE))
    assert np.linalg.norm(c) == pytest.approx(0.01, rel=2e-3)
    assert c @ np.array([-math.sin(s / 100), math.cos(s / 100), 0]) > 0   # toward the centre


@pytest.mark.parametrize("theta,psi,phi", [(0, 0, 0), (0.2, -0.3, 0), (0.1, 0.4, math.radians(35)),
                                           (-0.3, 0.1, math.radians(-80))])
@pytest.mark.parametrize("c_body", [(0, 0.005, 0), (0, 0, -0.008), (0, 0.004, 0.006), (0, -0.01, 0.003)])
def test_the_commanded_offsets_reproduce_the_desired_curvature_through_the_forward_model(theta, psi, phi, c_body):
    P = pose((0, 0, 0), theta, psi, phi, k=8e-4)
    c = P.rotation @ np.asarray(c_body, float)
    dv, dh = offsets_for_curvature(c, P, EPS)
    assert np.allclose(curvature_of_offsets(dv, dh, P, EPS), c, atol=1e-12)


def test_saturation_at_what_the_needle_can_do():
    path = straight_path()
    p = np.array([20.0, 30.0, 0])            # far off: the law asks for much more than k * 20 mm
    c = desired_curvature(pose(p), path.project(p), 15.0, kappa_max(K_NEEDLE))
    assert np.linalg.norm(c) == pytest.approx(K_NEEDLE * 20.0)
    ctrl = PathController(EPS, gains=Gains(max_offset_rate_mm_s=1e9))
    cmd = ctrl.step(pose(p), path, 20.1, 0.1)
    assert abs(cmd.delta_h) <= 20.0 + 1e-9 and abs(cmd.delta_v) <= 20.0 + 1e-9
    assert cmd.delta_h == pytest.approx(-20.0)     # steer toward -y: segment 4 ahead
    assert cmd.lengths[3] == pytest.approx(40.1) and cmd.lengths[1] == pytest.approx(20.1)


def test_the_slew_limit_bounds_the_offset_rate():
    path = straight_path()
    p = np.array([20.0, 30.0, 0])
    ctrl = PathController(EPS, gains=Gains(max_offset_rate_mm_s=5.0))
    cmd = ctrl.step(pose(p), path, 20.1, 0.1)
    assert cmd.delta_h == pytest.approx(-0.5)


@pytest.mark.parametrize("use_roll", [True, False])
def test_pose_from_estimate_recovers_the_rear_frame(use_roll):
    """A synthetic estimate built with the model: the rear frame comes back (the roll only
    with use_roll=True; without it the frame is the heading's untwisted one)."""
    from needlenav.estimation.needles.pbn4.model import Pbn4Needle, state_from_pose, tip_poses

    needle = Pbn4Needle(k=K_NEEDLE)
    L = np.array([32.0, 25.0, 25.0, 37.0])
    phi = np.full(4, math.radians(25.0))
    x = state_from_pose(np.array([25.0, 1.0, -2.0, 0.15, -0.2]), L, phi, needle.eps)
    pos, rot = tip_poses(x, needle)
    M = np.eye(4)
    M[:3, 3] = [1.0, 2.0, 3.0]           # tracker -> insertion: a shift
    pos_tr = pos - M[:3, 3]
    P = pose_from_estimate(pos_tr, rotation_to_quaternion(rot), np.degrees(phi), L, M, needle.eps, needle.k,
                           use_roll=use_roll)
    R_true = rot_x(phi[0]) @ rear_rotation(0.15, -0.2)
    p_true = rot_x(phi[0]) @ np.array([25.0, 1.0, -2.0]) - M[:3, 3]
    # without the roll the rear tip's tiny arc (~0.1 mm) is removed in a slightly wrong frame
    assert np.allclose(P.position, p_true, atol=1e-6 if use_roll else 0.1)
    if use_roll:
        assert np.allclose(P.rotation, R_true, atol=1e-6)
        assert P.theta == pytest.approx(0.15, abs=1e-6) and P.psi == pytest.approx(-0.2, abs=1e-6)
    else:
        assert np.allclose(P.heading, R_true[:, 0], atol=1e-3)      # the heading is kept
        assert not np.allclose(P.rotation, R_true, atol=1e-2)       # the roll is not


# ------------------------------------------------------------------ replanning policy

def test_prediction_converges_from_a_small_error_and_not_from_a_large_one():
    from needlenav.loop.replan import predict

    path = straight_path(80.0)
    kmax = kappa_max(K_NEEDLE)
    near = predict(pose((10.0, 0.5, 0.0)), path, 15.0, kmax)
    far = predict(pose((60.0, 0.0, 0.0), psi=math.radians(20.0)), path, 15.0, kmax)
    assert near.terminal_error_mm < 0.2
    assert far.terminal_error_mm > 1.5
    assert np.all(np.diff(near.s) > 0)


def test_the_policy_replans_when_the_prediction_misses_and_a_failed_replan_is_no_error():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from _planning_scenes import ball_scene

    from needlenav.loop.replan import ReplanPolicy, ReplanSettings

    scene = ball_scene(n=90, balls=((45, 70, 45, 4),))
    pts = np.stack([np.linspace(10, 80, 281), np.full(281, 45.0), np.full(281, 45.0)], axis=1)
    path = ReferencePath.from_candidate(pts)
    policy = ReplanPolicy(scene, path.target, 0.014, 1.25, seed=0, settings=ReplanSettings(error_threshold_mm=0.3))
    on = pose((20.0, 45.0, 45.0))
    assert policy.consider(10.0, 10.0, on, path, 0.05, 15.0, kappa_max(K_NEEDLE), 0.0) is None
    off = pose((35.0, 47.0, 45.0), psi=math.radians(8.0))
    ev = policy.consider(20.0, 20.0, off, path, 0.05, 15.0, kappa_max(K_NEEDLE), 0.0)
    assert ev is not None and "predicted terminal error" in ev.trigger
    assert ev.ok and ev.points is not None and np.allclose(ev.points[-1], path.target, atol=1e-6)
    assert ev.switch_depth_mm == pytest.approx(21.0)
    # not again within 10 mm
    assert policy.consider(25.0, 25.0, off, path, 0.05, 15.0, kappa_max(K_NEEDLE), 0.0) is None
    # a pose from which the target is out of reach: a failed replan, not an exception
    behind = pose((40.0, 60.0, 45.0), psi=math.radians(80.0))
    ev2 = policy.consider(40.0, 40.0, behind, path, 0.05, 15.0, kappa_max(K_NEEDLE), 0.0)
    assert ev2 is not None and not ev2.ok and ev2.reason


def test_the_slew_limited_prediction_changes_its_curvature_at_most_at_the_rate():
    from needlenav.loop.replan import predict

    path = arc_path(0.01, 80.0)
    kmax = kappa_max(K_NEEDLE)
    free = predict(pose(), path, 15.0, kmax)
    rate = 2e-4
    slow = predict(pose(), path, 15.0, kmax, curvature=np.zeros(3), curvature_rate=rate)
    step = np.linalg.norm(np.diff(slow.curvatures, axis=0), axis=1)
    # the change per step: the capped one, plus the turn of c with the heading it stays normal to
    # (|c| x the heading's turn per step <= kmax x kmax x 0.5 mm)
    assert np.all(step <= rate * 0.5 + kmax * kmax * 0.5 + 1e-12)
    assert np.max(step[:10]) <= rate * 0.5 * 1.001
    assert slow.terminal_error_mm > free.terminal_error_mm + 0.5


def _ball_scene(balls):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from _planning_scenes import ball_scene

    return ball_scene(n=90, balls=balls)


def test_the_clearance_trigger_looks_at_the_leading_tips_ahead_of_the_rear(monkeypatch):
    from needlenav.loop import replan as R

    # a (voxel) ball beside the path 2 mm before its end: the path's clearance there < 0, at the target 0.75 mm
    scene = _ball_scene(((78, 50.0, 45, 4),))
    pts = np.stack([np.linspace(10, 80, 281), np.full(281, 45.0), np.full(281, 45.0)], axis=1)
    path = ReferencePath.from_candidate(pts)
    planned = []
    from types import SimpleNamespace

    monkeypatch.setattr(R.ReplanPolicy, "_plan", lambda self, *a: planned.append(a) or SimpleNamespace(ok=False))
    rear = pose((60.0, 45.0, 45.0))
    # the rear alone stops 10 mm short of the target plane, at x = 70: nothing near the ball
    rear_only = R.ReplanPolicy(scene, path.target, 0.014, 1.25, seed=0, settings=R.ReplanSettings())
    pred = R.predict(rear, path, 15.0, kappa_max(K_NEEDLE), lead_mm=10.0)
    assert pred.points[-1][0] == pytest.approx(70.0, abs=0.6)
    assert rear_only._clearance(pred, 0.0) > 3.0
    # with the leading tips 10 mm ahead the passage is seen and the policy replans
    policy = R.ReplanPolicy(scene, path.target, 0.014, 1.25, seed=0, settings=R.ReplanSettings(compare=False))
    policy.consider(60.0, 50.0, rear, path, 0.05, 15.0, kappa_max(K_NEEDLE), 10.0)
    assert len(planned) == 1 and "predicted clearance" in planned[0][5]


def test_the_policy_warms_the_planner_when_it_is_made(monkeypatch):
    """Before any replan's clock starts (the first warm-up of a process loads the kernels)."""
    import needlenav.planning.warm as warm
    from needlenav.loop.replan import ReplanPolicy

    calls = []
    monkeypatch.setattr(warm, "warm_up", lambda scene, needle=None: calls.append(scene))
    scene = _ball_scene(((45, 70, 45, 4),))
    for seed in range(2):
        ReplanPolicy(scene, np.array([80.0, 45.0, 45.0]), 0.014, 1.25, seed=seed)
    assert calls == [scene, scene]


def test_a_replan_the_loop_is_predicted_to_follow_worse_is_not_adopted():
    from needlenav.loop.replan import ReplanPolicy, ReplanSettings

    scene = _ball_scene(((45, 70, 45, 4),))
    pts = np.stack([np.linspace(10, 80, 281), np.full(281, 45.0), np.full(281, 45.0)], axis=1)
    path = ReferencePath.from_candidate(pts)
    # the needle 2 mm off and heading away: the prediction misses by more than 0.3 mm
    off = pose((35.0, 47.0, 45.0), psi=math.radians(8.0))
    kw = dict(error_threshold_mm=0.3)
    fast = ReplanPolicy(scene, path.target, 0.014, 1.25, seed=0, settings=ReplanSettings(**kw)).consider(
        20.0, 20.0, off, path, 0.05, 15.0, kappa_max(K_NEEDLE), 0.0, np.zeros(3), 4.6e-3)
    assert fast is not None and fast.ok   # a path straight to the target from there beats steering back
    # with a needle whose curvature can hardly change, the new path is predicted to end farther off: kept the old
    slow = ReplanPolicy(scene, path.target, 0.014, 1.25, seed=0, settings=ReplanSettings(**kw)).consider(
        20.0, 20.0, off, path, 0.05, 15.0, kappa_max(K_NEEDLE), 0.0, np.zeros(3), 1e-7)
    assert slow is not None and not slow.ok
    assert "kept the current path" in slow.reason and slow.points is None
