"""Module layout of the package: every module imports, no import cycle, no private name
(``_x``) of one ``navsim_wajepa`` module used by another, and one-way dependencies of the
synthetic world package (``navsim_wajepa/world/`` needs only ``fileio`` and ``vehicle`` from
the rest; ``data/`` does not import it; ``fileio`` and ``vehicle`` import nothing of ours).

The import graph is built with ``ast`` over the source files: every ``import`` / ``from ...
import`` of a ``navsim_wajepa`` module, also those inside functions (a lazy import still ties
two modules together), except those under ``if TYPE_CHECKING:``; importing ``pkg.mod`` is an
edge to ``pkg.mod`` only (not to ``pkg/__init__``, which the import runs first: a package that
re-exports its modules is no cycle). A private name counts as used when it is imported
(``from x import _y``) or read off an imported module (``x._y``). The whole package is checked:
when the world package was split out of ``data/synthetic.py`` the rest had no cycle and no
private cross-module use.
"""

from __future__ import annotations

import ast
import importlib
from pathlib import Path
from typing import Dict, List, Set, Tuple

import pytest

ROOT = Path(__file__).resolve().parents[1] / "navsim_wajepa"
PACKAGE = "navsim_wajepa"
LEAVES = ("navsim_wajepa.fileio", "navsim_wajepa.vehicle")  # import no navsim_wajepa module
# what the world package may import from the rest of navsim_wajepa
WORLD_MAY_IMPORT = ("navsim_wajepa.world", "navsim_wajepa.fileio", "navsim_wajepa.vehicle")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> Dict[str, Path]:
    return {_module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


MODULES = _modules()


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _resolve(importer: str, module: str, level: int) -> str:
    """Absolute name of ``from <level dots><module> import ...`` in module ``importer``."""
    if level == 0:
        return module
    is_package = MODULES[importer].name == "__init__.py"
    base = importer.split(".")
    base = base if is_package else base[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([module] if module else []))


def _known(name: str) -> str:
    """The longest prefix of a dotted name that is a navsim_wajepa module ('' if none)."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in MODULES:
            return candidate
        parts.pop()
    return ""


def _type_checking_nodes(tree: ast.AST) -> Set[int]:
    skipped: Set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            test = node.test
            name = test.id if isinstance(test, ast.Name) else test.attr if isinstance(test, ast.Attribute) else ""
            if name == "TYPE_CHECKING":
                for child in node.body:
                    skipped.update(id(n) for n in ast.walk(child))
    return skipped


def _analyse(module: str, source: str = None) -> Tuple[Set[str], List[str]]:
    """(navsim_wajepa modules ``module`` imports, its uses of private names of other modules);
    ``source`` stands in for the module's file."""
    tree = ast.parse(MODULES[module].read_text(encoding="utf8") if source is None else source)
    skipped = _type_checking_nodes(tree)
    edges: Set[str] = set()
    private: List[str] = []
    aliases: Dict[str, str] = {}  # local name -> navsim_wajepa module it is bound to
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = _known(alias.name)
                if target:
                    edges.add(target)
                    if alias.asname:
                        aliases[alias.asname] = target
                    if _is_private(alias.name.split(".")[-1]):
                        private.append(f"import {alias.name}")
        elif isinstance(node, ast.ImportFrom):
            source = _resolve(module, node.module or "", node.level)
            if not (source == PACKAGE or source.startswith(PACKAGE + ".")):
                continue
            for alias in node.names:
                submodule = f"{source}.{alias.name}"
                target = submodule if submodule in MODULES else _known(source)
                if target:
                    edges.add(target)
                if submodule in MODULES:
                    aliases[alias.asname or alias.name] = submodule
                if _is_private(alias.name) and target != module:
                    private.append(f"from {source} import {alias.name}")
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                and _is_private(node.attr) and aliases[node.value.id] != module):
            private.append(f"{aliases[node.value.id]}.{node.attr}")
    edges.discard(module)
    return edges, private


GRAPH = {m: _analyse(m)[0] for m in MODULES}


def _cycles(graph: Dict[str, Set[str]]) -> List[List[str]]:
    """One cycle per back edge found by a depth-first search (each as [a, b, ..., a])."""
    found: List[List[str]] = []
    state: Dict[str, int] = {}  # 1: on the stack, 2: done
    stack: List[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                found.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)
    return found


def test_the_graph_sees_the_world_package():
    assert "navsim_wajepa.world" in MODULES and "navsim_wajepa.world.write" in MODULES
    assert "navsim_wajepa.world.network" in GRAPH["navsim_wajepa.world.traffic"]
    assert "navsim_wajepa.vehicle" in GRAPH["navsim_wajepa.eval.openloop"]


def test_private_use_and_edges_are_found():
    source = ("from navsim_wajepa.fileio import _UMASK, atomic_path\n"
              "from . import geometry\nimport navsim_wajepa.vehicle as v\n"
              "def f():\n    from ..data.cameras import _x\n    return geometry._wrap, v._y, geometry.__name__\n")
    edges, private = _analyse("navsim_wajepa.world.traffic", source)
    assert edges == {"navsim_wajepa.fileio", "navsim_wajepa.world.geometry", "navsim_wajepa.vehicle", "navsim_wajepa.data.cameras"}
    assert sorted(private) == sorted(["from navsim_wajepa.fileio import _UMASK", "from navsim_wajepa.data.cameras import _x",
                                      "navsim_wajepa.world.geometry._wrap", "navsim_wajepa.vehicle._y"])


def test_cycle_finder_finds_cycles():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]
    assert _cycles({"a": {"b"}, "b": set(), "c": {"a", "b"}}) == []


@pytest.mark.parametrize("module", sorted(MODULES))
def test_every_module_imports(module):
    try:
        importlib.import_module(module)
    except ModuleNotFoundError as error:  # an optional third-party extra, not one of ours
        if error.name and not (error.name == PACKAGE or error.name.startswith(PACKAGE + ".")):
            pytest.skip(f"{module} needs {error.name}")
        raise


def test_no_import_cycle():
    assert _cycles(GRAPH) == []


def test_no_private_name_of_another_module_is_used():
    offenders = {m: _analyse(m)[1] for m in MODULES}
    assert {m: p for m, p in offenders.items() if p} == {}


def test_dependencies_point_one_way():
    world = [m for m in MODULES if m == "navsim_wajepa.world" or m.startswith("navsim_wajepa.world.")]
    assert len(world) > 5
    for module in world:
        outside = sorted(d for d in GRAPH[module] if not any(d == w or d.startswith(w + ".") for w in WORLD_MAY_IMPORT))
        assert outside == [], f"{module} imports {outside}"
    for module in LEAVES:
        assert GRAPH[module] == set(), f"{module} imports {sorted(GRAPH[module])}"
    for module in MODULES:
        if module.startswith("navsim_wajepa.data"):
            assert not [d for d in GRAPH[module] if d.startswith("navsim_wajepa.world")], module
