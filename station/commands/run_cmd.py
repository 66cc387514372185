"""`station run`: the daemon (systemd's station.service).

Owns the hardware, runs the state machine and the panel, serves its status on a Unix
socket (owner-only), talks to systemd through NOTIFY_SOCKET (READY, STATUS, WATCHDOG).
SIGTERM finishes the current view, leaves the scan resumable and exits 0.
"""

from __future__ import annotations

import signal
import sys
from pathlib import Path

from station.commands.scan_cmd import add_station_args, open_station


def register(sub) -> None:
    p = sub.add_parser("run", help="the scan daemon (station.service)")
    add_station_args(p, required=True)
    p.add_argument("--data-dir", type=Path, help="data directory (default: the station file's data_dir)")
    p.add_argument("--socket", type=Path, help="status socket (default: $STATION_SOCKET, /run/station, <data-dir>)")
    p.add_argument("--resume-policy", choices=("ask", "resume", "close"), default="ask",
                   help="interrupted scans found at start-up: offer on the panel (default), "
                        "resume automatically, or close as incomplete")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from station.config import ConfigError
    from station.control import StatusServer, default_socket_path
    from station.daemon import Daemon
    from station.hardware.protocols import HardwareError

    try:
        st, prof, clock, devices, sim = open_station(args, args.data_dir, real_pause_s=0.002)
    except (ConfigError, HardwareError, ValueError, OSError) as e:
        print(f"station run: {e}", file=sys.stderr)
        return 2
    data_dir = Path(args.data_dir or st.data_dir)
    daemon = Daemon(st, prof, devices, clock, data_dir=data_dir, views=args.views,
                    resume_policy=args.resume_policy, settle_width=args.settle_width)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda s, f: daemon.terminate(s))
    server = StatusServer(args.socket or default_socket_path(data_dir), daemon.status,
                          actions=daemon.control_actions())
    try:
        data_dir.mkdir(parents=True, exist_ok=True)
        server.start()
        return daemon.run()
    finally:
        server.stop()
        devices.close()
        if sim is not None:
            sim.close()
