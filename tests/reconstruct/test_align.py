"""Automatic coordinate calibration on the simulator's true surfaces with known frames."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from synth_clouds import camera_rings, random_rotation, scene_cloud  # noqa: E402

from station.reconstruct.align import PotNotFound, align_to_pot, apply_transform, seed_rotation  # noqa: E402
from station.reconstruct.scale import azimuth_correction, find_block, scale_matrix, yaw_matrix  # noqa: E402


def _axis_angle(axis, deg):
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = math.radians(deg)
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def _angle_deg(R):
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1) / 2, -1, 1))))


@pytest.fixture(scope="module")
def scene():
    return scene_cloud(seed=3, n_plant=60_000, n_block=8_000, noise_mm=0.2, outliers=500)


def test_seed_rotation_is_equation_3():
    n = np.array([0.1, 0.95, -0.2])
    R, theta, alpha = seed_rotation(n)
    t, a = math.radians(theta), math.radians(alpha)
    eq3 = np.array([[math.cos(t), math.sin(t), 0],
                    [-math.sin(t) * math.cos(a), math.cos(t) * math.cos(a), math.sin(a)],
                    [math.sin(t) * math.sin(a), -math.cos(t) * math.sin(a), math.cos(a)]])
    assert np.allclose(R, eq3)
    assert np.allclose(R @ (n / np.linalg.norm(n)), [0, 1, 0])
    for m in ([0, 0, 1.0], [0, -1.0, 0], [1.0, 0, 0]):  # any direction, also upside down
        assert np.allclose(seed_rotation(np.array(m))[0] @ m, [0, 1, 0])


def test_metric_cloud_tilted_and_shifted(scene):
    pts, _, lab, s = scene
    Rt = _axis_angle([1, 0, 1], 1.5)
    t = np.array([3.0, -2.0, 1.0])
    P = pts @ Rt.T + t
    rings = [r @ Rt.T + t for r in camera_rings()]
    a = align_to_pot(P, camera_centres=rings, camera_up=np.tile(Rt @ [0, 1.0, 0], (4, 1)))
    rim_true = Rt @ [0, s.rim_y_mm, 0] + t
    assert np.linalg.norm(a.rim.centre - rim_true) < 0.5
    normal_err = math.degrees(math.acos(min(1.0, a.rim.normal @ (Rt @ [0, 1.0, 0]))))
    assert normal_err < 0.2, normal_err
    R_pot = s.spec.pot.top_diameter_mm / 2
    assert R_pot - s.spec.pot.wall_mm - 0.5 < a.rim.radius < R_pot + 0.5
    assert a.rim.inliers >= 0.8 * a.rim.samples
    M = a.transform[:3, :3] @ Rt  # station frame -> pot frame: no turn left at all
    assert _angle_deg(M) < 0.2
    out = a.apply(P)
    expect = pts - [0, s.rim_y_mm, 0]
    assert np.abs(out - expect)[lab != 9].max() < 1.0
    stem = out[lab == 1]
    assert stem[:, 1].max() > 100  # the stem rises along +y
    assert a.up_source == "cameras"


def test_sfm_frame_recovered_with_block(scene):
    """Arbitrary rotation, scale and shift; the camera rings give up; the block gives the
    azimuth and the scale."""
    pts, _, lab, s = scene
    rng = np.random.default_rng(5)
    R, sc, t = random_rotation(rng), 0.0137, np.array([3.0, -1.0, 2.0])
    P = sc * pts @ R.T + t
    rings = [sc * r @ R.T + t for r in camera_rings()]
    guess = 1.1 / sc  # the rough unit is 10 % off
    a = align_to_pot(P, camera_centres=rings, camera_up=np.tile(R @ [0, 1.0, 0], (4, 1)), mm_per_unit=guess)
    assert math.degrees(math.acos(min(1.0, a.rim.normal @ (R @ [0, 1.0, 0])))) < 0.2
    A = a.apply(P)
    blk = find_block(A, a.rim.radius, (40, 60, 30), mm_per_unit=guess)
    # the scale is the block's height ratio (a carved hull overstates width and depth, so the
    # seed's height alone is used): on these noisy true-surface samples it comes within 0.7 %
    assert abs(blk.scale * sc - 1) < 0.01
    phi, msgs = azimuth_correction(blk, (95.0, 0.0), 0.0)
    assert msgs == []
    F = scale_matrix(blk.scale) @ yaw_matrix(phi) @ a.transform
    lin = F[:3, :3] / blk.scale
    assert _angle_deg(lin @ R) < 0.2  # cloud frame -> pot frame undoes the random turn
    out = apply_transform(F, P)
    assert np.median(np.linalg.norm(out - (pts - [0, s.rim_y_mm, 0]), axis=1)[lab != 9]) < 0.6


def test_upside_down_cloud_without_cameras(scene):
    pts, _, _, s = scene
    rng = np.random.default_rng(11)
    R = random_rotation(rng) @ _axis_angle([1, 0, 0], 180)
    P = 0.02 * pts @ R.T
    a = align_to_pot(P, mm_per_unit=None)
    assert a.up_source == "principal_axes" and a.messages
    assert math.degrees(math.acos(min(1.0, a.rim.normal @ (R @ [0, 1.0, 0])))) < 0.2
    assert np.linalg.norm(a.rim.centre - 0.02 * R @ [0, s.rim_y_mm, 0]) < 0.02 * 0.6


def test_no_pot_is_a_clear_error(scene):
    pts, _, lab, _ = scene
    plant = pts[(lab == 1) | (lab == 2)]
    with pytest.raises(PotNotFound, match="no pot found"):
        align_to_pot(plant, camera_centres=camera_rings())
    with pytest.raises(PotNotFound, match="at least 200 points"):
        align_to_pot(np.zeros((10, 3)))


def test_filled_top_as_a_visual_hull_makes_it(scene):
    """Carving cannot see into the pot: its cloud has a cap at rim height instead of the
    soil and the inner wall. The rim must not drift inwards on that cap."""
    from firmware_sim.world.pot import outer_radius

    pts, _, lab, s = scene
    r = np.hypot(pts[:, 0], pts[:, 2])
    inside = (lab == 0) & (pts[:, 1] > s.soil_y_mm - 0.5) & (r < outer_radius(s.spec.pot, pts[:, 1]) - 0.3)
    rng = np.random.default_rng(3)
    R = s.spec.pot.top_diameter_mm / 2
    rr, aa = R * np.sqrt(rng.uniform(0, 1, 5000)), rng.uniform(0, 2 * np.pi, 5000)
    cap = np.stack([rr * np.cos(aa), np.full(5000, s.rim_y_mm), rr * np.sin(aa)], 1) + rng.normal(0, 0.2, (5000, 3))
    a = align_to_pot(np.concatenate([pts[~inside], cap]), camera_centres=camera_rings())
    assert np.linalg.norm(a.rim.centre - [0, s.rim_y_mm, 0]) < 0.5
    assert R - 1.0 < a.rim.radius < R + 0.5
    assert math.degrees(math.acos(min(1.0, a.rim.normal[1]))) < 0.2


def test_a_cap_a_little_above_the_rim_still_leaves_the_rim_found():
    """The hull's cap over the pot's opening can stand a fraction of a millimetre above the
    rim: then every direction's top-most point lies on the cap at the inner edge of the
    samples' window (4.5 mm inside the rough circle), and a rough radius 0.2 mm short puts
    them 4.7 mm inside the fitted circle. They are still the rim's plane, not a missing
    rim (tuning seedling 104 failed so: rough radius 54.7, fitted 54.88, 48 of 90 samples
    4.5-4.6 mm inside)."""
    from station.reconstruct.align import _fit_rim

    rng = np.random.default_rng(4)
    R, n = 50.0, 40_000
    a = rng.uniform(0, 2 * np.pi, n)
    wall = np.stack([R * np.cos(a), rng.uniform(-8.0, 0.0, n), R * np.sin(a)], 1)
    b = rng.uniform(0, 2 * np.pi, n)
    rr = np.sqrt(rng.uniform(0, (R - 0.3) ** 2, n))
    cap = np.stack([rr * np.cos(b), 0.3 + 0.1 * (R - rr), rr * np.sin(b)], 1)  # bulging inwards
    P = np.vstack([wall, cap]) + rng.normal(0, 0.05, (2 * n, 3))
    centre, normal, r, inliers, samples, _ = _fit_rim(P, np.array([0.0, 1.0, 0.0]), np.zeros(3), R - 0.2, 1.0)
    assert inliers >= 0.5 * samples
    assert r == pytest.approx(R, abs=0.3)
    assert np.linalg.norm(centre[[0, 2]]) < 0.3
