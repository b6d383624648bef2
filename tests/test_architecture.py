"""The layer rule, read from the source: robots <- hal <- policies <- reach_stack, calibration beside policies;
library code never imports the CLI's commands; no import cycle between modules."""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("robots", "hal", "policies", "calibration", "reach_stack")
MAY_IMPORT = {
    "robots": {"robots"},
    "hal": {"robots", "hal"},
    "policies": {"robots", "hal", "policies"},
    "calibration": {"robots", "hal", "calibration"},
    "reach_stack": set(PACKAGES),
}
CLI = ("reach_stack.commands", "reach_stack.cli")


def _modules() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in (REPO / package).rglob("*.py"):
            name = ".".join(path.relative_to(REPO).with_suffix("").parts)
            modules[name.removesuffix(".__init__")] = path
    return modules


def _imports(path: Path) -> Iterator[tuple[int, str]]:
    """(line, imported module) for every absolute import in the file, function-level ones included."""
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.lineno, node.module
            for alias in node.names:
                yield node.lineno, f"{node.module}.{alias.name}"
        elif isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name


MODULES = _modules()


@pytest.mark.parametrize("package", PACKAGES)
def test_a_layer_imports_only_itself_and_the_layers_below(package) -> None:
    wrong = [f"{name}:{line} imports {target}" for name, path in MODULES.items() if name.split(".")[0] == package
             for line, target in _imports(path)
             if target.split(".")[0] in PACKAGES and target.split(".")[0] not in MAY_IMPORT[package]]
    assert wrong == []


def _is_cli(module: str) -> bool:
    return any(module == cli or module.startswith(cli + ".") for cli in CLI)


def test_library_code_never_imports_the_cli() -> None:
    wrong = [f"{name}:{line} imports {target}" for name, path in MODULES.items() if not _is_cli(name)
             for line, target in _imports(path) if _is_cli(target)]
    assert wrong == []


def test_no_two_modules_import_each_other_round_a_cycle() -> None:
    graph = {name: {t for _, t in _imports(path) if t in MODULES and t != name} for name, path in MODULES.items()}
    cycles = [cycle for cycle in _cycles(graph) if len(cycle) > 1]
    assert cycles == []


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of `graph` (Tarjan), iteratively."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0
    for root in graph:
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
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                found.append(sorted(component))
    return found
