"""The product does not import the simulator: nothing under station/ except
station/commands/ (the `--sim` wiring) loads firmware_sim when it is imported.

Why a test: `station/` must read as what ships to a real station, and the rule is easy
to break with one import. Modules are found by walking the folder, so a module added
later is covered without editing this file. Two checks: the static import graph (each
module's import-time statements, followed transitively, says which chain reaches the
simulator) and the interpreter itself (import every such module, look at sys.modules).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PRODUCT = "station"
EXEMPT = "station.commands"  # the --sim wiring may import the simulator
SIMULATOR = "firmware_sim"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def product_modules() -> dict[str, Path]:
    """Every module of the station package (found by walking, so new ones count too)."""
    return {_module_name(p): p for p in sorted((ROOT / PRODUCT).rglob("*.py"))}


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _import_time_statements(body: list[ast.stmt]):
    """Statements run when the module is imported: not function bodies, not
    `if TYPE_CHECKING:` blocks; class bodies, if/try/with blocks at top level are."""
    for node in body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            yield from _import_time_statements(node.orelse)
            continue
        yield node
        for field in ("body", "orelse", "finalbody"):
            sub = getattr(node, field, None)
            if isinstance(sub, list) and sub and isinstance(sub[0], ast.stmt):
                yield from _import_time_statements(sub)
        for handler in getattr(node, "handlers", []) or []:
            yield from _import_time_statements(handler.body)


def _with_parents(name: str) -> list[str]:
    """Importing a.b.c runs a, a.b and a.b.c."""
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts) + 1)]


def imports_at_import_time(name: str, path: Path, known: set[str]) -> dict[str, int]:
    """{imported module: line} of what `name` imports when it is imported."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: dict[str, int] = {}
    for node in _import_time_statements(tree.body):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [mod]
            # `from pkg import sub` imports the submodule pkg.sub
            targets += [f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in known]
        for t in targets:
            for m in _with_parents(t):
                out.setdefault(m, node.lineno)
    return out


def chains_to_simulator() -> dict[str, list[str]]:
    """For every non-exempt product module whose import loads the simulator: the chain."""
    mods = product_modules()
    known = set(mods)
    graph = {n: imports_at_import_time(n, p, known) for n, p in mods.items()}
    bad: dict[str, list[str]] = {}
    for start in mods:
        if start == EXEMPT or start.startswith(EXEMPT + "."):
            continue
        # breadth-first: the shortest chain
        prev: dict[str, str | None] = {start: None}
        todo = [start]
        hit = None
        while todo and hit is None:
            nxt = []
            for m in todo:
                for dep, line in graph.get(m, {}).items():
                    if dep in prev:
                        continue
                    prev[dep] = f"{m}:{line}"
                    if dep == SIMULATOR or dep.startswith(SIMULATOR + "."):
                        hit = dep
                        break
                    if dep in graph:
                        nxt.append(dep)
                if hit:
                    break
            todo = nxt
        if hit:
            chain, cur = [hit], hit
            while prev[cur] is not None:
                where = prev[cur]
                chain.append(where)
                cur = where.rsplit(":", 1)[0]
            bad[start] = list(reversed(chain))
    return bad


def test_modules_are_found_by_walking_the_package():
    mods = product_modules()
    assert "station.daemon" in mods and "station.hardware.factory" in mods
    assert "station.commands.sim_cmd" in mods  # found (and exempt), not skipped


def test_the_static_import_graph_never_reaches_the_simulator():
    bad = chains_to_simulator()
    msg = "\n".join(f"{m}: " + " -> ".join(chain) for m, chain in sorted(bad.items()))
    assert not bad, f"station/ (commands aside) imports firmware_sim at import time:\n{msg}"


def test_the_check_sees_an_indirect_import(tmp_path, monkeypatch):
    """The graph walk finds a chain through another product module (the test can fail)."""
    pkg = tmp_path / PRODUCT
    (pkg / "a").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a" / "__init__.py").write_text("")
    (pkg / "a" / "x.py").write_text("from . import y\n")
    (pkg / "a" / "y.py").write_text("def f():\n    import firmware_sim.z\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert chains_to_simulator() == {}
    (pkg / "a" / "y.py").write_text("try:\n    from firmware_sim.camera import SimCamera\nexcept ImportError:\n"
                                    "    pass\n")
    bad = chains_to_simulator()
    assert bad["station.a.x"] == ["station.a.x:1", "station.a.y:2", "firmware_sim"]
    assert bad["station.a.y"] == ["station.a.y:2", "firmware_sim"]


_PROBE = r"""
import importlib, sys
mods = sys.argv[1:]
for m in mods:
    importlib.import_module(m)
    loaded = sorted(k for k in sys.modules if k == "firmware_sim" or k.startswith("firmware_sim."))
    if loaded:
        print(f"{m}: {loaded}")
        sys.exit(1)
"""


def test_importing_every_product_module_leaves_the_simulator_unloaded():
    mods = [m for m in product_modules() if not (m == EXEMPT or m.startswith(EXEMPT + "."))]
    r = subprocess.run([sys.executable, "-c", _PROBE, *mods], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, f"importing loaded the simulator: {r.stdout}{r.stderr[-2000:]}"


def test_the_command_line_parser_does_not_load_the_simulator():
    """Every `station ...` run builds the whole parser: it must not pay for the simulator."""
    code = ("import sys, station.cli; station.cli.build_parser(); "
            "print(sorted(k for k in sys.modules if k.split('.')[0] == 'firmware_sim'))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "[]"
