"""`station bench NAME`: the project's benchmarks, one module each.

A benchmark is a module with `register(subparsers)` that adds its own sub-command and
handler; list it in BENCHMARKS (one line) and it appears as `station bench NAME`.
Modules are imported only when the parser is built, so a heavy benchmark costs nothing
until asked for.
"""

from __future__ import annotations

import importlib

BENCHMARKS = {
    "render": "station.bench.render",
    "scan": "station.bench.scan",
    "process": "station.bench.process",
    "farm": "station.bench.farm",
    "traits": "station.bench.traits",
}


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks (figures as a table, --json to keep them)")
    bsub = p.add_subparsers(dest="benchmark", required=True, metavar="BENCHMARK")
    for module in BENCHMARKS.values():
        importlib.import_module(module).register(bsub)
