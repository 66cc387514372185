"""`station cameras`: what a GenTL producer offers, to fill in a station file's cameras.

A technician setting up a box runs it with the vendor's .cti (or, with no argument, the
producer that the genicam wheel ships) and copies a serial number into `device:`. With
`--station FILE` it also says, for each genicam camera of the file, which device its
selector finds.
"""

from __future__ import annotations

import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("cameras", help="list the devices of a GenTL producer (.cti)")
    p.add_argument("cti", nargs="?", help="GenTL producer file (default: the genicam wheel's viky.cti)")
    p.add_argument("--station", type=Path, help="also resolve this station file's genicam cameras")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from station.config import ConfigError, load_station
    from station.hardware.factory import camera_selector
    from station.hardware.genicam_camera import genicam_producer_path, list_devices, resolve_device
    from station.hardware.protocols import CameraError

    try:
        producers = [args.cti or genicam_producer_path()]
        station = load_station(args.station) if args.station else None
        if station is not None:
            producers += [str(c.cti) for c in station.cameras if c.driver == "genicam"]
        bad = 0
        for cti in dict.fromkeys(producers):
            print(f"{cti}:")
            devices = list_devices(cti)
            if not devices:
                print("  (no devices)")
            for d in devices:
                print(f"  [{d['index']}] serial {d['serial_number']}  model {d['model']}  "
                      f"vendor {d['vendor']}  access {d['access_status']}")
            for cam in station.cameras if station is not None else ():
                if cam.driver == "genicam" and str(cam.cti) == cti:
                    try:
                        print(f"  camera {cam.name!r} (device {cam.device!r}): "
                              f"device [{resolve_device(cti, camera_selector(cam), f'camera {cam.name!r}')}]")
                    except CameraError as e:
                        bad += 1
                        print(f"  {e}")
    except (ConfigError, CameraError, OSError) as e:
        print(f"station cameras: {e}", file=sys.stderr)
        return 2
    return 1 if bad else 0
