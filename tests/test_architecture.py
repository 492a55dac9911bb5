"""The architecture the README states: stages import one way, no circles, modules of one job."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
PACKAGE = ROOT / "qrgraph"
MAX_MODULE_LINES = 900

BASE = {"errors", "geometry", "types"}
"""What every part of qrgraph may import."""
ALLOWED = {
    "errors": BASE,
    "geometry": BASE,
    "types": BASE,
    "io": BASE | {"io"},
    "detection": BASE | {"io", "detection", ""},
    "graph": BASE | {"graph"},
    "baseline": BASE | {"baseline"},
    "sim": BASE | {"io", "sim", ""},
    "calib": BASE | {"io", "detection", "calib"},
    "evaluation": BASE | {"io", "graph", "evaluation"},
    "api": BASE | {"io", "detection", "graph", "baseline", "evaluation", "api", ""},
    "commands": BASE
    | {"io", "detection", "graph", "baseline", "sim", "calib", "evaluation", "api", "commands"},
    "cli": BASE | {"commands", "", "cli"},
    "": BASE | {"api", "evaluation", ""},
}
"""What each part may import besides itself: stages below it, never above; '' is the package."""


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    inside: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            inside.update(id(n) for n in ast.walk(node))
    return inside


def _imports(modules: dict[str, Path]) -> dict[str, set[str]]:
    """Each module's imports of qrgraph modules, inside functions too, TYPE_CHECKING not."""
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        skip = _type_checking_nodes(tree)
        for node in ast.walk(tree):
            if id(node) in skip:
                continue
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                targets = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
            graph[name].update(t for t in targets if t in modules and t != name)
    return graph


def _part(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen: set[str] = set()
    todo = list(graph[start])
    while todo:
        v = todo.pop()
        if v not in seen:
            seen.add(v)
            todo.extend(graph[v])
    return seen


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The groups of modules that import each other, through any chain."""
    reach = {v: _reachable(graph, v) for v in graph}
    groups = {frozenset({v} | {w for w in reach[v] if v in reach[w]}) for v in graph}
    return sorted(sorted(g) for g in groups if len(g) > 1)


@pytest.mark.slow
def test_no_import_circles() -> None:
    assert _cycles(_imports(_modules())) == []


def test_a_circle_is_found() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


@pytest.mark.slow
def test_stages_import_one_way() -> None:
    wrong = [
        f"{name} imports {target}"
        for name, targets in _imports(_modules()).items()
        for target in sorted(targets)
        if _part(target) not in ALLOWED[_part(name)] | {_part(name)}
    ]
    assert wrong == []


def test_no_module_holds_two_jobs() -> None:
    long = {
        str(path.relative_to(ROOT)): n
        for path in PACKAGE.rglob("*.py")
        if (n := len(path.read_text(encoding="utf-8").splitlines())) > MAX_MODULE_LINES
    }
    assert long == {}


def test_the_package_ships_its_types() -> None:
    assert (PACKAGE / "py.typed").is_file()


@pytest.mark.parametrize("doc", sorted((ROOT / "docs").glob("*.md")), ids=lambda p: p.name)
def test_docs_describe_what_is_not_when(doc: Path) -> None:
    dates = re.findall(r"\b20\d\d-\d\d-\d\d\b", doc.read_text(encoding="utf-8"))
    assert len(dates) <= 2, dates
