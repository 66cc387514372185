"""`station config check FILE...`: validate station files and profiles."""

from __future__ import annotations

import sys

from station.config import ConfigError, Profile, load_any


def register(sub) -> None:
    p = sub.add_parser("config", help="station files and species profiles")
    csub = p.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    check = csub.add_parser("check", help="validate station files / profiles; exit 1 if any is bad")
    check.add_argument("files", nargs="+", metavar="FILE")
    check.set_defaults(func=_check)


def _check(args) -> int:
    bad = 0
    for path in args.files:
        try:
            cfg = load_any(path)
        except ConfigError as e:
            bad += 1
            for line in e.problems:
                print(line, file=sys.stderr)
            continue
        kind = "profile" if isinstance(cfg, Profile) else "station"
        print(f"{path}: ok ({kind} {cfg.name!r})")
    return 1 if bad else 0
