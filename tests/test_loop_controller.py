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

def _ball_scene(balls):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from _planning_scenes import ball_scene

    return ball_scene(n=90, balls=balls)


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
