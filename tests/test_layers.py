"""The package's layers: a module imports only modules of its own layer or below (the
README's architecture section lists the same layers, and this test checks that it does)."""

import ast
import os
import re

from tests.helpers import REPO

# Lowest first. A new module must be placed here (and in the README) or this test fails.
LAYERS = {
    "config": 0, "gym_tasks": 0,  # the typed config and its rules (a gym/ time limit among them)
    # 1: the pure algorithm (no envs, no loop, no devices, no files)
    "transition": 1, "precision": 1, "networks": 1, "distributions": 1, "optim": 1, "buffer": 1,
    "temperature": 1, "curiosity": 1, "losses": 1, "learner": 1,
    # 2: what runs compiled on the devices
    "anchors": 2, "envs": 2, "gym_envs": 2, "loop": 2, "sharding": 2, "swiss_roll": 2,
    # 3: the host side of a run
    "stops": 3, "rundir": 3, "checkpoints": 3, "metrics_log": 3, "resources": 3,
    "launch": 3, "distributed": 3, "programs": 3, "lifecycle": 3, "cli": 3, "train": 3,
    # 4: tools on top of finished or running runs
    "plot": 4, "viewer": 4, "render": 4,
}
PACKAGE = os.path.join(REPO, "catsac_jax")


def _modules():
    return sorted(n[:-3] for n in os.listdir(PACKAGE) if n.endswith(".py") and n != "__init__.py")


def _imports(module: str) -> set[str]:
    """catsac_jax modules `module` imports anywhere (top level or inside functions)."""
    tree = ast.parse(open(os.path.join(PACKAGE, f"{module}.py")).read())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            if node.module == "catsac_jax":
                found |= {a.name for a in node.names}
            elif node.module.startswith("catsac_jax."):
                found.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            found |= {a.name.split(".")[1] for a in node.names if a.name.startswith("catsac_jax.")}
    return found - {"enable_compilation_cache"}  # the package's own one helper


def test_every_module_has_a_layer():
    assert sorted(LAYERS) == _modules()


def test_no_module_imports_a_higher_layer():
    upward = [f"{m} (layer {LAYERS[m]}) imports {i} (layer {LAYERS[i]})"
              for m in _modules() for i in sorted(_imports(m)) if LAYERS[i] > LAYERS[m]]
    assert not upward, upward


def test_the_checker_sees_every_form_of_import():
    assert {"checkpoints", "viewer"} <= _imports("render")  # imported inside functions
    assert {"curiosity", "distributions", "networks", "transition", "config"} <= _imports("learner")


def test_readme_lists_every_module_with_its_layer():
    readme = open(os.path.join(REPO, "README.md")).read()
    rows = dict(re.findall(r"^\| `(\w+)` \| (\d) \|", readme, re.M))
    assert {m: int(layer) for m, layer in rows.items()} == LAYERS
