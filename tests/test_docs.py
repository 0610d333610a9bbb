"""The docs hold: every link in them resolves inside the repository, the site builds strictly,
the README stays a short front page, and its quick start is commands the programs accept (run
as printed: tests/test_user_paths.py)."""

import glob
import json
import os
import re
import shlex
import subprocess
import sys

import pytest

from catsac_jax.config import check_loop_sizes, resolve
from catsac_jax.host import cli
from tests.helpers import REPO, cli_env

DOCS = [os.path.join(REPO, "README.md"), *sorted(glob.glob(os.path.join(REPO, "docs", "*.md"))),
        os.path.join(REPO, "experiments", "README.md"),
        *sorted(glob.glob(os.path.join(REPO, "experiments", "results", "**", "README.md"),
                          recursive=True))]


@pytest.mark.parametrize("path", DOCS, ids=[os.path.relpath(p, REPO) for p in DOCS])
def test_every_relative_link_resolves_inside_the_repository(path):
    text = open(path).read()
    targets = [t.split("#")[0] for t in re.findall(r"\]\(([^)\s]+)\)", text)
               if not re.match(r"[a-z]+:", t) and not t.startswith("#")]
    for target in targets:
        resolved = os.path.normpath(os.path.join(os.path.dirname(path), target))
        assert resolved.startswith(REPO + os.sep), f"{target} points outside the repository"
        assert os.path.exists(resolved), f"{os.path.relpath(path, REPO)}: {target} does not exist"
    assert "../shared" not in text  # a clone has no such directory


def _quick_start() -> list[tuple[str, str]]:
    """(command, its comment) of each line of the README's quick-start block."""
    readme = open(os.path.join(REPO, "README.md")).read()
    block = re.search(r"## Quick start[^\n]*\n+```bash\n(.*?)```", readme, re.S).group(1)
    return [tuple(part.strip() for part in (line + "  #").split("  #")[:2])
            for line in block.splitlines() if line.strip()]


@pytest.mark.parametrize("path", [*DOCS, os.path.join(REPO, "Makefile")],
                         ids=[os.path.relpath(p, REPO) for p in [*DOCS, os.path.join(REPO, "Makefile")]])
def test_every_script_the_docs_and_the_makefile_name_exists(path):
    """Written paths too, not only links: `python experiments/<folder>/<script>.py` as printed."""
    named = set(re.findall(r"\bexperiments/[\w/]+\.py\b", open(path).read()))
    missing = sorted(p for p in named if not os.path.exists(os.path.join(REPO, p)))
    assert not missing, missing


def test_the_quick_start_trains_resumes_plots_and_renders_one_run():
    lines = _quick_start()
    assert len(lines) == 5 and lines[0][0].startswith("make install")
    commands = [shlex.split(command) for command, _ in lines[1:]]
    assert [c[:3] for c in commands] == [["python", "-m", "catsac_jax.train"]] * 2 + [
        ["python", "-m", "catsac_jax.plot"], ["python", "-m", "catsac_jax.render"]]
    cfg, _ = cli.parse_args(commands[0][3:])
    check_loop_sizes(resolve(cfg))  # a run the trainer accepts
    resumed, _ = cli.parse_args(commands[1][3:])
    assert resumed.resume == cfg.run_dir and resumed.total_steps > cfg.total_steps
    assert commands[2][3] == commands[3][3] == cfg.run_dir
    # what the comments say is written is where plot and render write it
    assert f"{cfg.run_dir}/plots/" in lines[3][1]
    assert f"{cfg.run_dir}/render/seed0_step{resumed.total_steps}.gif" in lines[4][1]


@pytest.mark.slow
def test_the_quick_start_runs_as_printed(tmp_path):
    """The four commands, as a user pastes them into a fresh directory: each exits 0 and
    writes what its comment says, where it says (render's default output path included)."""
    commands = [shlex.split(command) for command, _ in _quick_start()[1:]]
    for command in commands:
        proc = subprocess.run([sys.executable, *command[1:]], cwd=tmp_path, env=cli_env(),
                              capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, (command, proc.stderr[-2000:])
    cfg, _ = cli.parse_args(commands[0][3:])
    resumed, _ = cli.parse_args(commands[1][3:])
    run = tmp_path / cfg.run_dir
    assert json.loads((run / "summary.json").read_text())["step"] == resumed.total_steps
    assert (run / "plots").is_dir() and any((run / "plots").iterdir())
    gif = run / "render" / f"seed0_step{resumed.total_steps}.gif"
    assert gif.read_bytes()[:6] in (b"GIF87a", b"GIF89a")


def test_the_docs_site_builds_strictly_and_the_front_page_stays_short(tmp_path):
    """`mkdocs build --strict`: a page missing from the nav's files, a broken link between
    pages or a docstring the API page cannot find fails the build."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--quiet",
                           "--site-dir", str(tmp_path / "site")], cwd=REPO, capture_output=True,
                          text=True, env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    api = (tmp_path / "site" / "api.html").read_text()
    assert 'id="catsac_jax.train.run"' in api and 'id="catsac_jax.algo.learner.update"' in api
    assert (tmp_path / "site" / "experiments" / "results" / "mujoco" / "fig1_learning_curves.png").exists()
    assert len(open(os.path.join(REPO, "README.md")).read().splitlines()) <= 200


def test_what_the_readmes_commands_leave_in_a_checkout_is_ignored():
    """`policy.export("runs/quick", "quick.policy")`, `evaluate quick.policy` (its eval/ beside
    the file) and plot's default plots/ land in the repository root when typed there."""
    names = ["quick.policy", "eval/quick_step5000_x.json", "plots/curves.png", "runs/quick/x"]
    proc = subprocess.run(["git", "check-ignore", "--no-index", *names], cwd=REPO,
                          capture_output=True, text=True)
    assert sorted(proc.stdout.split()) == sorted(names), proc.stdout
