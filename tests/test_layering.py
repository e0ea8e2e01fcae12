"""zsbr's import graph, read from the source with `ast`: no import cycles among zsbr's modules, and
the storage layer at the bottom (zsbr.storage imports nothing from the layers above it).

Every import counts: module level and function level, `import a.b`, `from a import b` (b a
submodule or a name), relative imports. Importing a module imports its packages' __init__ first,
so `from zsbr.embed.runs import x` also counts as importing zsbr.embed (its __init__ re-exports
the embed job); a module's own packages are left out (Python initialises them before it).
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "zsbr"
STORAGE = "zsbr.storage"
STORAGE_MAY_IMPORT = ("zsbr.storage", "zsbr.errors", "zsbr.resources")
# Migrations are frozen code (zsbr/storage/migrations.py docstring): no schemas/, no db, no layer
# above; third-party libraries only where their API is stable (numpy: format 4's vector files).
MIGRATIONS = "zsbr.storage.migrations"
MIGRATIONS_MAY_IMPORT = ("duckdb", "pyarrow", "numpy", "zsbr.errors", MIGRATIONS)


def modules() -> dict[str, tuple[Path, bool]]:
    """zsbr's modules: dotted name -> (file, is a package __init__)."""
    found = {}
    for path in sorted((ROOT / PACKAGE).rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        found[".".join(parts[:-1] if is_package else parts)] = (path, is_package)
    return found


def _packages(name: str) -> set[str]:
    """The packages above a module: zsbr.embed.runs -> {zsbr, zsbr.embed}."""
    parts = name.split(".")
    return {".".join(parts[:i]) for i in range(1, len(parts))}


def imported_names(path: Path, package: str) -> list[tuple[str, int]]:
    """Every dotted name an import statement in `path` may import, with its line; `from a import b`
    gives a and a.b (b may be a submodule)."""
    names = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the module's package, up level - 1
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            names.append((base, node.lineno))
            names += [(f"{base}.{alias.name}", node.lineno) for alias in node.names if alias.name != "*"]
    return names


def graph() -> dict[str, dict[str, int]]:
    """module -> {zsbr module it imports: line of the first such import}."""
    known = modules()
    edges = {}
    for name, (path, is_package) in known.items():
        package = name if is_package else name.rpartition(".")[0]
        targets: dict[str, int] = {}
        for imported, line in imported_names(path, package):
            parts = imported.split(".")
            if parts[0] != PACKAGE:
                continue
            # The module itself (a.b.c, or a.b where c is a name in it), then the packages above it.
            module = next(".".join(parts[:i]) for i in range(len(parts), 0, -1) if ".".join(parts[:i]) in known)
            for target in {module} | _packages(module):
                targets.setdefault(target, line)
        edges[name] = {t: line for t, line in targets.items() if t != name and t not in _packages(name)}
    return edges


def cycles(edges: dict[str, dict[str, int]]) -> list[list[str]]:
    """One cycle through each strongly connected group of modules (Tarjan), as a path a -> ... -> a."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in sorted(edges[node]):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            group = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                group.append(member)
                if member == node:
                    break
            if len(group) > 1:
                groups.append(sorted(group))

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10 * len(edges)))
    try:
        for node in sorted(edges):
            if node not in index:
                visit(node)
    finally:
        sys.setrecursionlimit(limit)
    return [_cycle_in(group, edges) for group in groups]


def _cycle_in(group: list[str], edges: dict[str, dict[str, int]]) -> list[str]:
    """A shortest cycle from the group's first module back to it (breadth first, inside the group)."""
    start, members = group[0], set(group)
    came_from = {start: None}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for target in sorted(edges[node]):
                if target == start:
                    path = [node]
                    while came_from[path[-1]] is not None:
                        path.append(came_from[path[-1]])
                    return [*reversed(path), start]
                if target in members and target not in came_from:
                    came_from[target] = node
                    following.append(target)
        frontier = following
    raise AssertionError(f"no cycle through {start}")  # a strongly connected group always has one


def _describe(cycle: list[str], edges: dict[str, dict[str, int]]) -> str:
    known = modules()
    steps = [f"{a} ({known[a][0].relative_to(ROOT)}:{edges[a][b]})" for a, b in zip(cycle, cycle[1:])]
    return " -> ".join([*steps, cycle[-1]])


def test_the_graph_sees_every_kind_of_import(tmp_path):
    module = tmp_path / "m.py"
    module.write_text(
        "import zsbr.a.b\nfrom zsbr import c\nfrom zsbr.d import e, f as g\nfrom . import h\nfrom ..i import j\n"
        "def later():\n    import zsbr.k\n    from zsbr.l import *\n"
    )
    assert sorted(imported_names(module, "zsbr.x.y")) == [
        ("zsbr", 2),
        ("zsbr.a.b", 1),
        ("zsbr.c", 2),
        ("zsbr.d", 3),
        ("zsbr.d.e", 3),
        ("zsbr.d.f", 3),
        ("zsbr.k", 7),
        ("zsbr.l", 8),
        ("zsbr.x.i", 5),
        ("zsbr.x.i.j", 5),
        ("zsbr.x.y", 4),
        ("zsbr.x.y.h", 4),
    ]
    assert cycles({"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1, "d": 1}, "d": {}}) == [["a", "b", "c", "a"]]
    assert cycles({"a": {"b": 1}, "b": {}}) == []


def test_no_import_cycles_among_zsbr_modules():
    edges = graph()
    assert "zsbr.storage.db" in edges and edges["zsbr.retrieve.tasks"]  # the source was read
    found = cycles(edges)
    assert not found, "import cycle(s) among zsbr's modules:\n" + "\n".join(_describe(c, edges) for c in found)


def test_the_storage_layer_imports_nothing_above_it():
    edges = graph()
    upward = [
        f"{name} imports {target} ({modules()[name][0].relative_to(ROOT)}:{line})"
        for name, targets in sorted(edges.items())
        if name == STORAGE or name.startswith(STORAGE + ".")
        for target, line in sorted(targets.items())
        if target != PACKAGE and not any(target == ok or target.startswith(ok + ".") for ok in STORAGE_MAY_IMPORT)
    ]
    assert not upward, f"{STORAGE} may import only {', '.join(STORAGE_MAY_IMPORT)} from zsbr:\n" + "\n".join(upward)


def test_migrations_import_only_the_standard_library_duckdb_pyarrow_and_zsbr_errors():
    known = modules()
    mine = {name: entry for name, entry in known.items() if name == MIGRATIONS or name.startswith(MIGRATIONS + ".")}
    assert mine, f"no module {MIGRATIONS}"
    bad = set()
    for name, (path, is_package) in sorted(mine.items()):
        package = name if is_package else name.rpartition(".")[0]
        for imported, line in imported_names(path, package):
            parts = imported.split(".")
            if parts[0] in sys.stdlib_module_names:
                continue
            if parts[0] == PACKAGE:  # the zsbr module it names (`from zsbr.a import name` names zsbr.a)
                imported = next(".".join(parts[:i]) for i in range(len(parts), 0, -1) if ".".join(parts[:i]) in known)
                if imported in _packages(MIGRATIONS):
                    continue  # `from zsbr import errors` names zsbr too
            if not any(imported == ok or imported.startswith(ok + ".") for ok in MIGRATIONS_MAY_IMPORT):
                bad.add(f"{imported} ({path.relative_to(ROOT)}:{line})")
    assert not bad, (
        f"{MIGRATIONS} may import only the standard library, {', '.join(MIGRATIONS_MAY_IMPORT)}: {sorted(bad)}"
    )
