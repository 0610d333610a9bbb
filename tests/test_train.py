"""The trainer end to end: command line, outputs, resume, compile-once."""

import contextlib
import csv
import dataclasses
import glob
import io
import json
import os
import re
import shutil
import subprocess
import sys

import pytest

from catsac_jax import loop, provenance, rundir, train
from catsac_jax.config import Config
from catsac_jax.rundir import lifecycle
from tests.helpers import REPO, TINY, TINY_ARGS, cli, cli_env, comparable, tiny_config

pytestmark = pytest.mark.slow  # trains or launches processes (make test-fast skips)


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("cli") / "run"
    proc = cli(*TINY_ARGS, "algo=catsac", "seeds=2", "seed=3", "total_steps=400",
               f"run_dir={run_dir}")
    return proc, run_dir


def test_cli_run_writes_every_output(cli_run):
    proc, run_dir = cli_run
    assert proc.returncode == 0, proc.stderr
    assert "done: step 400" in proc.stdout
    # the compilation is a phase of its own, not a silence after the first line
    assert re.search(r"\ncompiling the training and evaluation programs \.\.\.\ncompiled in "
                     r"[\d.]+ s\nstep 100/400 ", proc.stdout), proc.stdout
    saved = rundir.load_config(run_dir / "config.yaml")
    assert (saved.seeds, saved.seed, saved.temperature, saved.curiosity) == (2, 3, "discrete", "xrnd")
    rows = list(csv.DictReader(open(run_dir / "metrics.csv")))
    assert [(int(r["step"]), int(r["seed"])) for r in rows] == [
        (s, seed) for s in (100, 200, 300, 400) for seed in (3, 4)]
    for column in ("step", "seed", "eval_return", "eval_return_std", "env_steps_per_s",
                   "critic_loss", "actor_loss", "alpha_mean", "entropy", "curiosity_mean",
                   "level_0", "alpha_level_1"):
        assert column in rows[0], column
    assert all(float(r["env_steps_per_s"]) > 0 for r in rows)
    assert glob.glob(str(run_dir / "tensorboard" / "events.out.tfevents.*"))
    assert sorted(os.listdir(run_dir / "checkpoints"), key=int) == ["0", "200", "400"]
    summary = json.load(open(run_dir / "summary.json"))
    assert summary["step"] == 400 and summary["seeds"] == 2


def test_cli_run_reproduces_the_recorded_metrics(cli_run):
    """A regression guard for refactors: the tiny CAT-SAC run's metrics.csv as recorded at
    commit 24e2ce6 (before the module split of issue 13; bitwise equal on the machine that
    recorded it). Compared to float tolerance, since another CPU may round differently."""
    _, run_dir = cli_run
    recorded = list(csv.DictReader(open(os.path.join(REPO, "tests", "data", "cli_run_metrics.csv"))))
    now = comparable(csv.DictReader(open(run_dir / "metrics.csv")))
    assert [list(r) for r in now] == [list(r) for r in recorded]  # same columns, same order
    for got, want in zip(now, recorded, strict=True):
        for column, value in want.items():
            if value == "":
                assert got[column] == "", column
            else:
                assert float(got[column]) == pytest.approx(float(value), rel=1e-5, abs=1e-6), column


def test_cli_asks_for_one_cpu_device_per_core(tmp_path):
    """Importing the package sets no XLA flag; the command line asks XLA for one host device
    per core itself (here with the test setup's device count taken out of XLA_FLAGS; its
    cheap-compile flag stays, or this one run would compile fully optimised: ~1 min more)."""
    cores = len(os.sched_getaffinity(0))
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f]
    env = dict(cli_env(), XLA_FLAGS=" ".join(flags))
    proc = subprocess.run([sys.executable, "-m", "catsac_jax.train", *TINY_ARGS, "algo=sac",
                           f"seeds={cores}", "total_steps=200", f"run_dir={tmp_path / 'run'}"],
                          capture_output=True, text=True, cwd=REPO, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert f"{cores} seed(s) on {cores} cpu device(s)" in proc.stdout
    probe = "import os, catsac_jax.train, catsac_jax.algo.learner; print(os.environ.get('XLA_FLAGS', ''))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=REPO,
                         env=env, timeout=300).stdout
    assert "device_count" not in out  # importing changed nothing


def test_help_lists_every_key():
    proc = cli("--help")
    assert proc.returncode == 0
    for f in dataclasses.fields(Config):
        shown = "sweep.<key>=" if f.name == "sweep" else f"{f.name}="
        assert f"  {shown}" in proc.stdout, f.name


def _imported_modules(importtime_stderr: str) -> set[str]:
    """The modules a `python -X importtime` process imported (its stderr's report)."""
    return {line.rsplit("|", 1)[1].strip() for line in importtime_stderr.splitlines()
            if line.startswith("import time:")}


@pytest.mark.parametrize("args,answer", [
    (["--help"], "usage: python -m catsac_jax.train"),
    (["lerning_starts=10"], "error: unknown key 'lerning_starts' (did you mean learning_starts?)"),
    (["lr=-1"], "error: lr=-1.0 must be > 0"),
    (["algo=sac", "rev=true"], "error: rev=true needs algo=catsac"),
    (["total_steps=150"], "error: total_steps=150 must be a multiple of eval_every=1000"),
])
def test_help_and_bad_arguments_are_answered_before_importing_jax(args, answer, tmp_path):
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "catsac_jax.train", *args],
                          capture_output=True, text=True, cwd=tmp_path, env=cli_env(), timeout=120)
    assert proc.returncode == (0 if args == ["--help"] else 2)
    assert answer in proc.stdout + proc.stderr
    imported = _imported_modules(proc.stderr)
    assert "catsac_jax.host.cli" in imported  # the report was read
    assert not {"jax", "brax", "mujoco", "numpy"} & imported
    assert os.listdir(tmp_path) == []


def test_help_into_a_closed_pipe_is_no_error():
    """`--help | head -1`: the reader may leave before the help is written."""
    read, write = os.pipe()
    os.close(read)  # every write now fails with EPIPE
    try:
        proc = subprocess.run([sys.executable, "-m", "catsac_jax.train", "--help"], stdout=write,
                              stderr=subprocess.PIPE, text=True, env=cli_env(), timeout=120)
    finally:
        os.close(write)
    assert proc.returncode == 0 and proc.stderr == ""


def test_arguments_answered_at_once_get_the_run_s_own_answer(tmp_path, monkeypatch, capsys):
    """The early answer and the one a run gives (`train.main`, in this process) agree, also on
    which of two bad arguments is named."""
    monkeypatch.chdir(tmp_path)
    for args in (["total_steps=150", "env=antt"], ["lr=0", "gamma=2"], ["seeds=1", "seeds=2"]):
        assert train.main(args) == 2
        in_run = capsys.readouterr().err
        proc = subprocess.run([sys.executable, "-m", "catsac_jax.train", *args], capture_output=True,
                              text=True, cwd=tmp_path, env=cli_env(), timeout=120)
        assert proc.returncode == 2 and proc.stderr == in_run, args
    assert os.listdir(tmp_path) == []


@pytest.fixture(scope="module")
def resumed_pair(tmp_path_factory):
    """An uninterrupted 500-step run, and the same run stopped at 300 and resumed."""
    base = tmp_path_factory.mktemp("resume")
    cfg = tiny_config(algo="catsac", seeds=2, total_steps=500, **TINY)
    traces = {"chunk": 0, "evaluate": 0}
    real_chunk, real_eval = loop.train_chunk, loop.evaluate

    def counting(name, fn):
        def wrapped(*args):
            traces[name] += 1
            return fn(*args)
        return wrapped

    loop.train_chunk, loop.evaluate = counting("chunk", real_chunk), counting("evaluate", real_eval)
    try:
        full = train.run(dataclasses.replace(cfg, run_dir=str(base / "full")), progress=False)
    finally:
        loop.train_chunk, loop.evaluate = real_chunk, real_eval
    part = train.run(dataclasses.replace(cfg, total_steps=300, run_dir=str(base / "part")),
                     progress=False)
    # A kill after the last checkpoint leaves rows past it; resume must replace them.
    with open(base / "part" / "metrics.csv", "a") as fh:
        fh.write("350,0,999,0,0\n")
    # As if the first segment had trained with another commit: the resume says so.
    record = base / "part" / provenance.FILE
    started = json.loads(record.read_text())
    record.write_text(json.dumps(dict(started, commit="f" * 40)) + "\n")
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        resumed = train.run(Config(resume=str(base / "part"), total_steps=500), progress=False)
    return full, part, resumed, traces, (started, stderr.getvalue())


def test_stop_and_resume_equals_uninterrupted(resumed_pair):
    full, part, resumed, *_ = resumed_pair
    assert part.step == 300 and resumed.step == 500
    on_disk = lambda r: comparable(list(csv.DictReader(open(os.path.join(r.run_dir, "metrics.csv")))))  # noqa: E731
    assert on_disk(resumed) == on_disk(full)  # bitwise: the CSV holds float reprs
    assert len(on_disk(full)) == 10
    saved = rundir.load_config(os.path.join(resumed.run_dir, "config.yaml"))
    assert saved == dataclasses.replace(rundir.load_config(os.path.join(full.run_dir, "config.yaml")),
                                        run_dir=resumed.run_dir)  # total_steps=500 recorded
    assert json.load(open(os.path.join(resumed.run_dir, "summary.json")))["step"] == 500


def test_resume_that_extends_rewrites_config_and_drops_the_old_summary(tmp_path):
    cfg = Config(env="fast", total_steps=300, checkpoint_every=100, run_dir=str(tmp_path))
    (tmp_path / "config.yaml").write_text(rundir.config_yaml(cfg))
    (tmp_path / "summary.json").write_text('{"step": 300}')
    resumed = dataclasses.replace(cfg, total_steps=500, checkpoint_every=200, devices=1,
                                  memory_check=False, resume=str(tmp_path))
    lifecycle.record_resume(str(tmp_path), resumed, 300)
    # The run's extent is recorded; where it runs (devices, resume) is not part of the run.
    assert rundir.load_config(tmp_path / "config.yaml") == dataclasses.replace(
        cfg, total_steps=500, checkpoint_every=200)
    assert not (tmp_path / "summary.json").exists()  # unfinished until step 500
    assert not (tmp_path / "config.yaml.tmp").exists()


def test_a_resume_that_cannot_be_recorded_stops_in_one_line_before_training(tmp_path):
    from catsac_jax.host.stops import RunStopped

    cfg = Config(env="fast", total_steps=300, run_dir=str(tmp_path))
    (tmp_path / "config.yaml").write_text(rundir.config_yaml(cfg))
    (tmp_path / provenance.FILE).mkdir()  # its append fails (as a full disk's would)
    with pytest.raises(RunStopped) as stopped:
        lifecycle.record_resume(str(tmp_path), dataclasses.replace(cfg, total_steps=500,
                                                                    resume=str(tmp_path)), 300)
    message = str(stopped.value)
    assert stopped.value.exit_code == 1 and "\n" not in message
    assert "nothing was trained and the checkpoint at step 300 is intact" in message
    # not a bare resume=: its total_steps=500 is not recorded
    assert message.endswith("then run the same command again")
    assert rundir.load_config(tmp_path / "config.yaml") == cfg  # untouched


def test_resume_of_a_finished_run_keeps_its_summary(tmp_path):
    cfg = Config(env="fast", total_steps=300, run_dir=str(tmp_path))
    (tmp_path / "config.yaml").write_text(rundir.config_yaml(cfg))
    (tmp_path / "summary.json").write_text('{"step": 300}')
    before = (tmp_path / "config.yaml").stat().st_mtime_ns
    lifecycle.record_resume(str(tmp_path), dataclasses.replace(cfg, resume=str(tmp_path)), 300)
    assert (tmp_path / "summary.json").read_text() == '{"step": 300}'
    assert (tmp_path / "config.yaml").stat().st_mtime_ns == before  # nothing to record


def test_each_start_and_resume_records_its_code_and_other_code_is_said(resumed_pair):
    full, _, resumed, _, (started, stderr) = resumed_pair
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True,
                          text=True).stdout.strip()
    assert started["event"] == "start" and started["step"] == 0
    assert (started["commit"], started["changes"]) == (head, provenance.changes())
    assert started["devices"] >= 1 and started["backend"] == "cpu"
    assert [(line["event"], line["step"]) for line in provenance.read(full.run_dir)] == [("start", 0)]
    lines = provenance.read(resumed.run_dir)
    assert [(line["event"], line["step"], line["commit"]) for line in lines] == [
        ("start", 0, "f" * 40), ("resume", 300, head)]
    warnings = [line for line in stderr.splitlines() if line.startswith("warning: ")]
    assert warnings == [f"warning: the checkpoint at step 300 was trained with commit "
                        f"{provenance.code_text(lines[0])} and this resume runs "
                        f"{provenance.code_text(lines[1])}: its results from here on come from "
                        f"other code ({provenance.FILE} in the run directory lists each segment's)"]


def test_a_resume_whose_record_cannot_be_written_stops_in_one_line(resumed_pair, tmp_path, capsys):
    _, _, resumed, *_ = resumed_pair
    copy = tmp_path / "run"
    shutil.copytree(resumed.run_dir, copy)
    (copy / provenance.FILE).unlink()
    (copy / provenance.FILE).mkdir()  # neither readable nor appendable
    assert train.main([f"resume={copy}"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: the resume could not be recorded in {copy}")
    assert err[0].endswith("then run the same command again")  # with its own overrides
    assert (copy / "summary.json").exists()  # the finished run as it was


def test_chunk_and_evaluation_compile_once(resumed_pair):
    full, _, _, traces, _ = resumed_pair
    assert full.step == 500  # five chunks, five evaluations
    assert traces == {"chunk": 1, "evaluate": 1}
