"""`station sim`: serve the simulated devices on pty links or TCP ports until Ctrl-C.

It prints the URL of each device, the strings a person puts in a station file (the
daemon cannot tell a simulator from hardware except by these URLs). Each device is one
entry of DEVICES: a name and a function that starts it and returns what it serves.
`station sim` plays the devices' side (the turntable slave, the panel); the station
(or an integrator's client) opens the URLs. The panel's keys are pressed from outside
through the panel control port it prints (firmware_sim/panel_control.py), e.g.
`station sim panel tcp://127.0.0.1:PORT press start`.
"""

from __future__ import annotations

import argparse
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass

from station.clock import Clock, RealClock


@dataclass
class Served:
    name: str
    url: str
    config: str  # the station-file lines for it
    close: Callable[[], None]
    extra: tuple[tuple[str, str], ...] = ()  # further (name, url) it serves, e.g. the panel control


def _start_turntable(args, clock: Clock, port: int) -> Served:
    from firmware_sim.faults import ALWAYS
    from firmware_sim.turntable import SimTurntable

    sim = SimTurntable(clock, unit_id=args.unit)
    for name, value in args.fault or []:
        sim.faults.arm(name, times=ALWAYS, value=value)
    url = sim.serve("socket" if args.socket is not None else "pty", port=port, host=args.host)
    return Served("turntable", url, f"turntable: {{url: {url}, unit_id: {args.unit}}}", sim.close)


def _start_panel(args, clock: Clock, port: int) -> Served:
    from firmware_sim.panel import SimulatedPanel
    from firmware_sim.panel_control import PanelControlServer

    panel = SimulatedPanel(clock).start()
    closers: list[Callable[[], None]] = [panel.close]
    try:
        url = panel.url
        if args.socket is not None:
            from firmware_sim.tcp_bridge import PtyTcpBridge

            bridge = PtyTcpBridge(panel.url, args.host, port)
            closers.insert(0, bridge.close)
            url = bridge.url
        # the operator's hand, for clients outside this process: the port after the devices
        control = PanelControlServer(panel, args.host, args.socket + len(DEVICES) if args.socket else 0).start()
        closers.insert(0, control.close)
    except BaseException:
        for c in closers:
            c()
        raise

    def close() -> None:
        for c in closers:
            c()

    return Served("panel", url, f"panel: {{url: {url}}}", close, extra=(("panel control", control.url),))


# (name, start(args, clock, port) -> Served); with --socket PORT the i-th device gets PORT+i
DEVICES: tuple[tuple[str, Callable[..., Served]], ...] = (
    ("turntable", _start_turntable),
    ("panel", _start_panel),
)


def _fault_arg(text: str):
    """`--fault NAME[=VALUE]` -> (Fault, value); the simulator is loaded only when asked."""
    from firmware_sim.faults import ALWAYS, Fault, FaultMenu

    name, _, value = text.partition("=")
    try:
        fault = Fault(name.strip().lower())
    except ValueError:
        names = ", ".join(f.value for f in Fault)
        raise argparse.ArgumentTypeError(f"unknown fault {name!r} (one of: {names})") from None
    try:
        number = float(value) if value else 0.0
        FaultMenu().arm(fault, times=ALWAYS, value=number)  # the menu's own checks
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"fault {text!r}: {e}") from None
    return fault, number


def register(sub) -> None:
    p = sub.add_parser("sim", help="serve the simulated turntable and front panel for a station")
    p.add_argument("--socket", type=int, metavar="PORT", default=None,
                   help="listen on socket://HOST:PORT (PORT+1, ... for further devices; "
                        "0 picks free ports) instead of pseudo-terminals")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (with --socket)")
    p.add_argument("--unit", type=int, default=1, help="the turntable's Modbus unit id")
    p.add_argument("--fault", type=_fault_arg, action="append", metavar="NAME[=VALUE]",
                   help="keep a fault armed, e.g. late_reply=0.05, lose_steps=0.5, "
                        "drop_reply (repeatable)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds instead of waiting for Ctrl-C")
    p.set_defaults(func=_run)
    what = p.add_subparsers(dest="sim_command", metavar="WHAT",
                            help="without WHAT: serve the devices; or one of:")
    from station.commands.sim_seedling import register_seedling

    register_seedling(what)
    pp = what.add_parser("panel", help="press keys on a running `station sim`'s panel, read its LCD")
    pp.add_argument("url", help="the panel control URL `station sim` printed (tcp://HOST:PORT)")
    pp.add_argument("words", nargs="+", metavar="COMMAND",
                    help="press KEY | type DIGITS | lcd | keys | ignore-acks on|off | mute on|off | reboot | stats")
    pp.set_defaults(func=_panel)


def _panel(args) -> int:
    """One command to the simulated panel; prints its JSON answer."""
    import json

    from firmware_sim.panel_control import send

    try:
        answer = send(args.url, " ".join(args.words))
    except (OSError, ValueError) as e:
        print(f"station sim panel: {args.url}: {e}", file=sys.stderr)
        return 1
    print(json.dumps(answer))
    return 0 if answer.get("ok") else 1


def _stop_on_signals() -> threading.Event:
    """An event that SIGINT (Ctrl-C) and SIGTERM (a service manager) set.

    Why explicit handlers: a process started in the background by a shell without job
    control inherits SIGINT as ignored, and Python then raises no KeyboardInterrupt, so
    `station sim` would never stop on Ctrl-C from a test or a script."""
    import signal

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def _run(args) -> int:
    clock = RealClock()
    served: list[Served] = []
    stop = _stop_on_signals()  # before anything is served: a signal sent once it is must stop it
    try:
        for i, (name, start) in enumerate(DEVICES):
            port = args.socket + i if args.socket else 0
            try:
                served.append(start(args, clock, port))
            except OSError as e:
                where = f"port {port}" if args.socket is not None else "a pseudo-terminal"
                print(f"station sim: cannot serve the {name} on {where}: {e}", file=sys.stderr)
                return 1
        for s in served:
            print(f"{s.name}: {s.url}", flush=True)
        for s in served:
            for name, url in s.extra:
                print(f"{name}: {url}", flush=True)
        print("station file:", flush=True)
        for s in served:
            print(f"  {s.config}", flush=True)
        print("serving; Ctrl-C to stop", flush=True)
        stop.wait(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        for s in reversed(served):
            s.close()
    return 0
