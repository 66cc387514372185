"""The routines end to end in the simulator: rendered boards and block, real Modbus driver.

Acceptance bars of issue 4. The seeds here (7, 8, 9) were not used while tuning the
technician's poses or the solvers (tuning used seeds 0-2 and the CLI default 0). Images
are 480 x 344 (the seed station's sensor binned) to keep rendering fast on 2 cores; the
board is 12 x 9 squares of 9 mm and 24 poses are kept: the seed's 5 x 4 board has too few corners for a 2 px
principal point with a 22-degree lens (see docs/calibration-format.md).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from station.calibration import routines
from station.calibration.errors import BoardNotFound, NotEnoughPoses
from firmware_sim.calibration_rig import build_sim_rig, nominal_for, place_board_upright
from firmware_sim.technician import SimTechnician
from station.calibration.store import latest_calibration, list_calibrations, save_calibration
from station.cli import main
from station.config import load_station

ROOT = Path(__file__).resolve().parents[2]
W, H = 480, 344


@pytest.fixture(scope="module")
def station_file(tmp_path_factory) -> Path:
    doc = yaml.safe_load((ROOT / "profiles" / "station-sim.yaml").read_text())
    doc["station"]["calibration"].update(board_squares=[12, 9], board_square_mm=9.0, min_images=24)
    p = tmp_path_factory.mktemp("station") / "station-12x9.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def test_cli_camera_sim_meets_the_bars(station_file, tmp_path):
    out = tmp_path / "camera.json"
    rc = main(["calibrate", "camera", "--sim", "--camera", "front", "--station", str(station_file),
               "--width", str(W), "--height", str(H), "--seed", "7", "--poses", "36",
               "--data-dir", str(tmp_path / "data"), "--out", str(out)])
    assert rc == 0
    fig = json.loads(out.read_text())["cameras"]["front"]
    err = fig["error"]
    assert err["focal_rel"] < 0.005, err
    assert err["principal_px"] < 2.0, err
    assert err["k1_abs"] < 0.02, err
    assert fig["rms_px"] < 0.3
    assert {"fx", "fy", "cx", "cy", "dist"} <= set(fig) and len(fig["dist"]) == 5
    stored = latest_calibration(tmp_path / "data", "front")
    assert stored.id == fig["id"] and stored.data["sim"]["intrinsics_error"] == err
    for suffix in ("residuals.png", "corners.png", "report.txt"):
        f = stored.path.with_name(f"{stored.path.stem}.{suffix}")
        assert f.stat().st_size > 100, suffix
    assert stored.path.with_name(f"{stored.path.stem}.corners.png").read_bytes()[:4] == b"\x89PNG"
    # the technician's blurred and repeated frames were rejected for the right reasons
    reasons = " ".join(fig["rejected"])
    assert "duplicate" in reasons


def test_turntable_meets_the_bars(station_file, tmp_path):
    """640 x 458: at 480 px the front camera sees the 9 mm squares only ~10 px wide."""
    st = load_station(station_file)
    data = tmp_path / "data"
    with build_sim_rig(st, 640, 458, seed=8) as rig:
        # Isolate the turntable step: the camera calibrations are the simulator's truth.
        for n, intr in rig.true_intrinsics.items():
            save_calibration(data, n, "camera", {"intrinsics": intr.to_dict()}, station=st.name)
        board = routines.BoardGeometry.from_config(st.calibration, stand_mm=60.0)
        place_board_upright(rig, stand_mm=60.0)
        res = routines.calibrate_turntable(rig.turntable, rig.cameras, st, data, board=board,
                                           angles=list(range(-60, 61, 15)), clock=rig.clock,
                                           true_poses=rig.true_poses)
    for n, r in res["cameras"].items():
        assert r["error"]["axis_angle_err_deg"] < 0.2, (n, r["error"])
        assert r["error"]["axis_pos_err_mm"] < 1.0, (n, r["error"])
        assert len(r["angles_deg"]) >= 5
        c = latest_calibration(data, n)
        assert c.id == r["id"] and c.intrinsics == rig.true_intrinsics[n]
        assert c.path.with_name(f"{c.path.stem}.axis.png").read_bytes()[:4] == b"\x89PNG"
        # the stored pose at an encoder angle is the true camera seen from the turned plant
        p = c.pose_at(30.0)
        assert np.linalg.norm(p.center - rig.true_poses[n].compose_turntable(30.0).center) < 3.0


def test_scale_meets_the_bar(station_file, tmp_path):
    """Isolate the scale step: camera and turntable calibrations are the simulator's truth."""
    st = load_station(station_file)
    data = tmp_path / "data"
    with build_sim_rig(st, W, H, seed=12) as rig:
        for n, intr in rig.true_intrinsics.items():
            save_calibration(data, n, "camera", {"intrinsics": intr.to_dict()}, station=st.name)
            save_calibration(data, n, "turntable", {"turntable": {"pose_at_zero": rig.true_poses[n].to_dict()}},
                             station=st.name)
        rig.world.clear_board()

        def place(on: bool) -> None:
            rig.world.show_block = on

        fig = routines.check_scale(rig.turntable, rig.cameras, st, data, angles=list(range(0, 360, 30)),
                                   clock=rig.clock, place_block=place, true_size_mm=rig.block.size_mm)
        centre = rig.block.center_xz
    assert fig["error"]["scale_rel"] < 0.005, fig
    assert abs(fig["scale"] - 1.0) < 0.005
    assert np.allclose(fig["centre_xz_mm"], centre, atol=2.0)
    for n in rig.cameras:
        c = latest_calibration(data, n)
        assert c.data["kind"] == "scale" and c.data["turntable"] is not None and c.id == fig["ids"][n]
        assert c.path.with_name(f"{c.path.stem}.block.png").read_bytes()[:4] == b"\x89PNG"


class _NoBoard:
    """A technician who never puts the board in view."""

    def next_pose(self, hint=""):
        return True

    def capture(self, camera, timeout_s):
        return camera.grab(timeout_s)


def _camera_run(st, rig, technician, data, **kw):
    n = "front"
    return routines.calibrate_camera(rig.cameras[n], n, st, technician, data,
                                     nominal=nominal_for(st, n, W, H), expose=False,
                                     board=routines.BoardGeometry.from_config(st.calibration), **kw)


def test_bad_input_gets_a_clear_message_and_stores_nothing(station_file, tmp_path):
    st = load_station(station_file)
    data = tmp_path / "data"
    before = save_calibration(data, "front", "camera", {"intrinsics": {"width": W, "height": H, "fx": 1.0e3,
                              "fy": 1.0e3, "cx": 240.0, "cy": 172.0, "dist": [0, 0, 0, 0, 0]}})
    with build_sim_rig(st, W, H, seed=9, with_panel=True) as rig:
        with pytest.raises(BoardNotFound, match="no usable board in 3 frames.*11 x 8 inner corners"):
            _camera_run(st, rig, _NoBoard(), data, max_frames=3)
        # the config's board (5 x 4 squares) is not the one the technician holds (12 x 9)
        wrong = dataclasses.replace(st, calibration=dataclasses.replace(st.calibration, board_squares=(5, 4),
                                                                         board_square_mm=20.0))
        tech = SimTechnician(rig.world, rig.true_poses["front"], rig.true_intrinsics["front"], rig.board, 3,
                             np.random.default_rng(9))
        with pytest.raises(BoardNotFound, match="board_squares"):
            _camera_run(wrong, rig, tech, data, max_frames=3)
        # too few poses: the technician gives up after 5
        tech = SimTechnician(rig.world, rig.true_poses["front"], rig.true_intrinsics["front"], rig.board, 5,
                             np.random.default_rng(10), blur_every=0, repeat_every=0)
        with pytest.raises(NotEnoughPoses, match="more poses"):
            _camera_run(st, rig, tech, data, panel=rig.panel)
        # the front panel showed the coverage (through the real panel driver and protocol)
        deadline = time.monotonic() + 3.0
        while not rig.sim_panel.lcd_lines()[0].startswith("CAL 5/24") and time.monotonic() < deadline:
            time.sleep(0.01)
        lcd = rig.sim_panel.lcd_lines()
        assert lcd[0].startswith("CAL 5/24 cells"), lcd
        assert lcd[1].startswith("tilt L"), lcd
    good, bad = list_calibrations(data, "front")
    assert [c.id for c in good] == [before.id] and not bad
    assert sorted(p.name for p in (data / "calibration" / "front").iterdir()) == [before.path.name]


class _KnockedAt:
    """The simulated camera, knocked to `new_pose` once the table passes `angle` (a sim fault)."""

    def __init__(self, cam, world, angle: float, new_pose) -> None:
        self.cam, self.world, self.angle, self.new_pose = cam, world, angle, new_pose

    def __getattr__(self, name):
        return getattr(self.cam, name)

    def grab(self, timeout_s):
        if abs((self.world.angle_at(self.world.clock.now()) - self.angle + 180.0) % 360.0 - 180.0) < 1.0:
            self.cam.pose = self.new_pose
        return self.cam.grab(timeout_s)


def test_turntable_camera_knocked_mid_run_is_refused(station_file, tmp_path):
    from station.calibration.errors import CameraMoved
    from station.calibration.turntable_axis import rot
    from station.camera_model import Pose

    st = load_station(station_file)
    data = tmp_path / "data"
    with build_sim_rig(st, 640, 458, seed=11) as rig:
        cam = rig.cameras["front"]
        save_calibration(data, "front", "camera", {"intrinsics": rig.true_intrinsics["front"].to_dict()})
        before = latest_calibration(data, "front").id
        place_board_upright(rig, stand_mm=60.0)
        p = cam.pose
        knocked = _KnockedAt(cam, rig.world, 15.0, Pose(rot([0, 1, 0], 0.25) @ p.R, p.t + np.array([1.5, 0.0, 0.0])))
        # five angles with the knock in their middle: the closing check at 0 deg is what refuses
        # the run, the other angles only add frames to render
        with pytest.raises(CameraMoved, match="moved"):
            routines.calibrate_turntable(rig.turntable, {"front": knocked}, st, data,
                                         board=routines.BoardGeometry.from_config(st.calibration, stand_mm=60.0),
                                         angles=list(range(-30, 31, 15)), clock=rig.clock)
    assert latest_calibration(data, "front").id == before
