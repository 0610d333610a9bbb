"""The package's layers are its folders: a module imports only modules of its own layer or
below (docs/architecture.md lists the same folders and modules, and this test
checks that it does)."""

import ast
import os
import re

import pytest

from tests.helpers import REPO

PACKAGE = os.path.join(REPO, "catsac_jax")
# Lowest first. A new folder, or a new module at the top, must be placed here (and in
# docs/architecture.md) or this test fails; a module inside a folder takes the folder's layer.
FOLDERS = {
    "algo": 1,  # the pure algorithm (no envs, no loop, no devices, no files)
    "envs": 2, "loop": 2,  # what runs compiled on the devices
    "host": 3, "rundir": 3,  # the host side of a run
    "tools": 4,  # tools on top of the algorithm and of runs
}
TOP = {"errors": 0,  # ConfigError, below the two that raise it
       "config": 0, "gym_tasks": 0,  # the typed config and its rules (a gym/ time limit among them)
       "provenance": 0,  # which code runs: git commit and uncommitted changes (no catsac_jax)
       "train": 3,  # the host loop, `python -m catsac_jax.train`
       # the user's tools on finished or running runs, and on the machine
       "plot": 4, "render": 4, "policy": 4, "evaluate": 4, "devices": 4}


def _only_a_docstring(path: str) -> bool:
    body = ast.parse(open(path).read()).body
    return len(body) <= 1 and all(isinstance(n, ast.Expr) for n in body)


def _modules() -> dict[str, str]:
    """Dotted module name under catsac_jax (a package's __init__ as the package, unless it
    holds nothing but its docstring) -> file."""
    found = {}
    for root, _, files in os.walk(PACKAGE):
        for name in files:
            path = os.path.join(root, name)
            if not name.endswith(".py") or name == "__init__.py" and (
                    root == PACKAGE or _only_a_docstring(path)):
                continue
            rel = os.path.relpath(path, PACKAGE)[:-3].split(os.sep)
            found[".".join(rel[:-1] if rel[-1] == "__init__" else rel)] = path
    return found


def _layer(module: str) -> int:
    head = module.split(".")[0]
    return FOLDERS[head] if head in FOLDERS else TOP[module]


def _imports(path: str) -> set[str]:
    """catsac_jax modules the file imports anywhere (top level or inside functions), as
    dotted names under catsac_jax."""
    modules = _modules()
    found = set()
    for node in ast.walk(ast.parse(open(path).read())):
        names = []
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("catsac_jax"):
            base = node.module[len("catsac_jax."):] if node.module != "catsac_jax" else ""
            # `from catsac_jax.pkg import name`: a module where `name` is one, else `pkg` itself
            names = [f"{base}.{a.name}".lstrip(".") for a in node.names]
            names = [n if n in modules else base for n in names]
        elif isinstance(node, ast.Import):
            names = [a.name[len("catsac_jax."):] for a in node.names if a.name.startswith("catsac_jax.")]
        found |= {n for n in names if n}
    return found


def test_every_module_has_a_layer():
    unplaced = [m for m in _modules() if m.split(".")[0] not in FOLDERS and m not in TOP]
    assert not unplaced, unplaced
    assert sorted(TOP) == sorted(m for m in _modules() if "." not in m and m not in FOLDERS)
    assert {m.split(".")[0] for m in _modules()} >= set(FOLDERS)  # no folder listed that is gone


def test_no_module_imports_a_higher_layer():
    upward = [f"{m} (layer {_layer(m)}) imports {i} (layer {_layer(i)})"
              for m, path in sorted(_modules().items()) for i in sorted(_imports(path))
              if _layer(i) > _layer(m)]
    assert not upward, upward


def test_no_modules_import_each_other():
    """Not even through a third module or inside a function: a module and what it imports
    can be read, and tested, in order."""
    modules = _modules()
    graph = {m: {i for i in _imports(path) if i in modules and i != m} for m, path in modules.items()}
    circles = []
    for start in sorted(graph):
        seen, todo = set(), [(start, (start,))]
        while todo:
            module, route = todo.pop()
            for nxt in sorted(graph[module]):
                if nxt == start:
                    circles.append(" -> ".join((*route, start)))
                elif nxt not in seen:
                    seen.add(nxt)
                    todo.append((nxt, (*route, nxt)))
    assert not circles, circles


def test_the_checker_sees_every_form_of_import():
    modules = _modules()
    # imported inside functions, from a package's submodule and from a package's __init__
    assert {"rundir.checkpoints", "tools.viewer", "envs"} <= _imports(modules["render"])
    assert {"algo.curiosity", "algo.distributions", "algo.networks", "algo.transition",
            "config"} <= _imports(modules["algo.learner"])
    assert "envs.gym" in _imports(modules["envs"])


def test_the_architecture_page_lists_every_module_with_its_layer():
    readme = open(os.path.join(REPO, "docs", "architecture.md")).read()
    rows = dict(re.findall(r"^\| `([\w.]+)` \| (\d) \|", readme, re.M))
    assert {m: int(layer) for m, layer in rows.items()} == {m: _layer(m) for m in _modules()}


def test_the_flat_names_still_import_with_a_warning_and_nothing_here_uses_them():
    import catsac_jax

    catsac_jax.__dict__.pop("learner", None)  # as in a fresh process
    with pytest.warns(DeprecationWarning, match="catsac_jax.learner is now catsac_jax.algo.learner"):
        learner = catsac_jax.learner
    assert learner.__name__ == "catsac_jax.algo.learner"
    assert set(catsac_jax._MOVED.values()) <= set(_modules())
    # The project itself imports from the folders only.
    old = []
    for top in ("catsac_jax", "tests", "experiments"):
        for root, _, files in os.walk(os.path.join(REPO, top)):
            for name in (f for f in files if f.endswith(".py")):
                path = os.path.join(root, name)
                for node in ast.walk(ast.parse(open(path).read())):
                    if isinstance(node, ast.ImportFrom) and node.module == "catsac_jax":
                        old += [f"{path}: {a.name}" for a in node.names if a.name in catsac_jax._MOVED]
    assert not old, old
