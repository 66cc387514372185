"""The simulated technician's whole session: camera, turntable and scale, one after another.

Why: a demo station that has never been calibrated scans with nominal cameras, so its
scan says nothing about the reconstruction the station exists for. `station scan --sim
--calibrate` runs this first when the data dir has no calibration yet; it drives the same
routines as `station calibrate camera|turntable|scale --sim`, in one simulated box whose
true cameras are the ones the scan renders with (firmware_sim.station.true_cameras).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np


def needs_calibration(data_dir, station) -> list[str]:
    """Cameras of `station` without a complete calibration (intrinsics and axis) in `data_dir`."""
    from station.calibration.store import latest_calibration

    out = []
    for cc in station.cameras:
        c = latest_calibration(data_dir, cc.name)
        if c is None or c.intrinsics is None or c.pose_at_zero is None:
            out.append(cc.name)
    return out


def calibrate_sim_station(station, data_dir: Path, *, size: tuple[int, int] | None = None,
                          turntable_size: tuple[int, int] | None = None, seed: int = 0, poses: int = 30,
                          max_frames: int = 120, stand_mm: float = 60.0,
                          turntable_angles=tuple(range(-75, 76, 15)), scale_angles=tuple(range(0, 331, 30)),
                          supersample: int = 3, camera_supersample: int | None = None, scale: bool = True,
                          show: Callable[[str], None] | None = None) -> dict:
    """Calibrate every camera, the turntable and (with `scale`) the scale of the simulated
    `station` into `data_dir`, as a technician would with `station calibrate ... --sim`.
    `size` bins the sensors for the camera routine, `turntable_size` (default `size`) for
    the turntable and scale routines, whose frames then use the stored intrinsics scaled to
    them (tests use small frames); `camera_supersample` (default `supersample`) renders the
    camera routine's frames cheaper. Returns the routines' figures (with the sim errors).
    Raises CalibrationError when a routine refuses its result."""
    from station.calibration import routines
    from firmware_sim.calibration_rig import build_sim_rig, nominal_for, place_board_upright
    from firmware_sim.technician import SimTechnician
    from station.calibration.store import latest_calibration

    if scale and turntable_size is not None and turntable_size != size:
        raise ValueError("calibrate_sim_station: the scale check needs the camera routine's frame size")
    flat = routines.BoardGeometry.from_config(station.calibration)
    upright = routines.BoardGeometry.from_config(station.calibration, stand_mm=stand_mm)
    say = show or (lambda s: None)
    figures: dict = {}

    def rig_at(sz, ss):
        w, h = sz if sz is not None else (None, None)
        return build_sim_rig(station, w, h, seed=seed, supersample=ss, board_margin_mm=flat.margin_mm)

    with rig_at(size, camera_supersample or supersample) as rig:
        cams = {}
        for k, cc in enumerate(station.cameras):
            n = cc.name
            true = rig.true_intrinsics[n]
            say(f"calibrating camera {n} (simulated technician, {poses} board poses)")
            tech = SimTechnician(rig.world, rig.true_poses[n], true, rig.board, poses,
                                 np.random.default_rng(1000 + 17 * seed + k))
            cams[n] = routines.calibrate_camera(rig.cameras[n], n, station, tech, data_dir,
                                                nominal=nominal_for(station, n, true.width, true.height),
                                                board=flat, max_frames=max_frames, true_intrinsics=true)
            rig.world.clear_board()
        figures["camera"] = {"cameras": cams}
    with rig_at(turntable_size or size, supersample) as rig:
        intr = {}
        for n, true in rig.true_intrinsics.items():
            got = latest_calibration(data_dir, n).intrinsics
            intr[n] = got if (got.width, got.height) == (true.width, true.height) else got.scaled(true.width,
                                                                                                    true.height)
        say(f"calibrating the turntable axis ({len(turntable_angles)} table angles)")
        place_board_upright(rig, stand_mm=stand_mm)
        figures["turntable"] = routines.calibrate_turntable(rig.turntable, rig.cameras, station, data_dir,
                                                            board=upright, angles=list(map(float, turntable_angles)),
                                                            clock=rig.clock, intrinsics=intr,
                                                            true_poses=rig.true_poses)
        rig.world.clear_board()
        if scale:
            say(f"checking the scale with the calibration block ({len(scale_angles)} table angles)")

            def place(on: bool) -> None:
                rig.world.show_block = on

            figures["scale"] = routines.check_scale(rig.turntable, rig.cameras, station, data_dir,
                                                    angles=list(map(float, scale_angles)), clock=rig.clock,
                                                    place_block=place, true_size_mm=rig.block.size_mm)
    return figures
