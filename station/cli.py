"""`station` command line: one sub-command module per concern.

Each module in COMMAND_MODULES exposes `register(subparsers)`, which adds its parser and
sets `func(args) -> int` as the handler. Library code raises; only this entry point turns
errors into messages and exit codes.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

COMMAND_MODULES = (
    "station.commands.config_cmd",
    "station.commands.sim_cmd",
    "station.commands.worker_cmd",
    "station.commands.handover_cmd",
    "station.commands.process_cmd",
    "station.commands.analyze_cmd",
    "station.commands.status_cmd",
    "station.commands.bench_cmd",
    "station.commands.calibrate_cmd",
    "station.commands.scan_cmd",
    "station.commands.run_cmd",
    "station.commands.control_cmd",
    "station.commands.cameras_cmd",
    "station.commands.train_cmd",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="station", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
