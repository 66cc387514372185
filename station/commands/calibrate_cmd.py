"""`station calibrate camera|turntable|scale`: the technician's calibration routines.

With `--sim` the routines run unattended in the firmware simulator (the simulated
technician moves the board, the simulated cameras render it through the configured
distortion) and record the simulator's truth and each estimate's error; `--out PATH`
writes the figures as JSON. Without `--sim` they drive the box in the station file.
With `--images DIR` or `--corners FILE` (camera and turntable) they calibrate one
camera (`--camera NAME`) from image files or from detections made elsewhere, through the
same checks, store and report; `--out PATH` then gets a copy of the calibration file.
Every error reaches the technician as one line saying what to do.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from station.bench.report import emit
from station.calibration.corners import CornersFileError
from station.calibration.errors import CalibrationError
from station.calibration.store import CalibrationFileError
from station.config import ConfigError, load_station
from station.hardware.protocols import CameraError, HardwareError, TurntableError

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
        q.add_argument("--out", help="also write the figures as JSON here (with --images/--corners: a copy "
                                     "of the calibration file written)")
        q.add_argument("--width", type=int, help="sim: bin the sensors to this width (with --height)")
        q.add_argument("--height", type=int)
        q.add_argument("--seed", type=int, default=0, help="sim: seed of the board poses, block placement and "
                       "noise (the true cameras come from the station file's sim.seed)")
        q.add_argument("--board-margin-mm", type=float, help="white margin around the squares (default: one square)")
        q.add_argument("--stand-mm", type=float, default=60.0 if what == "turntable" else 0.0,
                       help="turntable: height of the board's lower edge above the platter")
        if what in ("camera", "turntable"):
            src = q.add_mutually_exclusive_group()
            src.add_argument("--images", metavar="DIR", help="calibrate from the image files in DIR"
                             + (" (encoder angle = last number of each file name, or --angles-csv)"
                                if what == "turntable" else ""))
            src.add_argument("--corners", metavar="FILE", help="calibrate from detections made elsewhere "
                             "(docs/calibration-format.md, 'Corners file')")
        if what == "turntable":
            q.add_argument("--camera", help="with --images/--corners: the camera that saw them")
            q.add_argument("--intrinsics", metavar="FILE", help="with --images/--corners: a calibration file "
                           "with the camera's intrinsics (default: its latest calibration)")
            q.add_argument("--angles-csv", metavar="FILE", help="with --images: file,angle_deg lines")
        if what == "camera":
            q.add_argument("--camera", help="only this camera (default: all, one after another)")
            q.add_argument("--poses", type=int, default=30, help="sim: poses the technician offers")
            q.add_argument("--max-frames", type=int, default=120)
        if what in ("turntable", "scale"):
            q.add_argument("--angles", default="-75:75:15" if what == "turntable" else "0:330:30",
                           help="table angles (deg from encoder zero) START:STOP:STEP or a,b,c")
        q.set_defaults(func=_run, what=what)


class _UsageError(Exception):
    """A command line that cannot work; the message says what to give instead."""


def _run(args) -> int:
    what = f"station calibrate {args.what}"
    try:
        st = load_station(args.station)
    except ConfigError as e:
        for line in getattr(e, "problems", [str(e)]):
            print(line, file=sys.stderr)
        return 2
    data_dir = Path(args.data_dir) if args.data_dir else Path(st.data_dir)
    from_files = bool(getattr(args, "images", None) or getattr(args, "corners", None))
    try:
        if from_files:
            figures = _run_files(args, st, data_dir)
        elif args.sim:
            figures = _run_sim(args, st, data_dir)
        else:
            figures = _run_real(args, st, data_dir)
    except CalibrationError as e:
        print(f"calibration refused, nothing stored: {e}", file=sys.stderr)
        return 1
    except (CornersFileError, CalibrationFileError) as e:
        print(f"{what}: {e}; nothing stored", file=sys.stderr)
        return 2
    except _UsageError as e:
        print(f"{what}: {e}", file=sys.stderr)
        return 2
    except HardwareError as e:
        if isinstance(e, TurntableError):
            todo = (f"check turntable.url and unit_id in {args.station}, the cable and that the controller is "
                    f"powered")
        elif isinstance(e, CameraError):
            todo = (f"check the camera's cti and device in {args.station} (`station cameras` lists what the "
                    f"producer sees) and that the camera is connected and powered")
        else:
            todo = f"check the hardware named in {args.station}"
        print(f"{what}: {_one_line(e)}: {todo}; nothing stored", file=sys.stderr)
        return 3
    except OSError as e:
        print(f"{what}: {e.filename or ''}: {e.strerror or e}; nothing stored", file=sys.stderr)
        return 2
    if from_files and args.out:
        _copy_calibration(figures, args.out)
        print(_summary_line(args.what, figures))
        return 0
    emit(f"{what}{' --sim' if args.sim else ''}", figures, args.out)
    return 0


def _one_line(e: Exception) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def _summary_line(what: str, figures: dict) -> str:
    out = []
    for n, f in figures["cameras"].items():
        if what == "camera":
            out.append(f"camera {n}: model {f['model']}, fx {f['fx']:.1f} fy {f['fy']:.1f} cx {f['cx']:.1f} "
                       f"cy {f['cy']:.1f}, RMS {f['rms_px']:.3f} px, {f['images']} views, dropped "
                       f"{sorted(f['outliers']) or 'none'}; stored {f['id']}")
        else:
            out.append(f"camera {n}: axis RMS {f['rms_px']:.3f} px over {len(f['angles_deg'])} views, dropped "
                       f"{sorted(f['dropped_views']) or 'none'}; stored {f['id']}")
    return "\n".join(out)


def _copy_calibration(figures: dict, out: str) -> None:
    """--out with files: the calibration file just stored (one camera), written atomically."""
    from station.atomic import write_bytes_atomic

    (f,) = figures["cameras"].values()
    write_bytes_atomic(Path(out), Path(f["path"]).read_bytes())


def _run_files(args, st, data_dir: Path) -> dict:
    """Calibrate one camera from image files or a corners file."""
    from station.calibration import routines
    from station.calibration.corners import angle_from_name, detect_in_files, load_corners_file
    from station.calibration.routines import BoardGeometry
    from station.calibration.store import load_calibration

    if not args.camera:
        raise _UsageError("--images/--corners calibrate one camera: give --camera NAME (one of "
                          f"{', '.join(c.name for c in st.cameras)})")
    try:
        st.camera(args.camera)
    except (KeyError, ValueError):
        raise _UsageError(f"--camera: no camera {args.camera!r} in {args.station} (cameras: "
                          f"{', '.join(c.name for c in st.cameras)})") from None
    n = args.camera
    turntable = args.what == "turntable"
    if args.corners:
        doc = load_corners_file(args.corners, need_angles=turntable)
        pattern, sq, size, dets = doc["pattern"], doc["square_mm"], doc["image_size"], doc["detections"]
        board = BoardGeometry((pattern[0] + 1, pattern[1] + 1), sq,
                              sq if args.board_margin_mm is None else args.board_margin_mm, stand_mm=args.stand_mm)
        rejected, shown, source = [], {}, f"corners file {Path(args.corners).name}"
        angles = doc["angles"]
    else:
        board = _board(args, st)
        dets, rejected, shown = detect_in_files(args.images, board.pattern)
        if not dets:
            raise CornersFileError(f"{args.images}: no {board.pattern[0]} x {board.pattern[1]} board in any image "
                                   f"({'; '.join(rejected[:3])}): check calibration.board_squares")
        size = dets[0].image_size
        source = f"images in {Path(args.images).name}"
        angles = _angles_of(args, dets, angle_from_name) if turntable else {}
    nominal = st.camera(n).nominal_intrinsics()
    if (nominal.width, nominal.height) != tuple(size):  # a binned or resized sensor
        nominal = nominal.scaled(*size)
    if not turntable:
        return {"cameras": {n: routines.solve_and_store_camera(
            n, st, data_dir, dets, nominal=nominal, board=board, min_images=st.calibration.min_images,
            frames=len(dets) + len(rejected), rejected=rejected, images=shown, source=source)}}
    if args.intrinsics:
        intr = load_calibration(args.intrinsics).intrinsics
        if intr is None:
            raise CalibrationFileError(f"{args.intrinsics}: intrinsics: missing: calibrate the camera first")
    else:
        intr = routines.latest_intrinsics(data_dir, [n])[n]
    if (intr.width, intr.height) != tuple(size):
        raise _UsageError(f"the intrinsics are for {intr.width}x{intr.height} images, the views are "
                          f"{size[0]}x{size[1]}: calibrate the camera at this resolution first")
    views = {n: [(angles[d.source], d.corners) for d in dets]}
    images = {n: {angles[k]: v for k, v in shown.items() if k in angles}} if shown else None
    return routines.fit_and_store_turntable(st, data_dir, views, images, board=board, intrinsics={n: intr},
                                            source=source, n_angles=len(dets))


def _angles_of(args, dets, angle_from_name) -> dict[str, float]:
    if args.angles_csv:
        import csv

        table = {}
        with open(args.angles_csv, newline="", encoding="utf-8") as fh:
            for k, row in enumerate(csv.reader(fh), 1):
                if not row or row[0].strip().lower() in ("file", "#") or row[0].startswith("#"):
                    continue
                try:
                    table[row[0].strip()] = float(row[1])
                except (IndexError, ValueError):
                    raise CornersFileError(f"{args.angles_csv}:{k}: expected 'file,angle_deg', got "
                                           f"{','.join(row)!r}") from None
        missing = [d.source for d in dets if d.source not in table]
        if missing:
            raise CornersFileError(f"{args.angles_csv}: no angle for {', '.join(missing[:5])}")
        return {d.source: table[d.source] for d in dets}
    out = {}
    for d in dets:
        a = angle_from_name(d.source)
        if a is None:
            raise CornersFileError(f"{args.images}/{d.source}: no encoder angle in the file name: name the files "
                                   f"by angle (e.g. side_042.png) or give --angles-csv")
        out[d.source] = a
    return out


def _board(args, st):
    from station.calibration.routines import BoardGeometry

    return BoardGeometry.from_config(st.calibration, margin_mm=args.board_margin_mm, stand_mm=args.stand_mm)


def _run_sim(args, st, data_dir: Path) -> dict:
    from station.calibration import routines
    from firmware_sim.calibration_rig import build_sim_rig, nominal_for, place_board_upright
    from firmware_sim.technician import SimTechnician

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
