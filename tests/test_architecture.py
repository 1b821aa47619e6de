"""The layer picture of docs/architecture.md holds in the code: imports flow one way, no
two modules import each other (directly or around a loop, lazy imports included), and no
module reads another package's private attributes."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: The layers, from the world to the user; a layer imports only those before it. All are
#: main_env's packages except ``policies``, the top-level package of communication
#: policies, which sits on the environment and under the runtime and the CLI.
LAYERS = ["sim", "data", "models", "learn", "env", "wrappers", "policies", "deploy", "cli"]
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
#: The packages whose modules these tests read.
PACKAGES = ("main_env", "policies")


def _modules(folder: str):
    for path in sorted((ROOT / folder).rglob("*.py")):
        yield path, ast.parse(path.read_text())


def _package(path: Path) -> str:
    """A module's layer (or SHARED name): main_env's package it sits in, or policies."""
    rel = path.relative_to(ROOT).with_suffix("")
    return "policies" if rel.parts[0] == "policies" else rel.parts[1]


def _layer_of(name: str) -> str | None:
    """The layer an imported module name belongs to (None: outside the project, or
    SHARED)."""
    parts = name.split(".")
    if parts[0] == "policies":
        return "policies"
    if parts[0] != "main_env" or len(parts) < 2 or parts[1] not in LAYERS:
        return None  # outside the project, SHARED, or a name of main_env itself
    return parts[1]


def _imports(tree, members: bool = False):
    """(line, imported module name) of every import in a module, lazy ones included;
    with ``members``, ``from a import b`` gives a.b too (b may be a module)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.lineno, node.module
            for a in node.names if members else ():
                yield node.lineno, f"{node.module}.{a.name}"
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name


def test_imports_flow_one_way():
    upward = []
    for folder in PACKAGES:
        for path, tree in _modules(folder):
            me = _package(path)
            if me in SHARED:
                continue
            assert me in LAYERS, f"{path}: package {me!r} is in no layer of this test"
            for line, name in _imports(tree):
                layer = _layer_of(name)
                if (layer is not None and LAYERS.index(layer) > LAYERS.index(me)
                        and (me, name) not in ALLOWED_UP):
                    upward.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    assert not upward, "imports against the layer order:\n" + "\n".join(upward)


def import_graph() -> dict[str, set[str]]:
    """Every project module's imports of other project modules (a package's
    ``__init__`` by the package's name; a module importing its own package is left out)."""
    paths = {}
    for folder in PACKAGES:
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            paths[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path

    def module(name: str) -> str | None:
        parts = name.split(".")
        for k in range(len(parts), 0, -1):
            if ".".join(parts[:k]) in paths:
                return ".".join(parts[:k])
        return None

    graph = {}
    for me, path in paths.items():
        targets = {module(n) for _, n in _imports(ast.parse(path.read_text()), True)}
        graph[me] = {t for t in targets if t and t != me and not me.startswith(t + ".")}
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected groups of more than one module (Tarjan's algorithm)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                out.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_modules_import_each_other():
    loops = import_cycles(import_graph())
    assert not loops, "modules that import each other (lazy imports too):\n" + "\n".join(
        " <-> ".join(group) for group in loops)


def test_the_cycle_finder_sees_a_loop_and_nothing_else():
    assert import_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert import_cycles({"a": {"b"}, "b": set()}) == []


def test_no_private_attribute_is_read_across_objects():
    found = []
    for folder in (*PACKAGES, "benchmarks", "examples"):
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
            for folder in PACKAGES for path, tree in _modules(folder) for node in ast.walk(tree)
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and node.end_lineno - node.lineno + 1 > 80]
    assert not long, "functions over 80 lines:\n" + "\n".join(long)


def test_the_policies_package_is_the_one_beside_main_env():
    # PyPI's `policies` (an access-policy evaluator) installs a top-level package too
    import main_env
    import policies

    assert Path(policies.__file__).resolve().parent.parent == \
        Path(main_env.__file__).resolve().parent.parent, policies.__file__
    assert hasattr(policies, "__doc__") and "swarm_perception_v0" in policies.__doc__

