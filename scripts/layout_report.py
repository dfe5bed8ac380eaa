#!/usr/bin/env python
"""The package's layout as text: module sizes, the package dependency graph, import cycles and
private names imported across modules.

Standard library only (``ast``); nothing is imported, so it runs without torch or the devkit::

    python scripts/layout_report.py            # everything
    python scripts/layout_report.py --check    # exit 1 on a cycle, a private import or a module
                                                # over --max-lines
    python scripts/layout_report.py --root DIR # another checkout (e.g. an older commit's worktree)

Imports inside functions count too: a lazy import is still a dependency.
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = "navsim_wajepa"


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def resolve_relative(module: str, is_package: bool, level: int, target: str | None) -> str:
    base = module.split(".")
    if not is_package:
        base = base[:-1]
    if level > 1:
        base = base[: -(level - 1)]
    return ".".join(base + ([target] if target else []))


def imports_of(path: Path) -> list[tuple[str, list[str]]]:
    """(imported module, names taken from it) for every import statement in the file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    module = module_name(path)
    is_package = path.name == "__init__.py"
    found: list[tuple[str, list[str]]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend((alias.name, []) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            target = node.module
            if node.level:
                target = resolve_relative(module, is_package, node.level, node.module)
            found.append((target or "", [alias.name for alias in node.names]))
    return found


def package_of(module: str) -> str:
    """The unit of the dependency graph: ``navsim_wajepa.<sub>`` (top-level modules are units)."""
    parts = module.split(".")
    return ".".join(parts[:2]) if len(parts) > 1 else parts[0]


def known_modules(files: list[Path]) -> set[str]:
    return {module_name(path) for path in files}


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every strongly connected component with more than one node (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []
    counter = [0]

    def visit(node: str) -> None:
        index[node] = low[node] = counter[0]
        counter[0] += 1
        stack.append(node)
        on_stack.add(node)
        for succ in sorted(graph.get(node, ())):
            if succ not in index:
                visit(succ)
                low[node] = min(low[node], low[succ])
            elif succ in on_stack:
                low[node] = min(low[node], index[succ])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return components


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-lines", type=int, default=600)
    parser.add_argument("--check", action="store_true", help="exit 1 when a goal of the layout is broken")
    parser.add_argument("--root", type=Path, default=None, help="the checkout to report on (default: this one)")
    args = parser.parse_args(argv)
    global ROOT
    if args.root is not None:
        ROOT = args.root.resolve()

    files = sorted((ROOT / PACKAGE).rglob("*.py"))
    modules = known_modules(files)
    sizes = {module_name(p): len(p.read_text().splitlines()) for p in files}

    module_graph: dict[str, set[str]] = defaultdict(set)
    package_graph: dict[str, set[str]] = defaultdict(set)
    private_imports: list[str] = []
    for path in files:
        source = module_name(path)
        for target, names in imports_of(path):
            if not target.startswith(PACKAGE):
                continue
            # "from pkg import sub" names a module, not an attribute
            targets = [f"{target}.{n}" for n in names if f"{target}.{n}" in modules] or [target]
            for dep in targets:
                if dep not in modules or dep == source:
                    continue
                module_graph[source].add(dep)
                if package_of(dep) != package_of(source):
                    package_graph[package_of(source)].add(package_of(dep))
            for name in names:
                if name.startswith("_") and not name.startswith("__") and f"{target}.{name}" not in modules:
                    private_imports.append(f"{source}: {name} from {target}")

    print(f"## module sizes (lines; {len(files)} modules, {sum(sizes.values())} lines)")
    for name, lines in sorted(sizes.items(), key=lambda item: -item[1]):
        flag = "  <-- over the limit" if lines > args.max_lines else ""
        print(f"{lines:6d}  {name}{flag}")

    print("\n## package dependencies (A -> what A imports)")
    for pkg in sorted(set(package_graph) | {package_of(m) for m in modules}):
        deps = sorted(package_graph.get(pkg, ()))
        print(f"{pkg.removeprefix(PACKAGE + '.')} -> {', '.join(d.removeprefix(PACKAGE + '.') for d in deps) or '-'}")

    package_cycles = find_cycles(package_graph)
    module_cycles = find_cycles(module_graph)
    print("\n## import cycles between packages")
    print("\n".join(" <-> ".join(c) for c in package_cycles) or "none")
    print("\n## import cycles between modules")
    print("\n".join(" <-> ".join(c) for c in module_cycles) or "none")
    print("\n## private names imported across modules")
    print("\n".join(private_imports) or "none")

    too_long = [m for m, n in sizes.items() if n > args.max_lines]
    broken = bool(package_cycles or module_cycles or private_imports or too_long)
    return 1 if args.check and broken else 0


if __name__ == "__main__":
    sys.exit(main())
