"""`station train SUB`: training commands (the organ-segmentation data and model).

A group of sub-commands, one register function each in SUBCOMMANDS (one line each, so
that the data generator and the training sit side by side); heavy modules are imported
only when a command runs, never when the parser is built.
"""

from __future__ import annotations

from station.commands.train_data_cmd import register_data

SUBCOMMANDS = {
    "data": register_data,
}


def register(sub) -> None:
    p = sub.add_parser("train", help="training commands (the train extra: torch)")
    tsub = p.add_subparsers(dest="train_command", required=True, metavar="SUB")
    for reg in SUBCOMMANDS.values():
        reg(tsub)
