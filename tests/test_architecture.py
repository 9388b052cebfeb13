"""The package's shape: no module imports one that imports it back (directly or round a
circle), whether at import time, inside a function or for type checking only; and a run's
state is one object that a checkpoint saves and restores whole."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

from mddpg_cli.run import Counters
from tests.conftest import ListSink, solo

PACKAGE = Path(__file__).resolve().parents[1] / "mddpg_cli"


def _module(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, modules: set[str]) -> set[str]:
    """The package's modules that `path` imports anywhere in it (top level, functions,
    `if TYPE_CHECKING:` blocks)."""
    found = set()
    package = _module(path).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the package of the module
                base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
            names = [base, *(f"{base}.{a.name}" for a in node.names)]
        else:
            continue
        found |= {n for n in names if n in modules}
    return found - {_module(path)}


def import_graph() -> dict[str, set[str]]:
    paths = [
        p for p in PACKAGE.rglob("*.py") if "migrations" not in p.parts or p.name == "__init__.py"
    ]
    modules = {_module(p) for p in paths}
    return {_module(p): _imports(p, modules) for p in paths}


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every import circle: a path from a module back to itself."""
    found, done = [], set()

    def walk(module: str, path: list[str]) -> None:
        for other in sorted(graph[module]):
            if other in path:
                found.append([*path[path.index(other) :], other])
            elif other not in done:
                walk(other, [*path, other])
        done.add(module)

    for module in sorted(graph):
        if module not in done:
            walk(module, [module])
    return found


def test_no_module_of_the_package_imports_one_that_imports_it_back() -> None:
    graph = import_graph()
    assert {"mddpg_cli.run", "mddpg_cli.trainer", "mddpg_cli.checkpoints"} <= set(graph)
    assert "mddpg_cli.run" in graph["mddpg_cli.trainer"]  # the graph reads real imports
    assert circles(graph) == []


def test_the_circle_finder_finds_a_circle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert circles(graph) == [["a", "b", "c", "a"]]


def test_a_checkpoint_saves_and_restores_every_counter_of_a_run() -> None:
    pack = solo(steps=400, eval_every=200)
    pack.run([ListSink()])
    run = pack.runs[0]
    state = run.capture()
    assert set(state["counters"]) == {f.name for f in dataclasses.fields(Counters)}
    fresh = solo(steps=400, eval_every=200).runs[0]
    fresh.restore(state)
    assert fresh.counters == run.counters and fresh.counters is not run.counters
    assert fresh.env_steps == 400 and fresh.episodes == run.episodes > 0
