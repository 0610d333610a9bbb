"""Paths as users type them, and the commands the trainer prints as users run them: a relative
run directory with a space in it, `./`, `~/`, a trailing slash, a symlink, another working
directory; each printed command pasted into a shell where it was printed."""

import contextlib
import io
import os
import re
import shlex
import signal
import subprocess
import sys
import threading

import pytest

from catsac_jax import plot, train
from catsac_jax.host import stops
from tests.helpers import cli_env, main_in_process, tiny_args

pytestmark = pytest.mark.slow  # trains or launches processes (make test-fast skips)

RUN = "runs/my run"  # relative, with a space: every printed hint must quote it
TRAIN = ["python", "-m", "catsac_jax.train", *tiny_args(algo="sac", total_steps=100_000),
         f"run_dir={RUN}"]


def _shell_env():
    """A user's shell: `python` is this interpreter (the project's .venv, activated)."""
    env = cli_env()
    env["PATH"] = os.path.dirname(sys.executable) + os.pathsep + env.get("PATH", "")
    return env


def _until_trained(command: str, cwd) -> subprocess.CompletedProcess:
    """`command` run by bash in `cwd`, stopped as Ctrl-C stops it (SIGINT to its process group)
    once it has trained one chunk past where it began."""
    proc = subprocess.Popen(["bash", "-c", command], cwd=cwd, env=_shell_env(), text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    out, err, trained = [], [], threading.Event()

    def read(stream, into, watch):  # both pipes drained at once: a chatty stderr blocks nothing
        for line in stream:
            into.append(line)
            if watch and line.startswith("step "):
                trained.set()
        if watch:
            trained.set()  # it ended without training a chunk: stop waiting

    readers = [threading.Thread(target=read, args=(proc.stdout, out, True), daemon=True),
               threading.Thread(target=read, args=(proc.stderr, err, False), daemon=True)]
    for reader in readers:
        reader.start()
    finished = trained.wait(timeout=300)
    with contextlib.suppress(ProcessLookupError):  # it ended by itself (an error: see stderr)
        os.killpg(proc.pid, signal.SIGINT if finished else signal.SIGKILL)
    proc.wait(timeout=300)
    for reader in readers:
        reader.join(timeout=60)
    assert finished, f"no progress line within 300 s: {''.join(err)[-2000:]}"
    return subprocess.CompletedProcess(command, proc.returncode, "".join(out), "".join(err))


def _printed_command(stderr: str) -> str:
    return re.search(r"continue with (python -m catsac_jax\.train .*)$", stderr.strip()).group(1)


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory):
    """A run started with a relative run_dir and stopped with Ctrl-C; its hint pasted into a
    shell in the same directory, stopped again; the start command given again (refused: the
    directory exists) and that refusal's hint pasted in turn. (cwd, [the four processes])."""
    cwd = tmp_path_factory.mktemp("user")
    first = _until_trained(shlex.join(TRAIN), cwd)
    resumed = _until_trained(_printed_command(first.stderr), cwd)
    again = subprocess.run(["bash", "-c", shlex.join(TRAIN)], cwd=cwd, env=_shell_env(),
                           capture_output=True, text=True, timeout=300)
    hint = re.search(r"pick a new one, or (python -m catsac_jax\.train resume=.*)$",
                     again.stderr.strip()).group(1)
    from_hint = _until_trained(hint, cwd)  # as printed
    return cwd, [first, resumed, again, from_hint]


def test_the_printed_resume_command_runs_as_printed(stopped_run):
    cwd, (first, resumed, _, _) = stopped_run
    assert first.returncode == 130, first.stderr
    assert first.stdout.startswith(f"starting {RUN} at step 0")
    assert _printed_command(first.stderr) == f"python -m catsac_jax.train resume='{RUN}'"
    stopped_at = int(re.search(r"SIGINT at step (\d+)", first.stderr).group(1))
    assert resumed.returncode == 130, resumed.stderr
    assert resumed.stdout.startswith(f"resuming {RUN} at step {stopped_at}:")
    later = int(re.search(r"SIGINT at step (\d+)", resumed.stderr).group(1))
    assert later > stopped_at
    assert _printed_command(resumed.stderr) == _printed_command(first.stderr)
    assert (cwd / RUN / "checkpoints" / str(later)).is_dir()


def test_the_hint_of_an_existing_run_dir_resumes_it(stopped_run):
    _, (_, resumed, again, from_hint) = stopped_run
    lines = again.stderr.strip().splitlines()
    assert again.returncode == 2 and len(lines) == 1, again.stderr
    assert lines[0] == (f"error: run_dir={RUN} already exists: pick a new one, or "
                        f"python -m catsac_jax.train resume='{RUN}'")
    assert from_hint.returncode == 130, from_hint.stderr
    later = re.search(r"SIGINT at step (\d+)", resumed.stderr).group(1)
    assert from_hint.stdout.startswith(f"resuming {RUN} at step {later}:")


def _step(cwd) -> int:
    return max(int(n) for n in os.listdir(cwd / RUN / "checkpoints") if n.isdigit())


@pytest.mark.parametrize("where, typed", [
    (".", "runs/my run"),
    (".", "./runs/my run/"),
    (".", "~/runs/my run"),  # quoted in a shell, so the program expands it
    (".", "{abs}"),
    (".", "link"),  # a symlink to the run directory
    ("runs", "my run"),  # another working directory where the path still names it
    ("elsewhere", "../runs/my run"),
])
def test_resume_takes_every_form_of_a_path(stopped_run, monkeypatch, where, typed):
    cwd, _ = stopped_run
    if not (cwd / "link").exists():
        (cwd / "link").symlink_to(cwd / RUN, target_is_directory=True)
    (cwd / "elsewhere").mkdir(exist_ok=True)
    monkeypatch.setenv("HOME", str(cwd))
    monkeypatch.chdir(cwd / where)
    step = _step(cwd)  # resumed to where it is: a restore, no training
    code, out, err = main_in_process(train.main, [f"resume={typed.format(abs=cwd / RUN)}",
                                                  f"total_steps={step}"])
    assert code == 0, err
    assert f"done: step {step}," in out


def test_plot_takes_relative_and_home_paths(stopped_run, monkeypatch):
    cwd, _ = stopped_run
    monkeypatch.setenv("HOME", str(cwd))
    monkeypatch.chdir(cwd / "runs")
    assert plot.main(["my run/"]) == 0
    assert (cwd / RUN / "plots" / "learning_curves.png").is_file()
    assert plot.main(["~/link", "--out", "~/figures", "--format", "png"]) == 0
    assert sorted(os.listdir(cwd / "figures")) == ["diagnostics.png", "learning_curves.png",
                                                   "summary.md"]


def test_plot_into_a_place_it_cannot_write_is_one_line(stopped_run, capsys):
    cwd, _ = stopped_run
    (cwd / "a-file").write_text("")
    for out, why in ((cwd / "a-file", "is a file, not a directory"),
                     (cwd / "a-file" / "plots", "is not a directory"),
                     ("/proc/catsac_jax/plots", "making a directory in /proc fails")):
        assert plot.main([str(cwd / RUN), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"error: --out {out} ") and why in err[0], err


def _hinted(again: str) -> list[str]:
    """The arguments of the SIGINT hint's command, as a shell splits them."""
    line = str(stops.interrupted(signal.SIGINT, 200, again))
    return shlex.split(line.split("continue with python -m catsac_jax.train ", 1)[1])


def test_resume_hints_survive_a_shell_and_the_parser():
    """A path is taken as typed: YAML would cut `runs/exp #2` to `runs/exp` (a resume of
    another run), reject `a: b`, and turn `true` into True."""
    from catsac_jax import rundir
    from catsac_jax.config import Config, ConfigError, resolve
    from catsac_jax.host.cli import parse_args

    for path in ("runs/plain", "runs/my run", "it's/$HOME/`x`", "runs/exp #2", "runs/a: b",
                 "true", "null", "[x]", "~/runs/a"):
        args = _hinted(stops.resume_arg(path))
        assert args == [f"resume={path}"]
        assert parse_args(args)[0].resume == path
        assert parse_args([f"run_dir={path}"])[0].run_dir == path
        saved = rundir.config_yaml(Config(run_dir=path))  # and back from its config.yaml
        assert rundir.load_config(io.StringIO(saved)).run_dir == path
    assert parse_args(["run_dir="])[0].run_dir is None  # empty: the default name
    with pytest.raises(ConfigError, match="env= needs a value"):
        parse_args(["env="])
    with pytest.raises(ConfigError, match=r"run_dir=runs/\$\{x\}: '\$\{' cannot be part of a value"):
        resolve(parse_args(["run_dir=runs/${x}"])[0])  # config.yaml could not hold it


def test_a_resume_s_hints_repeat_what_its_config_yaml_does_not_record():
    """devices= and memory_check= given to a resume are not written to config.yaml (where a
    run runs is not part of it): its hints repeat them, so that they run as it did."""
    import dataclasses

    from catsac_jax.config import Config
    from catsac_jax.host.cli import parse_args
    from catsac_jax.rundir import lifecycle

    new = Config(run_dir="runs/my run", devices=1, memory_check=False)
    # a new run's values are in its config.yaml: the bare resume= keeps them
    assert lifecycle.resume_words(new, {"run_dir", "devices", "memory_check"}) == "resume='runs/my run'"
    resumed = dataclasses.replace(new, resume="runs/my run")
    given = {"resume", "devices", "memory_check", "total_steps"}
    args = _hinted(lifecycle.resume_words(resumed, given))
    assert args == ["resume=runs/my run", "devices=1", "memory_check=false"]
    cfg, keys = parse_args(args)  # as the trainer reads them
    assert (cfg.resume, cfg.devices, cfg.memory_check, keys) == ("runs/my run", 1, False,
                                                                 {"resume", "devices", "memory_check"})
    assert lifecycle.resume_words(resumed, {"resume"}) == "resume='runs/my run'"
