"""`station scan`: one scan in the foreground, with a progress bar, then queued.

`--sim` starts the simulated station in this process (turntable slave, panel, seedling,
cameras) on a VirtualClock, so 72 views do not wait out real seconds of sway (the settle
logic still sees every frame at its simulated instant); `--real-time` uses the wall
clock. `--process` runs the worker's stages on the scan right away (in this process,
through the job queue, exactly as `station worker --once` would).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import time
from pathlib import Path

log = logging.getLogger("station.scan_cmd")

from station.config import DEFAULT_PROFILE, DEFAULT_STATION, PROFILES  # noqa: F401 - re-exported


def add_station_args(p: argparse.ArgumentParser, required: bool = False) -> None:
    p.add_argument("--station", type=Path, default=None if required else DEFAULT_STATION, required=required,
                   help="station file" + ("" if required else " (default: profiles/station-sim.yaml)"))
    p.add_argument("--profile", type=Path, default=None if required else DEFAULT_PROFILE, required=required,
                   help="species profile" + ("" if required else " (default: profiles/massoniana-1y.yaml)"))
    p.add_argument("--sim", action="store_true", help="start the simulated station in this process")
    p.add_argument("--seedling", type=Path, help="with --sim: the simulated seedling's spec (YAML)")
    p.add_argument("--seed", type=int, default=0, help="with --sim: population seed of the seedling (default 0)")
    p.add_argument("--real-time", action="store_true", help="with --sim: wall clock instead of simulated time")
    p.add_argument("--views", type=int, help="views per scan (default: the profile's)")
    p.add_argument("--settle-width", type=int, default=320,
                   help="settle frames at most this wide (binned / scaled; default 320 px)")
    p.add_argument("--no-render-processes", action="store_true",
                   help="with --sim: every camera renders in this process (default: each camera renders its "
                        "captures in a process of its own, side by side; the same images)")


def register(sub) -> None:
    p = sub.add_parser("scan", help="scan one plant in the foreground (then queue it)")
    add_station_args(p)
    p.add_argument("--out", type=Path, help="data directory (default: the station file's data_dir)")
    p.add_argument("--plant-id", default="P00001", help="the plant's label (default P00001)")
    p.add_argument("--resume", action="store_true", help="resume the interrupted scan in the data directory")
    p.add_argument("--process", action="store_true", help="run the processing stages on the finished scan")
    p.add_argument("--calibrate", action="store_true",
                   help="with --sim: if the data directory has no calibration yet, calibrate the simulated "
                        "station first (camera, turntable, scale by the simulated technician, ~2 min)")
    p.set_defaults(func=_scan)


class ProgressBar:
    """A carriage-return bar on stderr (silent when stderr is not a terminal and quiet)."""

    def __init__(self, stream=sys.stderr, width: int = 30) -> None:
        self.stream, self.width = stream, width
        self.t0 = time.perf_counter()

    def __call__(self, done: int, total: int, phase: str) -> None:
        n = int(self.width * done / max(total, 1))
        el = time.perf_counter() - self.t0
        self.stream.write(f"\r[{'#' * n}{'.' * (self.width - n)}] view {done}/{total} {phase:<9} {el:6.1f} s")
        self.stream.flush()

    def done(self) -> None:
        self.stream.write("\n")
        self.stream.flush()


def open_station(args, data_dir: Path | None, real_pause_s: float = 0.0):
    """(station config, profile, clock, devices, simulated station or None). `real_pause_s`:
    the simulated clock's real yield per sleep (a service loop that polls on a simulated
    clock must let the simulators' threads run)."""
    from station.clock import RealClock, VirtualClock
    from station.config import load_profile, load_station
    from station.hardware.factory import build_devices

    st = load_station(args.station)
    prof = load_profile(args.profile)
    if args.sim:
        from firmware_sim.station import SimulatedStation

        clock = RealClock() if args.real_time else VirtualClock(start=time.time(), real_pause_s=real_pause_s)
        sim = SimulatedStation(st, clock, seedling_spec=args.seedling, seed=args.seed, species=prof.species,
                               data_dir=data_dir)
        sst = sim.start()
        try:
            devices = sim.devices(frame_interval_s=prof.settle.camera_frame_interval_s(),
                                  parallel_exposures=not getattr(args, "no_render_processes", False))
        except BaseException:
            sim.close()
            raise
        return sst, prof, clock, devices, sim
    clock = RealClock()
    if data_dir is not None:
        import dataclasses
        st = dataclasses.replace(st, data_dir=data_dir)
    return st, prof, clock, build_devices(st, clock), None


def _scan(args) -> int:
    from station.config import ConfigError
    from station.daemon import Daemon
    from station.hardware.protocols import HardwareError
    from station.scan.folder import ScanWriteError, find_interrupted

    if not getattr(args, "verbose", False):
        # the progress bar says it; state changes stay in the scan's events.jsonl
        for name in ("station.machine", "station.daemon", "station.worker", "station.stages",
                     "station.calibration"):
            logging.getLogger(name).setLevel(logging.WARNING)
    try:
        if getattr(args, "calibrate", False):
            rc = _calibrate_if_needed(args)
            if rc:
                return rc
        st, prof, clock, devices, sim = open_station(args, args.out)
    except (ConfigError, HardwareError, ValueError, OSError) as e:
        print(f"station scan: {e}", file=sys.stderr)
        return 2
    data_dir = args.out or st.data_dir
    bar = ProgressBar()
    daemon = Daemon(st, prof, devices, clock, data_dir=data_dir, views=args.views, on_progress=bar,
                    settle_width=args.settle_width, resume_policy="ask")
    old = signal.signal(signal.SIGTERM, lambda s, f: daemon.terminate(s))
    t0 = time.perf_counter()
    try:
        daemon.start_up()
        if daemon.machine.state != "idle":
            print(f"station scan: {daemon.last_fault or daemon.machine.state}", file=sys.stderr)
            return 1
        if args.resume:
            todo = find_interrupted(Path(data_dir))
            if not todo:
                print(f"station scan: no interrupted scan in {data_dir}", file=sys.stderr)
                return 1
            outcome = daemon.resume(todo[0])
        else:
            outcome = daemon.scan(args.plant_id, args.views)
    except (ScanWriteError, ValueError) as e:
        bar.done()
        print(f"station scan: {e}", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, old)
        devices.close()
        if sim is not None:
            sim.close()
    bar.done()
    wall = time.perf_counter() - t0
    folder = outcome.folder
    recs = folder.manifest()
    settle = [r.get("settle_time_s") or 0.0 for r in recs]
    warn = sum(1 for r in recs if r.get("settle_warning"))
    print(f"{folder.path}: {outcome.status} ({len(recs)} images, {len({r['view'] for r in recs})} views"
          f"{', ' + outcome.message if outcome.message else ''})")
    print(f"wall {wall:.1f} s; settle mean {sum(settle) / max(len(settle), 1):.2f} s per view "
          f"(simulated clock)" if sim is not None and not args.real_time else f"wall {wall:.1f} s")
    if warn:
        print(f"{warn} image(s) captured after a settle warning (see manifest settle_warning)")
    if outcome.job_id is not None:
        print(f"queued as job {outcome.job_id}")
    if args.process and outcome.status == "complete":
        from station.worker import run_worker

        run_worker(Path(data_dir), "scan-cli", once=True)
        _print_outputs(folder.path)
    return 0 if outcome.status == "complete" else 1


def _calibrate_if_needed(args) -> int:
    """`--calibrate`: the simulated technician's session when a camera lacks a calibration."""
    from station.calibration.errors import CalibrationError
    from station.commands.sim_calibration import calibrate_sim_station, needs_calibration
    from station.config import load_station

    if not args.sim:
        print("station scan: --calibrate needs --sim (a real station is calibrated by a technician: "
              "station calibrate camera|turntable|scale)", file=sys.stderr)
        return 2
    st = load_station(args.station)
    data_dir = Path(args.out or st.data_dir)
    todo = needs_calibration(data_dir, st)
    if not todo:
        print(f"calibration: {data_dir / 'calibration'} has every camera's calibration; not calibrating again")
        return 0
    print(f"calibration: {', '.join(todo)} not calibrated in {data_dir}: the simulated technician calibrates "
          f"the station (camera, turntable, scale)", flush=True)
    t0 = time.perf_counter()
    try:
        fig = calibrate_sim_station(st, data_dir, show=lambda m: print(f"  {m}", flush=True))
    except CalibrationError as e:
        print(f"station scan: calibration refused (routines that passed before it are stored): {e}",
              file=sys.stderr)
        return 1
    for n, c in fig["camera"]["cameras"].items():
        tt = fig["turntable"]["cameras"][n]
        print(f"  {n}: RMS {c['rms_px']:.3f} px, axis RMS {tt['rms_px']:.3f} px -> {c['id']} ... {tt['id']}")
    print(f"  scale {fig['scale']['scale']:.5f} ({fig['scale']['scale_error_rel'] * 100:+.3f} %); "
          f"calibrated in {time.perf_counter() - t0:.0f} s", flush=True)
    return 0


def _print_outputs(scan: Path) -> None:
    """Where the processing results are: what the stages wrote (files, and folders such as a model)."""
    stages = scan / "stages"
    entries = sorted(p for p in stages.iterdir() if not p.name.startswith(".")) if stages.is_dir() else []
    if not entries:
        print("processed: nothing written")
        return
    print(f"processed: outputs in {stages}/")
    for p in entries:
        print(f"  {p}{'/' if p.is_dir() else ''}")
    _print_results(stages)


def _print_results(stages: Path) -> None:
    """The numbers a grower looks at first: the traits and the grade, or why there are none."""
    import json

    for rec in ("reconstruction", "segment", "traits"):
        try:
            doc = json.loads((stages / f"{rec}.json").read_text())
        except (OSError, ValueError):
            continue
        if doc.get("status") == "failed":
            print(f"{rec}: failed: {doc.get('error')}")
    try:
        t = json.loads((stages / "traits.json").read_text())
    except (OSError, ValueError):
        return
    if t.get("status") == "failed":
        return
    keys = ("plant_height_mm", "ground_diameter_mm", "stem_length_mm", "height_diameter_ratio", "leaf_area_mm2")
    shown = [f"{k} {t[k]:.4g}" for k in keys if isinstance(t.get(k), (int, float))]
    print("traits: " + (", ".join(shown) if shown else "none measured"))
    for m in t.get("messages") or []:
        print(f"  {m}")
    grade = t.get("grade") or {}
    if grade.get("text"):
        print(f"grade: {grade['text']}")
