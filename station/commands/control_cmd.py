"""`station ack`, `station stop`, `station estop`: the panel's commands from a shell.

They go to the running daemon over its owner-only Unix socket, the same way `station
status` asks; the daemon applies them exactly as if the key had been pressed (a command
not allowed in its current state is refused there, and shown on the panel).
"""

from __future__ import annotations

import sys
from pathlib import Path

HELP = {
    "ack": "acknowledge a fault (the daemon re-homes and returns to idle)",
    "stop": "stop the running scan (the motor decelerates; the scan is closed as incomplete)",
    "estop": "emergency stop: cut the motor at once, lights off",
}


def register(sub) -> None:
    for name, text in HELP.items():
        p = sub.add_parser(name, help=text)
        p.add_argument("--socket", type=Path, default=None, help="the daemon's socket (as for station status)")
        p.add_argument("--data-dir", type=Path, default=None)
        p.set_defaults(func=_send, action=name)


def _send(args) -> int:
    from station.control import ControlError, DaemonNotRunning, default_socket_path, request
    from station.registry import default_data_dir

    sock = args.socket or default_socket_path(args.data_dir or default_data_dir())
    try:
        reply = request(sock, args.action)
    except DaemonNotRunning as e:
        print(f"station {args.action}: {e}", file=sys.stderr)
        return 3
    except ControlError as e:
        print(f"station {args.action}: {e}", file=sys.stderr)
        return 1
    if not reply.get("ok"):
        print(f"station {args.action}: {reply.get('error')}", file=sys.stderr)
        return 1
    print(f"{args.action}: sent; the daemon applies it if its state allows (see station status)")
    return 0
