"""`station calibrate camera|turntable|scale`: the technician's calibration routines.

With `--sim` the routines run unattended in the firmware simulator (the simulated
technician moves the board, the simulated cameras render it through the configured
distortion) and record the simulator's truth and each estimate's error; `--out PATH`
writes the figures as JSON. Without `--sim` they drive the box in the station file.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from station.bench.report import emit
from station.calibration.errors import CalibrationError
from station.config import ConfigError, load_station

DEFAULT_STATION = os.environ.get("STATION_CONFIG", "profiles/station-sim.yaml")


def _angles(text: str) -> list[float]:
    try:
        if ":" in text:
            a, b, c = (float(x) for x in text.split(":"))
            return [float(x) for x in np.arange(a, b + 1e-9, c)]
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise SystemExit(f"--angles: expected START:STOP:STEP or a,b,c, got {text!r}") from None


def register(sub) -> None:
    p = sub.add_parser("calibrate", help="calibrate cameras, the turntable axis, the metric scale")
    csub = p.add_subparsers(dest="calibrate_what", required=True, metavar="WHAT")
    for what, helptext in (("camera", "intrinsics + distortion by a guided chessboard capture"),
                           ("turntable", "turntable axis and every camera's pose, board on the platter"),
                           ("scale", "measure the calibration block: scale factor / scale error")):
        q = csub.add_parser(what, help=helptext)
        q.add_argument("--station", default=DEFAULT_STATION, help=f"station file (default {DEFAULT_STATION})")
        q.add_argument("--data-dir", help="override the station file's data_dir")
        q.add_argument("--sim", action="store_true", help="run unattended in the simulator")
        q.add_argument("--out", help="also write the figures as JSON here")
        q.add_argument("--width", type=int, help="sim: bin the sensors to this width (with --height)")
        q.add_argument("--height", type=int)
        q.add_argument("--seed", type=int, default=0, help="sim: seed of the board poses, block placement and "
                       "noise (the true cameras come from the station file's sim_seed)")
        q.add_argument("--board-margin-mm", type=float, help="white margin around the squares (default: one square)")
        q.add_argument("--stand-mm", type=float, default=60.0 if what == "turntable" else 0.0,
                       help="turntable: height of the board's lower edge above the platter")
        if what == "camera":
            q.add_argument("--camera", help="only this camera (default: all, one after another)")
            q.add_argument("--poses", type=int, default=30, help="sim: poses the technician offers")
            q.add_argument("--max-frames", type=int, default=120)
        if what in ("turntable", "scale"):
            q.add_argument("--angles", default="-75:75:15" if what == "turntable" else "0:330:30",
                           help="table angles (deg from encoder zero) START:STOP:STEP or a,b,c")
        q.set_defaults(func=_run, what=what)


def _run(args) -> int:
    try:
        st = load_station(args.station)
    except ConfigError as e:
        for line in getattr(e, "problems", [str(e)]):
            print(line, file=sys.stderr)
        return 2
    data_dir = Path(args.data_dir) if args.data_dir else Path(st.data_dir)
    try:
        if args.sim:
            figures = _run_sim(args, st, data_dir)
        else:
            figures = _run_real(args, st, data_dir)
    except CalibrationError as e:
        print(f"calibration refused, nothing stored: {e}", file=sys.stderr)
        return 1
    emit(f"station calibrate {args.what}{' --sim' if args.sim else ''}", figures, args.out)
    return 0


def _board(args, st):
    from station.calibration.routines import BoardGeometry

    return BoardGeometry.from_config(st.calibration, margin_mm=args.board_margin_mm, stand_mm=args.stand_mm)


def _run_sim(args, st, data_dir: Path) -> dict:
    from station.calibration import routines
    from station.calibration.sim_rig import build_sim_rig, nominal_for, place_board_upright
    from station.calibration.sim_technician import SimTechnician

    w, h = (args.width, args.height) if args.width and args.height else (None, None)
    board = _board(args, st)
    rig = build_sim_rig(st, w, h, seed=args.seed, board_margin_mm=board.margin_mm,
                        with_panel=args.what == "camera")
    try:
        if args.what == "camera":
            names = [args.camera] if args.camera else [c.name for c in st.cameras]
            out = {}
            for k, n in enumerate(names):
                if n not in rig.cameras:
                    raise SystemExit(f"--camera: no camera {n!r} in {args.station}")
                true = rig.true_intrinsics[n]
                tech = SimTechnician(rig.world, rig.true_poses[n], true, rig.board, args.poses,
                                     np.random.default_rng(1000 + 17 * args.seed + k))
                nominal = nominal_for(st, n, true.width, true.height)
                out[n] = routines.calibrate_camera(rig.cameras[n], n, st, tech, data_dir, nominal=nominal,
                                                   board=board, max_frames=args.max_frames,
                                                   show=lambda s: print(s, flush=True),
                                                   panel=rig.panel, true_intrinsics=true)
                rig.world.clear_board()
            return {"cameras": out}
        if args.what == "turntable":
            place_board_upright(rig, stand_mm=board.stand_mm)
            return routines.calibrate_turntable(rig.turntable, rig.cameras, st, data_dir, board=board,
                                                angles=_angles(args.angles), clock=rig.clock,
                                                true_poses=rig.true_poses)
        rig.world.clear_board()

        def place(on: bool) -> None:
            rig.world.show_block = on

        return routines.check_scale(rig.turntable, rig.cameras, st, data_dir, angles=_angles(args.angles),
                                    clock=rig.clock, place_block=place, true_size_mm=rig.block.size_mm)
    finally:
        rig.close()


def _run_real(args, st, data_dir: Path) -> dict:
    from station.calibration import routines
    from station.calibration.guided import ConsoleTechnician
    from station.clock import RealClock
    from station.hardware.genicam_camera import GenICamCamera
    from station.hardware.turntable import ModbusTurntable

    clock = RealClock()
    board = _board(args, st)
    names = [args.camera] if getattr(args, "camera", None) else [c.name for c in st.cameras]
    cams = {}
    for n in names:
        c = st.camera(n)
        if c.driver != "genicam":
            raise SystemExit(f"camera {n}: driver {c.driver!r} has no hardware here; use --sim")
        cams[n] = GenICamCamera(n, str(c.cti), c.device if c.device is not None else 0, clock)
        cams[n].open()
    try:
        if args.what == "camera":
            out = {}
            for n, cam in cams.items():
                nominal = st.camera(n).nominal_intrinsics()
                out[n] = routines.calibrate_camera(cam, n, st, ConsoleTechnician(), data_dir, nominal=nominal,
                                                   board=board, max_frames=args.max_frames,
                                                   show=lambda s: print(s, flush=True))
            return {"cameras": out}
        tt = st.turntable
        table = ModbusTurntable(tt.url, tt.unit_id, baudrate=tt.baudrate, timeout_s=tt.timeout_s,
                                retries=tt.retries, poll_interval_s=tt.poll_interval_s,
                                arrival_tolerance_deg=tt.arrival_tolerance_deg,
                                move_timeout_s=tt.move_timeout_s, clock=clock)
        try:
            if args.what == "turntable":
                input("stand the board on the platter, x edge along the index mark, facing the cameras; Enter: ")
                return routines.calibrate_turntable(table, cams, st, data_dir, board=board,
                                                    angles=_angles(args.angles), clock=clock)

            def place(on: bool) -> None:
                input("put the calibration block on the platter; Enter: " if on
                      else "take the block off (leave the platter empty); Enter: ")

            return routines.check_scale(table, cams, st, data_dir, angles=_angles(args.angles), clock=clock,
                                        place_block=place)
        finally:
            table.close()
    finally:
        for cam in cams.values():
            cam.close()
