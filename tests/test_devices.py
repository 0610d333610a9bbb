"""`python -m catsac_jax.devices` and the GPU extras, on a machine without a GPU: the CPU answer,
`--require gpu` refusing, the plugin-version check, and the extras resolving to the CUDA plugin
of the pinned jaxlib."""

import re
import subprocess
import sys
import tomllib
from importlib import metadata

import pytest

from catsac_jax import devices
from tests.helpers import REPO, cli_env


def _lock() -> dict[str, str]:
    pins = {}
    for line in open(f"{REPO}/requirements.lock"):
        if "==" in line and not line.startswith("#"):
            name, version = line.strip().split("==")
            pins[name.lower()] = version
    return pins


@pytest.mark.parametrize("cuda", ["cuda12", "cuda13"])
def test_each_gpu_extra_is_the_cuda_plugin_of_the_pinned_jaxlib(cuda):
    extras = tomllib.load(open(f"{REPO}/pyproject.toml", "rb"))["project"]["optional-dependencies"]
    assert extras[cuda] == [f"jax[{cuda}]"]
    pins = _lock()
    assert metadata.version("jax") == pins["jax"] == pins["jaxlib"]
    # the installed (pinned) jax's own extra pins its plugin to exactly its version
    wanted = [r for r in metadata.requires("jax") if f'extra == "{cuda}"' in r]
    plugin = next(r for r in wanted if r.startswith(f"jax-{cuda}-plugin"))
    bounds = set(re.findall(r"[<>]=([0-9.]+)", plugin))
    assert bounds == {pins["jax"]}, plugin


def test_a_plugin_of_another_version_than_jaxlib_is_named():
    assert devices.plugin_mismatch({"jax": "0.10.2", "jaxlib": "0.10.2"}) is None
    assert devices.plugin_mismatch({"jaxlib": "0.10.2", "jax-cuda12-plugin": "0.10.2",
                                    "jax-cuda12-pjrt": "0.10.2"}) is None
    line = devices.plugin_mismatch({"jaxlib": "0.10.2", "jax-cuda12-plugin": "0.10.2",
                                    "jax-cuda12-pjrt": "0.12.1"})
    assert line.startswith("jax-cuda12-pjrt 0.12.1 does not match jaxlib 0.10.2: jax then ignores it")
    assert "catsac_jax[cuda12]" in line


@pytest.mark.slow  # launches processes that start jax
def test_the_cpu_answer_and_require_gpu_refusing_in_one_line():
    run = lambda *args: subprocess.run([sys.executable, "-m", "catsac_jax.devices", *args],
                                       capture_output=True, text=True, cwd=REPO, env=cli_env(),
                                       timeout=120)
    shown = run()
    assert shown.returncode == 0, shown.stderr
    lines = shown.stdout.splitlines()
    # the suite's XLA_FLAGS give 2 CPU devices; a run would get one per core otherwise
    assert lines[0] == "backend: cpu, 2 device(s) (one per core, as a run splits its seeds)"
    assert lines[1] == f"versions: jax {metadata.version('jax')}, jaxlib {metadata.version('jaxlib')}"
    refused = run("--require", "gpu")
    assert refused.returncode == 1
    assert refused.stderr.splitlines() == [
        f"error: no GPU is seen (backend cpu); for one: {devices.INSTALL}"]
    wrong = run("--require")
    assert wrong.returncode == 2 and wrong.stderr == f"error: {devices.USAGE}\n"
