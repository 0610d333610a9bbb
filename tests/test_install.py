"""The package as a user installs it into an environment of their own: a wheel built from the
checkout, installed into a fresh virtual environment outside the repository, trains, evaluates,
plots and renders from a directory where no repository file is reachable. The fresh
environment reuses this one's pinned packages (a .pth file naming its site-packages) rather
than downloading them again, so the test stays fast; only catsac_jax comes from the wheel."""

import glob
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile

import pytest

from tests.helpers import REPO

pytestmark = pytest.mark.slow  # builds a wheel, trains in launched processes

RUN = ["env=gym/InvertedPendulum-v5", "algo=sac", "total_steps=200", "learning_starts=100",
       "eval_every=100", "checkpoint_every=200", "eval_episodes=2", "buffer_size=1000", "episode_length=50",
       "hidden_size=16", "batch_size=32", "run_dir=run"]


def _run(cmd, cwd, env, timeout=600):
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(the fresh environment's python, a working directory outside the repository, its env)."""
    root = tmp_path_factory.mktemp("install")
    source = root / "source"  # what a clone holds of the package: the build writes only here
    shutil.copytree(os.path.join(REPO, "catsac_jax"), source / "catsac_jax",
                    ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(os.path.join(REPO, name), source / name)
    # as `pip install .` builds it: setuptools from the package index, in an isolated build
    built = _run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                  "-q", "-w", str(root / "dist"), str(source)], cwd=root, env=os.environ)
    assert built.returncode == 0, built.stderr[-3000:]
    wheel, = glob.glob(str(root / "dist" / "catsac_jax-*.whl"))

    env_dir = root / "env"
    made = _run([sys.executable, "-m", "venv", "--without-pip", str(env_dir)], cwd=root, env=os.environ)
    assert made.returncode == 0, made.stderr
    python = str(env_dir / "bin" / "python")
    site = _run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                cwd=root, env=os.environ).stdout.strip()
    # the pinned packages of this environment, after the fresh one's own (its catsac_jax first)
    with open(os.path.join(site, "reuse_pinned.pth"), "w") as fh:
        fh.write(sysconfig.get_paths()["purelib"] + "\n")
    put = _run([sys.executable, "-m", "pip", "--python", python, "install", "-q", "--no-deps",
                "--no-index", wheel], cwd=root, env=os.environ)
    assert put.returncode == 0, put.stderr[-3000:]

    work = root / "work"
    work.mkdir()
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "CATSAC_JAX_VIEWER_ASSETS", "VIRTUAL_ENV")}
    return python, work, env, wheel, env_dir


def test_the_wheel_holds_the_package_and_its_extras_but_no_tests_or_experiments(installed):
    wheel = installed[3]
    with zipfile.ZipFile(wheel) as whl:
        names = whl.namelist()
        metadata = whl.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    tops = {name.split("/")[0] for name in names}
    assert tops == {"catsac_jax", next(t for t in tops if t.endswith(".dist-info"))}, tops
    assert "catsac_jax/tools/onnx_actor.py" in names and "catsac_jax/envs/gym.py" in names
    for extra in ("gym", "dmc", "onnx", "cuda12", "cuda13"):
        assert f"Provides-Extra: {extra}" in metadata, extra


def test_an_installed_package_trains_evaluates_plots_and_renders_outside_the_repository(installed):
    python, work, env, _, env_dir = installed
    where = _run([python, "-c", "import catsac_jax, os, sys; print(catsac_jax.__file__); "
                  "print(sys.argv[1] in [os.path.abspath(p) for p in sys.path])", REPO],
                 cwd=work, env=env)
    assert where.returncode == 0, where.stderr
    module_file, repo_on_path = where.stdout.split()
    assert module_file.startswith(str(env_dir)), module_file  # the wheel's, not the checkout's
    assert repo_on_path == "False"

    helped = _run([python, "-m", "catsac_jax.train", "--help"], cwd=work, env=env)
    assert helped.returncode == 0 and "total_steps" in helped.stdout
    trained = _run([python, "-m", "catsac_jax.train", *RUN], cwd=work, env=env)
    assert trained.returncode == 0, trained.stderr[-3000:]
    evaluated = _run([python, "-m", "catsac_jax.evaluate", "run", "episodes=2"], cwd=work, env=env)
    assert evaluated.returncode == 0, evaluated.stderr[-3000:]
    assert os.listdir(work / "run" / "eval")
    plotted = _run([python, "-m", "catsac_jax.plot", "run"], cwd=work, env=env)
    assert plotted.returncode == 0, plotted.stderr[-3000:]
    rendered = _run([python, "-m", "catsac_jax.render", "run", "format=gif", "steps=5"], cwd=work, env=env)
    assert rendered.returncode == 0, rendered.stderr[-3000:]
    assert [n for n in os.listdir(work / "run" / "render") if n.endswith(".gif")]


def test_an_html_render_without_the_viewer_files_says_how_to_fetch_them(installed):
    """The fresh environment has not fetched the viewer's JavaScript (it lives under the
    environment's prefix): one line that names the command, and no page written."""
    python, work, env, *_ = installed
    run_dir = work / "run"
    if not run_dir.exists():
        assert _run([python, "-m", "catsac_jax.train", *RUN], cwd=work, env=env).returncode == 0
    before = set(os.listdir(run_dir))
    html = _run([python, "-m", "catsac_jax.render", "run", "format=html"], cwd=work, env=env)
    assert html.returncode != 0
    lines = html.stderr.strip().splitlines()
    assert len(lines) == 1 and "python -m catsac_jax.tools.viewer fetch" in lines[0], html.stderr
    render = run_dir / "render"
    assert not [n for n in (os.listdir(render) if render.exists() else []) if n.endswith(".html")]
    assert set(os.listdir(run_dir)) - before <= {"render"}
