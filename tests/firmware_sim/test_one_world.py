"""One simulated world (issue 8 item 2): calibration and scanning see the same true cameras.

The simulated technician calibrates the default station (both cameras at 480 x 344, the
turntable at 640 x 458: at 480 px the front camera sees the 9 mm squares too small to
find at every table angle), then the station scans two views at 320 x 229. The scan's
ground_truth.json (written at creation) must hold the very cameras the calibration was
scored against, the calibration must agree with them, and the cameras the scan folder
gives (station.scan.cameras) must project points near the plant where the true cameras do.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.station import SimulatedStation, true_cameras
from firmware_sim.calibration_rig import build_sim_rig
from station.calibration.store import latest_calibration
from station.camera_model import CameraModel, Intrinsics, Pose
from station.clock import VirtualClock
from station.commands.sim_calibration import calibrate_sim_station, needs_calibration
from station.config import load_profile, load_station
from station.daemon import Daemon
from station.panel_ui import Command
from station.scan.cameras import scan_cameras

ROOT = Path(__file__).resolve().parents[2]
SCAN_SIZE = (320, 229)


def scan_sim(station, data_dir: Path, views: int, size=SCAN_SIZE, step_deg: float = 5.0, seed: int = 3):
    """A scan through the daemon on the simulated station, started as the service starts one;
    returns (outcome, what the folder and the queue held when the table first moved)."""
    prof = load_profile(ROOT / "profiles" / "massoniana-1y.yaml")
    # fixed settle as long as the adaptive one's longest wait: this test is about the cameras,
    # and the adaptive settle's frames cost more than the two views
    prof = dataclasses.replace(prof, scan=dataclasses.replace(prof.scan, step_deg=step_deg),
                               settle=dataclasses.replace(prof.settle, mode="fixed",
                                                          fixed_delay_s=prof.settle.max_wait_s))
    clock = VirtualClock()
    sim = SimulatedStation(station, clock, seed=seed, camera_size=size, with_panel=False, data_dir=data_dir)
    st = sim.start()
    seen: dict = {}
    devices = sim.devices(frame_interval_s=prof.settle.camera_frame_interval_s())
    try:
        daemon = Daemon(st, prof, devices, clock, data_dir=data_dir, views=views, settle_width=160)

        def progress(done, total, phase):
            if not seen:
                seen["files"] = sorted(p.name for p in daemon.current.path.iterdir())
                seen["jobs"] = len(daemon.job_queue.jobs())

        daemon.on_progress = progress
        daemon.start_up()
        # the operator's start, as `station run --sim` handles it (issue 13 defect 6)
        outcome = daemon.handle(Command("start", "P-1"))
    finally:
        devices.close()
        sim.close()
    return outcome, seen


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    st = load_station(ROOT / "profiles" / "station-sim.yaml")
    # the simulated lens has k1, k2 and tangential terms: this test is about one world, not
    # about the model choice (tests/calibration), so the 22 cheap views solve the lens's own
    # model (with `auto` they leave the oblique centre 3.6 px off at 480 px)
    st = dataclasses.replace(st, calibration=dataclasses.replace(
        st.calibration, intrinsics_model="focal+k1+k2+centre+tangential"))
    data = tmp_path_factory.mktemp("calibrated")
    before = needs_calibration(data, st)
    fig = calibrate_sim_station(st, data, size=(480, 344), turntable_size=(640, 458), poses=22,
                                turntable_angles=range(-60, 61, 15), scale=False)
    outcome, seen = scan_sim(st, data, views=2, step_deg=60.0)
    return st, data, fig, before, outcome, seen


def test_the_true_cameras_are_one_set_from_the_station_file():
    st = load_station(ROOT / "profiles" / "station-sim.yaml")
    truth = true_cameras(st)
    with build_sim_rig(st, 320, 229) as rig:
        for n, t in truth.items():
            assert rig.true_poses[n] is t.pose or np.array_equal(rig.true_poses[n].R, t.pose.R)
            assert rig.true_intrinsics[n] == t.at_size(320, 229) == t.intrinsics.scaled(320, 229)
    other = true_cameras(dataclasses.replace(st, sim=dataclasses.replace(st.sim, seed=5)))
    for cc in st.cameras:
        nominal = cc.nominal_pose()
        for t in (truth[cc.name], other[cc.name]):
            d = t.pose.center - nominal.center
            assert 0.1 < np.linalg.norm(d) and np.all(np.abs(d) <= 3.0)
            turn = np.degrees(np.arccos(np.clip((np.trace(t.pose.R @ nominal.R.T) - 1) / 2, -1, 1)))
            assert 0.01 < turn <= 0.4 * np.sqrt(3)
        assert not np.allclose(truth[cc.name].pose.t, other[cc.name].pose.t)


def test_the_calibration_finds_the_cameras_ground_truth_records(calibrated):
    st, data, fig, before, outcome, seen = calibrated
    assert before == ["front", "oblique"] and needs_calibration(data, st) == []
    gt = json.loads((outcome.folder.path / "ground_truth.json").read_text())
    assert gt["sim_seed"] == st.sim.seed and set(gt["cameras"]) == {"front", "oblique"}
    for n, cam in gt["cameras"].items():
        true_intr = Intrinsics.from_dict(cam["sensor_intrinsics"])
        true_pose = Pose.from_dict(cam["pose_at_zero"])
        assert Intrinsics.from_dict(cam["intrinsics"]) == true_intr.scaled(*SCAN_SIZE)
        c = latest_calibration(data, n)
        # the routines were scored against exactly these cameras: one world
        assert Intrinsics.from_dict(c.data["sim"]["true_intrinsics"]) == true_intr.scaled(480, 344)
        np.testing.assert_allclose(c.data["sim_turntable"]["true_pose_at_zero"]["R"], true_pose.R, atol=1e-12)
        np.testing.assert_allclose(c.data["sim_turntable"]["true_pose_at_zero"]["t"], true_pose.t, atol=1e-9)
        # and found them within the routines' accuracy
        est = c.intrinsics.scaled(true_intr.width, true_intr.height)
        assert abs(est.fx / true_intr.fx - 1) < 0.01 and abs(est.fy / true_intr.fy - 1) < 0.01, n
        assert np.hypot(est.cx - true_intr.cx, est.cy - true_intr.cy) < 3.0 * true_intr.width / 480, n
        assert abs(est.dist[0] - true_intr.dist[0]) < 0.03, n
        assert np.linalg.norm(c.pose_at_zero.center - true_pose.center) < 10.0, n
        err = fig["turntable"]["cameras"][n]["error"]
        print(n, "intrinsics", fig["camera"]["cameras"][n]["error"], "axis", err)
        assert err["axis_angle_err_deg"] < 0.3 and err["axis_pos_err_mm"] < 2.5, (n, err)  # 1.5 mm measured


def test_a_calibrated_sim_scan_gives_the_true_cameras(calibrated):
    st, data, fig, before, outcome, seen = calibrated
    assert outcome.status == "complete" and outcome.job_id is not None
    # ground truth and the calibration copies were in the folder before the table first moved
    assert "ground_truth.json" in seen["files"] and "calibration" in seen["files"] and seen["jobs"] == 0
    folder = outcome.folder
    gt = json.loads((folder.path / "ground_truth.json").read_text())
    cams = scan_cameras(folder)
    assert [(c.camera, c.view) for c in cams] == [("front", 0), ("front", 1), ("oblique", 0), ("oblique", 1)]
    rng = np.random.default_rng(0)
    r, a = 60.0 * np.sqrt(rng.uniform(0, 1, 400)), rng.uniform(0, 2 * np.pi, 400)
    pts = np.stack([r * np.cos(a), rng.uniform(0.0, 300.0, 400), r * np.sin(a)], axis=1)  # the plant's space
    worst = {}
    for c in cams:
        assert c.source == "calibrated" and c.warnings == () and c.calibration_id == latest_calibration(data, c.camera).id
        assert (c.model.intrinsics.width, c.model.intrinsics.height) == SCAN_SIZE
        t = gt["cameras"][c.camera]
        true = CameraModel(Intrinsics.from_dict(t["intrinsics"]),
                           Pose.from_dict(t["pose_at_zero"]).compose_turntable(c.encoder_deg))
        uv_true, uv = true.project(pts), c.model.project(pts)
        inside = np.all((uv_true > 0) & (uv_true < np.array(SCAN_SIZE) - 1), axis=1)
        assert inside.sum() > 100
        worst[(c.camera, c.view)] = float(np.max(np.linalg.norm(uv - uv_true, axis=1)[inside]))
    print("max reprojection error vs the true cameras (px at 320 x 229):", worst)
    assert max(worst.values()) < 0.5, worst


def test_scan_calibrate_is_for_the_simulator_only(tmp_path, capsys):
    from station.cli import main

    assert main(["scan", "--calibrate", "--out", str(tmp_path)]) == 2
    assert "--calibrate needs --sim" in capsys.readouterr().err
    assert not (tmp_path / "calibration").exists()
