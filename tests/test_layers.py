"""DESIGN.md §1's layer rule, read from the source: every import of handdata/ and converters/ (at module level and
inside functions) runs downward through the layers

    cli, tools, the package root > evaluation, quality, converters, samples > labels, loaders > execution
    > dataset > core > io

with the one intended upward import (dataset/open.py hands a view to quality/validate.py for Dataset.validate()
and .info()); a lower layer may read `__version__` from the package root, nothing else. Packages of one layer may
import each other, but no two packages import each other round (no package cycle), and inside one package the
modules import in one direction (no circle). Nothing is imported: the files are parsed with `ast`."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SOURCES = {"handdata": REPO / "handdata", "handdata.converters": REPO / "converters"}

LAYERS = {  # package (the first name under handdata) -> floor; higher floors import lower ones
    "io": 1, "core": 2, "dataset": 3, "execution": 4, "labels": 5, "loaders": 5,
    "evaluation": 6, "quality": 6, "converters": 6, "samples": 6, "cli": 7, "tools": 7, "": 7,  # "": the root
}
INTENDED_UPWARD = {("handdata.dataset.open", "handdata.quality.validate")}
ROOT_NAMES_FOR_ALL = {"__version__"}  # what any layer may take from the package root


def _modules() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the two source trees."""
    found = {}
    for prefix, top in SOURCES.items():
        for path in sorted(top.rglob("*.py")):
            parts = list(path.relative_to(top).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join([prefix, *parts])] = path
    return found


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The module of ours that `import name` loads last (its deepest existing prefix), or None if not ours."""
    parts = name.split(".")
    while parts:
        if ".".join(parts) in MODULES:
            return ".".join(parts)
        parts.pop()
    return None


def _is_package(module: str) -> bool:
    return MODULES[module].name == "__init__.py"


def _imports(module: str, text: str | None = None) -> list[tuple[str, int, tuple[str, ...]]]:
    """(imported module, line, names taken from it) for every import statement anywhere in `module` (its file,
    or `text` as its source)."""
    tree = ast.parse(MODULES[module].read_text(encoding="utf-8") if text is None else text)
    package = module if _is_package(module) else module.rpartition(".")[0]
    edges = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = _resolve(alias.name)
                if target:
                    edges.append((target, node.lineno, ()))
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[:len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            for alias in node.names:
                submodule = f"{base}.{alias.name}"
                if submodule in MODULES:  # `from pkg import module`: the edge goes to the module
                    edges.append((submodule, node.lineno, ()))
                else:
                    target = _resolve(base)
                    if target:
                        edges.append((target, node.lineno, (alias.name,)))
    return edges


def _package(module: str) -> str:
    """The package a module belongs to: the first name under handdata ("" for the package root itself)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


EDGES = [(source, target, line, names) for source in MODULES for target, line, names in _imports(source)
         if target != source]


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one member (Tarjan), each sorted."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(node):
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for succ in graph.get(node, ()):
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
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def test_every_module_is_in_a_layer():
    assert len(MODULES) > 100  # both trees were found
    unknown = sorted({_package(m) for m in MODULES} - set(LAYERS))
    assert not unknown, f"packages missing from DESIGN's layers (add them to DESIGN.md §1 and here): {unknown}"


def _allowed_upward(source: str, target: str, names: tuple[str, ...]) -> bool:
    """The intended upward import, or `__version__` from the package root."""
    return (source, target) in INTENDED_UPWARD or (target == "handdata" and bool(names)
                                                   and set(names) <= ROOT_NAMES_FOR_ALL)


def test_imports_run_downward():
    upward = []
    for source, target, line, names in EDGES:
        if _allowed_upward(source, target, names):
            continue
        src, dst = _package(source), _package(target)
        if src != dst and LAYERS[dst] > LAYERS[src]:
            upward.append(f"{MODULES[source].relative_to(REPO)}:{line}: {source} ({src}, floor {LAYERS[src]}) "
                          f"imports {target} ({dst or 'the package root'}, floor {LAYERS[dst]})")
    assert not upward, "imports that run up DESIGN's layers:\n" + "\n".join(upward)


def test_no_cycle_between_packages():
    graph: dict[str, set[str]] = {}
    for source, target, _, names in EDGES:
        if _allowed_upward(source, target, names):
            continue
        src, dst = _package(source), _package(target)
        if src != dst:
            graph.setdefault(src, set()).add(dst)
    assert _cycles(graph) == [], "packages that import each other round: " + "; ".join(
        " <-> ".join(c) for c in _cycles(graph))


def test_no_circle_inside_a_package():
    circles = []
    for package in sorted({_package(m) for m in MODULES}):
        graph: dict[str, set[str]] = {}
        for source, target, _, _ in EDGES:
            if _package(source) == package and _package(target) == package:
                graph.setdefault(source, set()).add(target)
        circles += _cycles(graph)
    assert circles == [], "modules of one package that import each other round: " + "; ".join(
        " <-> ".join(c) for c in circles)


def test_the_reader_sees_imports_inside_functions_and_relative_ones():
    """The reader itself, on a literal source: imports in a function, relative ones, `from package import module`
    and names from a module are all edges; other distributions are not."""
    text = ("import numpy\n"
            "def f():\n"
            "    from handdata.io import atomic\n"
            "    import handdata.core.joints as j\n"
            "    from ..core.joints import MANO21\n"
            "    from . import pages\n"
            "    from handdata import __version__\n")
    assert _imports("handdata.dataset.shards", text) == [
        ("handdata.io.atomic", 3, ()), ("handdata.core.joints", 4, ()), ("handdata.core.joints", 5, ("MANO21",)),
        ("handdata.dataset.pages", 6, ()), ("handdata", 7, ("__version__",))]
    assert ("handdata.dataset.open", "handdata.quality.validate") in {(s, t) for s, t, _, _ in EDGES}
