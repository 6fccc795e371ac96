"""The source tree's imports: no cycle between modules, CLI modules at the top, core/ at the bottom.

Read with ``ast`` (nothing is imported), every ``import`` and ``from ... import`` counted wherever it stands
(a function-level import is still a dependency; only ``if TYPE_CHECKING:`` blocks are left out), so a cycle
cannot hide behind a lazy import.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("core", "drivers", "fis", "sim_plant", "analysis", "runtime", "control")
#: cycles known and not broken yet, each as the set of its modules; remove an entry once its cycle is gone
KNOWN_CYCLES: list[frozenset[str]] = []


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST, module: str, is_package: bool, modules: frozenset[str] | set[str] = frozenset()
             ) -> set[str]:
    """Every module name this module imports (absolute; relative imports resolved). ``from pkg import name``
    is a dependency on ``pkg.name`` where that is one of ``modules``, else on ``pkg`` itself."""
    found: set[str] = set()
    stack: list[ast.AST] = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node):
            stack.extend(node.orelse)
            continue
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = module.split(".") if is_package else module.split(".")[:-1]
                anchor = anchor[:len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            for alias in node.names:
                found.add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base)
        stack.extend(ast.iter_child_nodes(node))
    return found


def import_graph() -> dict[str, set[str]]:
    """Our modules -> the modules of ours each one imports."""
    files = {(_module_name(p), p) for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    names = {name for name, _ in files}
    graph: dict[str, set[str]] = {}
    for name, path in files:
        deps = _imports(ast.parse(path.read_text(), str(path)), name, path.name == "__init__.py", names)
        graph[name] = {d for d in deps if d in names and d != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[frozenset[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = set()
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.add(member)
                    if member == node:
                        break
                if len(component) > 1:
                    out.append(frozenset(component))
    return out


def _is_cli(module: str) -> bool:
    """A command-line module: ``cli`` or ``cli_<command>`` (not ``clipped_optimal``)."""
    name = module.rsplit(".", 1)[-1]
    return name == "cli" or name.startswith("cli_")


def test_the_walker_finds_a_cycle_and_a_lazy_import() -> None:
    """The checks below are only as good as this walker: a function-level import and a relative one count."""
    tree = ast.parse("import os\nfrom . import b\ndef f():\n    from pkg.c import thing\n"
                     "if TYPE_CHECKING:\n    import pkg.d\n")
    assert _imports(tree, "pkg.a", False, {"pkg", "pkg.b", "pkg.c"}) == {"os", "pkg.b", "pkg.c"}
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [frozenset({"a", "b", "c"})]


def test_no_import_cycles() -> None:
    found = [c for c in cycles(import_graph()) if c not in KNOWN_CYCLES]
    stale = [c for c in KNOWN_CYCLES if c not in cycles(import_graph())]
    assert stale == [], f"no longer cycles, remove them from KNOWN_CYCLES: {stale}"
    assert found == [], "import cycles (break each by moving the shared part down a layer): " + \
        "; ".join(" <-> ".join(sorted(c)) for c in found)


def test_library_modules_never_import_cli_modules() -> None:
    bad = sorted(f"{m} -> {d}" for m, deps in import_graph().items() if not _is_cli(m) for d in deps if _is_cli(d))
    assert bad == [], "library modules importing CLI modules (move the shared code into the library): " + \
        ", ".join(bad)


def test_core_imports_nothing_of_ours() -> None:
    """core/ is the bottom layer every package may import: it may depend on no other package of ours."""
    bad = sorted(f"{m} -> {d}" for m, deps in import_graph().items() if m.split(".")[0] == "core"
                 for d in deps if d.split(".")[0] != "core")
    assert bad == [], ", ".join(bad)
