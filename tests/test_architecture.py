"""The layer picture of docs/architecture.md holds in the code: imports flow one way, and
no module reads another package's private attributes."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: main_env's layers, from the world to the user; a layer imports only those before it.
LAYERS = ["sim", "data", "models", "learn", "env", "policies", "deploy", "cli"]
#: Modules every layer may use (constants, errors, file helpers, metrics, the shim).
SHARED = {"config", "errors", "files", "metrics", "swarm_perception_v0", "threads", "__init__",
          "__main__"}
#: The one documented upward import (docs/architecture.md): the simulator labels pixels
#: with the class table of data/schema.py.
ALLOWED_UP = {("sim", "main_env.data.schema")}
#: Private names read outside their own object, each within its own package or stdlib.
ALLOWED_PRIVATE = {("main_env/deploy/drone.py", "os._exit"),
                   ("main_env/sim/render.py", "city._static_intersector"),
                   ("main_env/sim/render.py", "scene._inv"),
                   ("main_env/sim/render.py", "scene._dyn_index"),
                   ("main_env/data/store.py", "<expr>._open_shard")}  # Episode -> Dataset


def _modules(folder: str):
    for path in sorted((ROOT / folder).rglob("*.py")):
        yield path, ast.parse(path.read_text())


def _package(path: Path) -> str:
    rel = path.relative_to(ROOT / "main_env").with_suffix("")
    return rel.parts[0]


def test_imports_flow_one_way():
    upward = []
    for path, tree in _modules("main_env"):
        me = _package(path)
        if me in SHARED:
            continue
        assert me in LAYERS, f"{path}: package {me!r} is in no layer of this test"
        for node in ast.walk(tree):
            names = ([node.module] if isinstance(node, ast.ImportFrom) and node.module
                     else [a.name for a in node.names] if isinstance(node, ast.Import)
                     else [])
            for name in names:
                parts = name.split(".")
                if parts[0] != "main_env" or len(parts) < 2 or parts[1] in SHARED:
                    continue
                if (LAYERS.index(parts[1]) > LAYERS.index(me)
                        and (me, name) not in ALLOWED_UP):
                    upward.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {name}")
    assert not upward, "imports against the layer order:\n" + "\n".join(upward)


def test_no_private_attribute_is_read_across_objects():
    found = []
    for folder in ("main_env", "benchmarks", "examples"):
        for path, tree in _modules(folder):
            rel = str(path.relative_to(ROOT))
            for node in ast.walk(tree):
                if (isinstance(node, ast.Attribute) and node.attr.startswith("_")
                        and not node.attr.startswith("__")):
                    owner = node.value.id if isinstance(node.value, ast.Name) else "<expr>"
                    if owner in ("self", "cls") or (rel, f"{owner}.{node.attr}") in \
                            ALLOWED_PRIVATE:
                        continue
                    found.append(f"{rel}:{node.lineno} reads {owner}.{node.attr}")
    assert not found, "private attributes read from outside:\n" + "\n".join(found)


def test_no_function_runs_past_80_lines():
    # a function a reader can hold in one screen; longer ones become named helpers
    long = [f"{path.relative_to(ROOT)}:{node.lineno} {node.name} "
            f"({node.end_lineno - node.lineno + 1} lines)"
            for path, tree in _modules("main_env") for node in ast.walk(tree)
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and node.end_lineno - node.lineno + 1 > 80]
    assert not long, "functions over 80 lines:\n" + "\n".join(long)


def test_the_environment_class_stays_small():
    # the ParallelEnv is the task alone: readings, steps, tables and records live beside it
    path = ROOT / "main_env" / "env" / "swarm_env.py"
    lines = len(path.read_text().splitlines())
    assert lines <= 300, f"{path.name} runs {lines} lines (at most 300)"
    init = next(node for node in ast.walk(ast.parse(path.read_text()))
                if isinstance(node, ast.FunctionDef) and node.name == "__init__")
    length = init.end_lineno - init.lineno + 1
    assert length <= 40, f"SwarmPerceptionEnv.__init__ runs {length} lines (at most 40)"
