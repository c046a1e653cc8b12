"""The kinematic search volume (Fig. 3.2) and the ellipsoid region."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from needlenav.geometry.frames import CHORD_HELPERS, chord_axis, chord_frame, chord_transform
from needlenav.planning.search_volume import EllipsoidRegion, KinematicSearchVolume, b_centre

K = 0.014
R = 1 / K


def ksv(D, kmax=K, entry=(0, 0, 0), direction=(1, 0, 0)):
    e = np.asarray(entry, float)
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    return KinematicSearchVolume.build(e, e + D * d, kmax)


@pytest.mark.parametrize("D", [5.0, 40.0, 78.0, 150.0, 200.0])
def test_straight_segment_from_entry_to_target_is_inside(D):
    v = ksv(D, direction=(1, 2, -0.5))
    t = np.linspace(0, 1, 501)[:, None]
    assert v.contains(v.entry + t * (v.target - v.entry)).all()


@pytest.mark.parametrize("D", [30.0, 78.0, 150.0])
def test_unreachable_disc_c_is_outside(D):
    v = ksv(D)
    # points of disc C (inside circle A, centre (0, r)), revolved: any radial direction
    rng = np.random.default_rng(0)
    ang = rng.uniform(0, 2 * np.pi, 300)
    rad = R * np.sqrt(rng.uniform(0, 0.98, 300))
    x = rad * np.cos(ang)
    y = R + rad * np.sin(ang)
    keep = y > 1e-3
    assert not v.contains_2d(x[keep], y[keep]).any()


def test_point_behind_the_entry_is_outside():
    v = ksv(78.0)
    assert not v.contains(np.array([[-1.0, 0, 0], [-5, 1, 0]])).any()
    assert not v.contains(np.array([[79.0 + R * 3, 0, 0]])).any()


@settings(max_examples=30, deadline=None)
@given(st.floats(10, 200), st.floats(0, 2 * math.pi), st.integers(0, 1000))
def test_volume_is_symmetric_about_the_entry_target_axis(D, angle, seed):
    v = ksv(D)
    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(-5, D + 5, 400), rng.uniform(-70, 70, 400), rng.uniform(-70, 70, 400)])
    rot = Rotation.from_rotvec([angle, 0, 0])
    assert np.array_equal(v.contains(pts), v.contains(rot.apply(pts)))
    mirrored = pts * np.array([1, -1, 1])
    assert np.array_equal(v.contains(pts), v.contains(mirrored))


def test_volume_does_not_depend_on_where_the_axis_points():
    a = ksv(78.0)
    b = ksv(78.0, entry=(10, -20, 5), direction=(0.3, -1, 0.8))
    rng = np.random.default_rng(1)
    x = rng.uniform(-5, 85, 500)
    rho = rng.uniform(0, 12, 500)
    assert np.array_equal(a.contains_2d(x, rho), b.contains_2d(x, rho))


def test_boundary_is_the_k_max_s_curve_through_p():
    D = 100.0
    v = ksv(D)
    xb, yb = v.centre_b
    xp, yp = v.point_p
    # B is r from TP and 2r from A; P lies on both circles
    assert math.hypot(D - xb, yb) == pytest.approx(R)
    assert math.hypot(xb, yb - R) == pytest.approx(2 * R)
    assert math.hypot(xp, yp - R) == pytest.approx(R)
    assert math.hypot(xp - xb, yp - yb) == pytest.approx(R)
    # just under the S-curve is inside, just above is outside
    x = np.linspace(1, D - 1, 50)
    top = np.where(x <= xp, R - np.sqrt(np.maximum(R**2 - x**2, 0)), yb + np.sqrt(np.maximum(R**2 - (x - xb) ** 2, 0)))
    x, top = x[top > 0.1], top[top > 0.1]
    assert v.contains_2d(x, top - 0.05).all()
    assert not v.contains_2d(x, top + 0.05).any()


def test_no_volume_beyond_sqrt8_r():
    assert ksv(math.sqrt(8) * R + 0.1) is None
    assert b_centre(math.sqrt(8) * R * 1.01, R) is None
    assert ksv(math.sqrt(8) * R - 1.0) is not None


def test_bounds_hold_the_volume():
    v = ksv(120.0, entry=(3, 4, 5), direction=(1, 1, 0.2))
    lo, hi = v.bounds()
    rng = np.random.default_rng(2)
    pts = rng.uniform(lo - 30, hi + 30, (20000, 3))
    inside = v.contains(pts)
    assert inside.any()
    assert np.all(pts[inside] >= lo - 1e-9) and np.all(pts[inside] <= hi + 1e-9)


def test_ellipsoid_membership_and_growth():
    e = EllipsoidRegion(np.zeros(3), np.array([60.0, 0, 0]), 10.0)
    assert e.contains(np.array([[30.0, 9.9, 0], [0, 0, 0], [60, 0, 0]])).all()
    assert not e.contains(np.array([[30.0, 10.1, 0]])).any()
    g = e.grown(1.5)
    assert g.semi_minor_mm == 15.0 and g.contains(np.array([[30.0, 14.9, 0]])).all()


def test_a_k_max_arc_leaves_the_ksv_but_lies_in_the_arc_lens():
    from needlenav.planning.search_volume import ArcLensRegion

    D = 78.0
    v = ksv(D)
    lens = ArcLensRegion(np.zeros(3), np.array([D, 0, 0]), R)
    # the arc of radius R through EP and TP, bulging along +y
    half = np.arcsin(D / (2 * R))
    th = np.linspace(-half, half, 200)
    centre = np.array([D / 2, -R * np.cos(half), 0])
    arc = centre + R * np.column_stack([np.sin(th), np.cos(th), 0 * th])
    assert lens.contains(arc).all()
    assert not v.contains(arc).all()  # the KSV (heading along the axis) excludes it
    assert lens.max_radial_mm == pytest.approx(R - np.sqrt(R**2 - D**2 / 4))
    assert v.max_radial_mm < lens.max_radial_mm


# ---------------------------------------------------------------- the chord frame (geometry.frames)


@pytest.mark.parametrize("helper", CHORD_HELPERS)
@pytest.mark.parametrize("direction", [(1, 2, -0.5), (0, 0, 1), (0.05, 0, -1), (1, 0, 0), (0, 1, 1e-9)])
def test_chord_frame_is_right_handed_and_orthonormal(helper, direction):
    entry = np.array([3.0, -2.0, 5.0])
    target = entry + 40.0 * np.asarray(direction, float)
    u, a, b, D = chord_frame(entry, target, helper)
    R = np.column_stack([u, a, b])
    assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(entry + D * u, target)
    T = chord_transform(entry, target, helper)
    assert np.array_equal(T[:3, :3], R) and np.array_equal(T[:3, 3], entry)


def test_chord_frame_helper_rules():
    o = np.zeros(3)
    # "z": world z unless the chord is within ~25 degrees of it, then world x
    assert np.allclose(chord_frame(o, [1.0, 0, 0], "z")[1], [0, -1, 0])
    assert np.allclose(chord_frame(o, [0.1, 0, 1.0], "z")[1], [0, 1, 0])  # u x x
    # "least": the world axis of the chord's smallest component
    assert np.allclose(chord_frame(o, [1.0, 0.2, 0.5], "least")[1], np.cross([1, 0.2, 0.5], [0, 1, 0])
                       / np.linalg.norm(np.cross([1, 0.2, 0.5], [0, 1, 0])))
    # "z-or-x": world z unless the chord is (nearly) along it
    assert np.allclose(chord_frame(o, [0.1, 0, 1.0], "z-or-x")[1], [0, -1, 0])  # u x z
    assert np.allclose(chord_frame(o, [0, 0, 1.0], "z-or-x")[1], [0, 1, 0])  # u x x
    with pytest.raises(ValueError, match="coincide"):
        chord_axis(o, o)
    with pytest.raises(ValueError, match="helper"):
        chord_frame(o, [1.0, 0, 0], "y")


@pytest.mark.parametrize("distance", [20.0, 60.0, 140.0, 150.0, 200.0])
def test_the_box_holds_every_point_of_the_volume(distance):
    """bounds() is tight (the sampler scans its grid) but must hold all of A u B."""
    rng = np.random.default_rng(1)
    entry = np.array([3.0, -2.0, 5.0])
    target = entry + distance * Rotation.random(random_state=2).apply([1.0, 0.0, 0.0])
    ksv = KinematicSearchVolume.build(entry, target, 1 / 71.4)
    # points of the (axial, radial) half-plane well beyond the volume, revolved about the axis
    x = rng.uniform(-50, distance + 200, 400_000)
    y = rng.uniform(0, 150, 400_000)
    keep = ksv.contains_2d(x, y)
    assert keep.sum() > 20
    _, a, b, _ = chord_frame(entry, target, helper="z")
    phi = rng.uniform(0, 2 * np.pi, keep.sum())
    pts = (entry + x[keep, None] * ksv.axis
           + y[keep, None] * (np.cos(phi)[:, None] * a + np.sin(phi)[:, None] * b))
    lo, hi = ksv.bounds()
    assert np.all(pts >= lo - 1e-6) and np.all(pts <= hi + 1e-6)
