"""The package's shape: no module imports one that imports it back (directly or round a
circle), whether at import time, inside a function or for type checking only; a run's
settings flow forward from the command to the pack, through each module once; and a
run's state is one object that a checkpoint saves and restores whole."""

from __future__ import annotations

import ast
import dataclasses
import sys
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any

from mddpg_cli.commands.train import run_train
from mddpg_cli.config import FIELDS, TrainConfig, build_config
from mddpg_cli.run import Counters
from mddpg_cli.settings import Resolved, resolve
from mddpg_cli.trainer import Pack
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


# ------------------------------------------------------- where a run's settings travel
def _carries_settings(value: Any) -> bool:
    """A run's settings in any of their forms: settings by name, a config, configs, or
    what the resolver returns."""
    if isinstance(value, TrainConfig | Resolved):
        return True
    if isinstance(value, dict) and value and set(value) <= set(FIELDS):
        return True
    return isinstance(value, list | tuple) and any(isinstance(v, TrainConfig) for v in value)


def _module_of(frame: FrameType) -> str:
    return str(frame.f_globals.get("__name__", ""))


def settings_trail(action: Callable[[], Any]) -> tuple[list[str], list[str]]:
    """Run `action` and follow the settings: the package's modules in the order a
    function of theirs was handed the settings by another module, up to the pack's
    constructor (a config's own methods are the config, not a stay), and each step that
    went back: into a module the settings had left, or up into one below on the stack."""
    trail: list[str] = []
    back: list[str] = []

    def profile(frame: FrameType, event: str, _arg: Any) -> None:
        module = _module_of(frame)
        if event != "call" or not module.startswith("mddpg_cli"):
            return
        code = frame.f_code
        arguments = code.co_varnames[: code.co_argcount + code.co_kwonlyargcount]
        if isinstance(frame.f_locals.get("self"), TrainConfig) or not any(
            _carries_settings(frame.f_locals.get(name)) for name in arguments
        ):
            return
        stack, below = [], frame.f_back
        while below is not None:
            if _module_of(below).startswith("mddpg_cli"):
                stack.append(_module_of(below))
            below = below.f_back
        caller = stack[0] if stack else "the caller"
        if caller != module:  # handed over by another module
            if module in stack:
                back.append(f"{caller} -> {module}: up into a module below on the stack")
            elif module in trail:
                back.append(f"{caller} -> {module}: back into a module the settings left")
            trail.append(module)
        if code is Pack.__init__.__code__:
            sys.setprofile(None)

    before = sys.getprofile()
    sys.setprofile(profile)
    try:
        action()
    finally:
        sys.setprofile(before)
    return trail, back


def test_the_settings_of_train_visit_each_module_once_on_their_way_to_the_pack(
    tmp_path: Path,
) -> None:
    settings = {"env": "Pendulum", "steps": 300, "learning_starts": 100, "hidden": 16,
                "batch_size": 8, "eval_every": 0, "eval_episodes": 1}  # fmt: skip
    trail, back = settings_trail(lambda: run_train(settings, db=str(tmp_path / "runs.db")))
    assert back == []
    assert trail == [
        "mddpg_cli.commands.train",  # the command
        "mddpg_cli.settings",  # the resolver: layers, env id, the env's file
        "mddpg_cli.config",  # the typed config: checked, automatic values filled
        "mddpg_cli.runner",  # the run's rows
        "mddpg_cli.trainer",  # the pack
    ]


def test_a_resumed_run_s_settings_go_from_its_row_to_the_pack_through_each_module_once(
    tmp_path: Path,
) -> None:
    db = str(tmp_path / "runs.db")
    settings = {"env": "Pendulum-v1", "algo": "ddpg", "steps": 200, "learning_starts": 100,
                "hidden": 16, "batch_size": 8, "eval_every": 0, "eval_episodes": 1,
                "keep_checkpoint": True}  # fmt: skip
    run_id = run_train(settings, db=db)
    trail, back = settings_trail(lambda: run_train({"steps": 400}, db=db, resume=run_id))
    assert back == []
    assert trail == [
        "mddpg_cli.commands.train",  # the command: --steps alone
        "mddpg_cli.config",  # the stored settings, typed, with the larger budget
        "mddpg_cli.trainer",  # the pack
    ]


def test_the_trail_finder_sees_settings_go_back_to_a_module() -> None:
    cli = {"env": "Pendulum-v1", "hidden": 16}
    trail, back = settings_trail(lambda: (resolve(cli), build_config(cli)))
    assert trail == ["mddpg_cli.settings", "mddpg_cli.config", "mddpg_cli.config"]
    assert back == ["the caller -> mddpg_cli.config: back into a module the settings left"]
