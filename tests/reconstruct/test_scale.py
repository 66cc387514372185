"""The calibration block found and measured in aligned clouds; scale and azimuth from it."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from synth_clouds import block_samples, scene_cloud  # noqa: E402

from station.reconstruct.scale import BlockNotFound, azimuth_correction, find_block  # noqa: E402

RIM_Y = 80.0


def _block_scene(yaw=0.0, centre=(95.0, 0.0), n=12_000, noise=0.2, seed=0, size=(40.0, 60.0, 30.0)):
    rng = np.random.default_rng(seed)
    b = block_samples(n, rng, size=size, centre_xz=centre, yaw_deg=yaw)
    # a pot-like ring (radius 45) so the clearance test matters, in the pot frame
    ang = rng.uniform(0, 2 * np.pi, 20_000)
    pot = np.stack([45 * np.cos(ang), rng.uniform(0, RIM_Y, 20_000), 45 * np.sin(ang)], 1)
    P = np.concatenate([b, pot]) + rng.normal(0, noise, (n + 20_000, 3))
    return P - [0.0, RIM_Y, 0.0]


def test_block_measured_in_the_true_scene():
    pts, _, lab, s = scene_cloud(seed=3, n_plant=40_000, n_block=10_000, outliers=300)
    P = pts - [0.0, s.rim_y_mm, 0.0]  # the pot frame
    fit = find_block(P, s.spec.pot.top_diameter_mm / 2, (40, 60, 30))
    chk = fit.check()
    assert abs(chk["rel_err"][0]) < 0.005 and abs(chk["rel_err"][2]) < 0.005, chk
    assert abs(chk["height_rel_err"]) < 0.015, chk
    assert abs(fit.scale - 1.0) < 0.005
    assert np.allclose(fit.centre, [95.0, -s.rim_y_mm, 0.0], atol=0.6)
    assert min(fit.yaw_deg, 180 - fit.yaw_deg) < 0.5
    assert chk["true_mm"] == [40.0, 60.0, 30.0]


@pytest.mark.parametrize("turn", [25.0, -110.0])
def test_turned_block_and_azimuth(turn):
    """The block of the station file (at (95, 0), unturned) in a cloud turned by `turn`
    about y, as an SfM cloud is after alignment: the correction turns it back."""
    a = np.radians(turn)
    centre = (95.0 * np.cos(a), -95.0 * np.sin(a))
    P = _block_scene(yaw=turn, centre=centre)
    fit = find_block(P, 45.0, (40, 60, 30))
    assert abs(((fit.yaw_deg - turn) + 90) % 180 - 90) < 0.5
    assert np.allclose(fit.centre[[0, 2]], centre, atol=0.5)
    phi, msgs = azimuth_correction(fit, (95.0, 0.0), 0.0)
    assert msgs == []
    assert abs(((phi + turn) + 180) % 360 - 180) < 0.3
    # a block whose faces disagree with its position: the position wins, with a message
    phi2, msgs2 = azimuth_correction(fit, (95.0, 0.0), 40.0)
    assert abs(((phi2 + turn) + 180) % 360 - 180) < 1.0 and "disagree" in msgs2[0]


def test_scaled_cloud_gives_the_scale():
    P = _block_scene(seed=3) * 0.05  # 1 unit = 20 mm
    fit = find_block(P, 45.0 * 0.05, (40, 60, 30), mm_per_unit=20.0 * 0.9)
    assert abs(fit.scale / 20.0 - 1) < 0.005
    assert abs(fit.check(fit.scale)["max_abs_rel_err"]) < 0.02


def test_wrong_block_size_shows_in_the_check():
    P = _block_scene(size=(41.2, 61.8, 30.9))  # 3 % larger than the station file says
    chk = find_block(P, 45.0, (40, 60, 30)).check()
    assert 0.02 < chk["max_abs_rel_err"] < 0.045


def test_no_block_is_a_clear_error():
    rng = np.random.default_rng(0)
    ang = rng.uniform(0, 2 * np.pi, 5000)
    pot = np.stack([45 * np.cos(ang), rng.uniform(-80, 0, 5000), 45 * np.sin(ang)], 1)
    with pytest.raises(BlockNotFound, match="calibration block not found"):
        find_block(pot, 45.0, (40, 60, 30))


def test_calibrate_frame_metric_and_sfm():
    from synth_clouds import camera_rings, random_rotation

    from station.config import load_station
    from station.reconstruct.align import apply_transform, rough_mm_per_unit
    from station.reconstruct.scale import calibrate_frame

    blk = load_station("profiles/station-sim.yaml").calibration_block
    pts, _, lab, s = scene_cloud(seed=4, n_plant=40_000, n_block=8_000, outliers=200)
    truth = (pts - [0.0, s.rim_y_mm, 0.0])[lab != 9]
    T, rec = calibrate_frame(pts, blk, metric=True, camera_centres=camera_rings(),
                             camera_up=np.tile([0.0, 1.0, 0.0], (2, 1)))
    assert rec["scale"] == 1.0 and rec["scale_source"] == "calibration"
    assert rec["block_check"]["max_abs_rel_err"] < 0.015 and abs(rec["block_azimuth_err_deg"]) < 0.5
    assert np.median(np.linalg.norm(apply_transform(T, pts)[lab != 9] - truth, axis=1)) < 0.5
    R, sc = random_rotation(np.random.default_rng(2)), 0.021
    P = sc * pts @ R.T + [1.0, 2.0, 3.0]
    rings = [sc * r @ R.T + [1.0, 2.0, 3.0] for r in camera_rings()]
    unit = rough_mm_per_unit(rings, [1150.0, 880.0])
    assert abs(unit * sc - 1) < 1e-6
    T, rec = calibrate_frame(P, blk, metric=False, camera_centres=rings, camera_up=np.tile(R @ [0, 1.0, 0], (2, 1)),
                             mm_per_unit=unit * 1.05)
    assert rec["scale_source"] == "block" and abs(rec["scale"] * sc - 1) < 0.005
    assert np.median(np.linalg.norm(apply_transform(T, P)[lab != 9] - truth, axis=1)) < 0.6
    with pytest.raises(BlockNotFound, match="no scale"):
        calibrate_frame(P[lab != 3], blk, metric=False, camera_centres=rings, mm_per_unit=unit)
