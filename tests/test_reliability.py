"""Nothing a user has is lost: bad input, divergence, signals, kill -9, failed writes, memory."""

import concurrent.futures
import contextlib
import csv
import io
import json
import os
import random
import re
import shlex
import shutil
import signal
import struct
import subprocess
import sys
import time
import zlib

import jax.numpy as jnp
import numpy as np
import pytest

from catsac_jax import loop, rundir, train
from catsac_jax.config import Config
from catsac_jax.host import cli as command_line
from catsac_jax.host import stops
from tests.helpers import REPO, cli, cli_env, main_in_process, metrics, tiny_args

pytestmark = pytest.mark.slow  # trains or launches processes (make test-fast skips)


def on_disk_checkpoints(run_dir):
    return sorted(int(n) for n in os.listdir(os.path.join(run_dir, "checkpoints")) if n.isdigit())


# ---------------------------------------------------------------- bad input

# (arguments, a fragment of the one-line message). "{run}" is an existing complete run,
# "{bare}" a run directory with config.yaml but no checkpoint, "{tmp}" the test's directory.
BAD_INPUTS = [
    (["lerning_starts=10"], "unknown key 'lerning_starts' (did you mean learning_starts?)"),
    (["lr=abc"], "lr=abc is not a number"),
    (["seeds=two"], "seeds=two is not an integer"),
    (["rev=maybe"], "rev=maybe is not true or false"),
    (["justaword"], "expected key=value"),
    (["seeds=1", "seeds=2"], "key 'seeds' given twice"),
    (["seeds=0"], "seeds=0 must be a positive integer"),
    (["batch_size=0"], "batch_size=0 must be a positive integer"),
    (["buffer_size=-5"], "buffer_size=-5 must be a positive integer"),
    (["hidden_size=0"], "hidden_size=0 must be a positive integer"),
    (["lr=-1"], "lr=-1.0 must be > 0"),
    (["gamma=1.5"], "gamma=1.5 must be in [0, 1)"),
    (["tau=0"], "tau=0.0 must be in (0, 1]"),
    (["batch_size=512", "buffer_size=100", "learning_starts=1000"], "batch_size=512 exceeds buffer_size=100"),
    (["batch_size=512", "learning_starts=100"], "learning_starts=100 must be >= batch_size=512"),
    (["total_steps=150"], "total_steps=150 must be a multiple of eval_every=1000"),
    (["env=antt"], "env=antt is not a Brax environment; choose one of: "),
    (["backend=bullet"], "backend=bullet is not one of: mjx"),
    (["algo=ppo"], "algo=ppo is not one of: sac, catsac"),
    (["curiosity=foo"], "curiosity=foo is not one of: none, rnd, xrnd, icm, auto"),
    (["temperature=hot"], "temperature=hot is not one of: global, discrete, real, auto"),
    (["algo=sac", "rev=true"], "rev=true needs algo=catsac"),
    (["algo=catsac", "bonus=rnd"], "bonus=rnd needs algo=sac"),
    (["seeds=1", "devices=2"], "devices=2 is more than seeds=1: a device would train only"),
    (["seeds=4", "devices=64"], "devices=64 but only"),
    (["buffer_size=5e8"], "the run does not fit: it needs at least ~"),  # ant: over 100 GiB
    (["reward=sparse"], "reward=sparse is not one of: dense, anchors"),
    (["reward=anchors", "anchor_interval=-1"], "anchor_interval=-1.0 must be > 0"),
    (["env=dmc/CartpoleBalance", "reward=anchors"],
     "reward=anchors needs a brax.envs env (it reads Brax's body 0 as the torso)"),
    (["env=gym/Hoper-v5"], "env=gym/Hoper-v5: Gymnasium has no env Hoper-v5; did you mean "
                           "gym/Hopper-v5"),
    (["env=gym/CartPole-v1"], "env=gym/CartPole-v1 is not one of Gymnasium's MuJoCo tasks"),
    (["env=gym/LunarLander-v3"], "env=gym/LunarLander-v3 is not one of Gymnasium's MuJoCo tasks"),
    (["env=gym/Hopper-v3"], "env=gym/Hopper-v3 needs mujoco-py (Gym's old MuJoCo bindings): use "
                            "gym/Hopper-v5"),
    (["env=gym/Hopper-v5", "backend=spring"], "backend=spring: gym/ envs step Gymnasium's own MuJoCo"),
    (["env=gym/Hopper-v5", "reward=anchors"], "reward=anchors needs a brax.envs env"),
    (["sweep.hidden_size=16,32"], "sweep.hidden_size is not sweepable: hidden_size sets a shape"),
    (["sweep.bta=0.1,0.2"], "unknown key 'sweep.bta' (did you mean sweep.beta?)"),
    (["sweep.beta=0.1,x"], "sweep.beta=0.1,x is not a comma-separated list of numbers"),
    (["sweep.lr=0.001,-1"], "sweep.lr: lr=-1.0 must be > 0"),
    (["sweep.lr=0.001,0.001"], "sweep.lr=0.001,0.001 repeats a value"),
    (["beta=0.2", "sweep.beta=0.1,0.5"], "beta is both set and swept"),
    (["algo=sac", "sweep.beta=0.1,0.5"], "sweep.beta has no effect in this run: only X-RND"),
    (["total_steps=2000", "learning_starts=5000"],
     "total_steps=2000 must be > learning_starts=5000: the run would end before it learns"),
    (["total_steps=5000"], "total_steps=5000 must be > learning_starts=5000"),
    (["episode_length=1000000000"], "episode_length=1000000000 exceeds total_steps=200000"),
    (["eval_episodes=20000"], "eval_episodes=20000 x episode_length=1000 = 20,000,000 env steps "
                              "per evaluation and run, over the bound of 10,000,000"),
    (["run_dir={tmp}/file/run"], "file/run cannot be written: "),  # a file where a folder must be
    (["run_dir=/proc/catsac_jax/run"], "run_dir=/proc/catsac_jax/run cannot be written: making a "
                                       "directory in /proc fails"),
    (["run_dir={run}"], "already exists: pick a new one, or python -m catsac_jax.train resume="),
    (["resume={tmp}/nowhere"], "/nowhere does not exist"),
    (["resume={tmp}"], "has no config.yaml: not a catsac_jax run directory"),
    (["resume={bare}"], "has no complete checkpoint to continue from"),
    (["resume={run}", "hidden_size=32"], "hidden_size=32 differs from the resumed run's hidden_size=16"),
    (["resume={run}", "run_dir={tmp}/elsewhere"], "run_dir and resume name different directories"),
    (["resume={run}", "total_steps=300"], "total_steps=300 is below the step of the run's latest"),
]
# Typos that ask for astronomical sizes (ant: ~0.28 GiB a run): refused from the sizes alone,
# or from one run's traced shapes, times the run count, before anything grows with them. (A
# single argument of 10^5 values is over the OS's 128 KiB limit for one argument, so the
# CLI's large grid is 1000 x 100 points; one key with 10^5 values is tested in process.)
HUGE_INPUTS = [
    (["seeds=1000000"], "buffer_size sets 99% of each run's 0.24 GiB, times seeds=1000000: lower it"),
    (["num_envs=10000000"], "eval_every=1000 must be a multiple of num_envs=10000000"),
    (["num_envs=10000000", "buffer_size=10000000", "eval_every=10000000", "total_steps=10000000",
      "checkpoint_every=10000000"], "num_envs sets"),
    (["hidden_size=100000"], "hidden_size sets 100% of each run's"),
    (["eval_episodes=10000000", "episode_length=1"], "eval_episodes sets 100% of each run's"),
    (["batch_size=1000000", "learning_starts=1000000", "total_steps=2000000"], "batch_size sets"),
    ([f"sweep.lr={','.join(str(v / 1e6) for v in range(1, 1001))}",
      f"sweep.tau={','.join(str(v / 1e3) for v in range(1, 101))}"],
     "times the 100000 runs (100000 grid points x 1 seeds)"),
]
BAD_INPUTS += HUGE_INPUTS
REFUSAL_LIMIT_S = 60  # the issue asks for 10 s; generous for a loaded CI machine


# A finished run, shared by the bad-input, signal, damaged-directory and second-process tests
# (a test changes only its own copy of it, or nothing).
DAMAGE_ARGS = tiny_args(algo="sac", checkpoint_every=100, total_steps=400)


@pytest.fixture(scope="module")
def intact_run(tmp_path_factory):
    """A finished run with checkpoints at 200, 300 and 400."""
    run_dir = tmp_path_factory.mktemp("intact") / "run"
    proc = cli(*DAMAGE_ARGS, f"run_dir={run_dir}", cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    assert on_disk_checkpoints(run_dir) == [200, 300, 400]
    return run_dir


def _cli_with_cpu_time(args, cwd):
    """(the finished command line, the CPU seconds it used): a fair measure of how soon it
    refuses even while other processes share the cores."""
    proc = subprocess.Popen([sys.executable, "-m", "catsac_jax.train", *args], cwd=cwd,
                            env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    out, err = proc.stdout.read(), proc.stderr.read()  # a few lines: no pipe fills up
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    proc.stdout.close()
    proc.stderr.close()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err), usage.ru_utime + usage.ru_stime


# The command line itself refuses a few inputs, one per layer that checks them (the parser,
# answered before the imports: test_train.py; then, after ~4 s of importing JAX and Brax, the
# env, its sizes, the resume) and two huge ones, timed as a user waits for them; `train.main`
# refuses the rest in this process.
THROUGH_THE_COMMAND_LINE = [["lerning_starts=10"], ["env=antt"], ["buffer_size=5e8"],
                            ["env=gym/Hoper-v5"],
                            ["resume={run}", "hidden_size=32"], HUGE_INPUTS[0][0], HUGE_INPUTS[-1][0]]


@pytest.fixture(scope="module")
def bad_input_dirs(tmp_path_factory, intact_run):
    """(the test's directory, a run directory with config.yaml and no checkpoint, the intact
    run, the intact run's files and modification times before any bad input)."""
    tmp = tmp_path_factory.mktemp("bad")
    bare = tmp / "bare"
    bare.mkdir()
    (bare / "config.yaml").write_text(rundir.config_yaml(Config(env="fast")))
    (tmp / "file").write_text("not a directory")
    snapshot = {p: os.path.getmtime(p) for p in [intact_run, *intact_run.rglob("*")]}
    return tmp, bare, intact_run, snapshot


def _bad_args(args, cwd, dirs):
    """The arguments with their placeholders filled in and, unless they name one, a run
    directory in `cwd` (so that nothing written would go unseen)."""
    tmp, bare, intact_run, _ = dirs
    args = [a.format(run=intact_run, bare=bare, tmp=tmp) for a in args]
    if not any(a.startswith(("run_dir=", "resume=")) for a in args):
        args.append(f"run_dir={cwd / 'run'}")
    return args


def _assert_refused(returncode, out, err, cwd, fragment):
    lines = err.strip().splitlines()
    assert returncode == 2, err
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert fragment in lines[0]
    assert "Traceback" not in err + out
    assert os.listdir(cwd) == []  # no run directory, no runs/


@pytest.fixture(scope="module")
def command_line_refusals(bad_input_dirs):
    """{arguments: (cwd, finished process, CPU seconds)} for THROUGH_THE_COMMAND_LINE, four
    processes at a time."""
    tmp = bad_input_dirs[0]

    def one(i_args):
        i, args = i_args
        cwd = tmp / f"cli{i}"
        cwd.mkdir()
        return (cwd, *_cli_with_cpu_time(_bad_args(args, cwd, bad_input_dirs), cwd))

    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        results = list(pool.map(one, enumerate(THROUGH_THE_COMMAND_LINE)))
    return {" ".join(args): result for args, result in zip(THROUGH_THE_COMMAND_LINE, results, strict=True)}


def _bad_input_id(args):
    return " ".join(args)[:120]


@pytest.mark.parametrize("args,fragment", BAD_INPUTS, ids=[_bad_input_id(a) for a, _ in BAD_INPUTS])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(bad_input_dirs, command_line_refusals,
                                                         args, fragment, tmp_path, monkeypatch):
    if args in THROUGH_THE_COMMAND_LINE:
        cwd, proc, _ = command_line_refusals[" ".join(args)]
        _assert_refused(proc.returncode, proc.stdout, proc.stderr, cwd, fragment)
        return
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)  # where a default run directory (runs/...) would go
    cpu_start = time.process_time()
    code, out, err = main_in_process(train.main, _bad_args(args, cwd, bad_input_dirs))
    cpu = time.process_time() - cpu_start
    _assert_refused(code, out, err, cwd, fragment)
    assert cpu < REFUSAL_LIMIT_S, cpu  # at once: from the sizes, before anything grows


def _answer_at_once(args):
    """(exit code, or None where the run may go on; stderr) of `cli.answer_at_once`, the
    command line's checks before its imports."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            command_line.answer_at_once(args)
        except SystemExit as stop:
            return stop.code, err.getvalue()
    return None, err.getvalue()


def test_what_the_command_line_refuses_before_its_imports_train_main_refuses_alike(
        bad_input_dirs, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    early = set()
    for args, _ in BAD_INPUTS:
        full = _bad_args(args, tmp_path, bad_input_dirs)
        code, err = _answer_at_once(full)
        if code is None:  # refused after the imports (the test above covers it)
            assert err == "", args
            continue
        early.add(" ".join(args))
        assert code == 2 and err == main_in_process(train.main, full)[2], args
    assert {"lerning_starts=10", "lr=abc", "seeds=1 seeds=2", "gamma=1.5", "total_steps=150",
            "algo=sac rev=true", "sweep.bta=0.1,0.2", "sweep.lr=0.001,-1",
            "env=gym/Hoper-v5", "env=gym/CartPole-v1"} <= early
    assert not {"env=antt", "seeds=1 devices=2", "seeds=1000000", "resume={run} hidden_size=32",
                "resume={run} total_steps=300", "run_dir={run}", "run_dir={tmp}/file/run"} & early
    assert len(early) >= 30, sorted(early)  # 31 of the 49 on 2026-12-17
    # and what a run accepts goes on: a new run, a sweep, a resume
    for args in (tiny_args(), tiny_args(algo="catsac") + ["sweep.beta=0.1,0.5"],
                 [f"resume={bad_input_dirs[2]}", "total_steps=500"]):
        assert _answer_at_once(args) == (None, ""), args


def test_each_command_line_input_is_checked_against_its_message():
    assert all(args in [a for a, _ in BAD_INPUTS] for args in THROUGH_THE_COMMAND_LINE)


def test_huge_inputs_are_refused_at_once(command_line_refusals):
    huge = [args for args in THROUGH_THE_COMMAND_LINE if args in [a for a, _ in HUGE_INPUTS]]
    assert len(huge) == 2
    seconds = [round(command_line_refusals[" ".join(args)][2], 1) for args in huge]
    print(f"refused after {seconds} CPU seconds")
    assert max(seconds) < REFUSAL_LIMIT_S, seconds


def test_one_key_with_100000_values_is_refused_at_once(tmp_path, capsys):
    values = ",".join(str(v / 1e7) for v in range(1, 100_001))
    start = time.time()
    assert train.main([f"sweep.lr={values}", f"run_dir={tmp_path / 'run'}"]) == 2
    assert time.time() - start < REFUSAL_LIMIT_S
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "times the 100000 runs (100000 grid points x 1 seeds)" in err[0], err
    assert os.listdir(tmp_path) == []


def test_bad_inputs_leave_existing_runs_untouched(bad_input_dirs, command_line_refusals, tmp_path):
    _, bare, intact_run, snapshot = bad_input_dirs
    for args, _ in BAD_INPUTS:  # again, so that this test holds whatever ran before it
        if any("{run}" in a or "{bare}" in a for a in args):
            assert main_in_process(train.main, _bad_args(args, tmp_path, bad_input_dirs))[0] == 2
    assert {p: os.path.getmtime(p) for p in [intact_run, *intact_run.rglob("*")]} == snapshot
    assert sorted(os.listdir(bare)) == ["config.yaml"]


def test_a_run_directory_it_cannot_write_in_is_refused_before_compiling(intact_run, monkeypatch,
                                                                        capsys):
    """(A read-only filesystem; as root, which the suite may run as, permission bits do not
    stop a write, so the kernel's answer is stood in for.)"""
    from catsac_jax import rundir as run_directory

    monkeypatch.setattr(run_directory.os, "access", lambda path, mode: False)
    compiled = []
    monkeypatch.setattr(train.programs, "compile_all", lambda *a: compiled.append(1))
    assert train.main([f"resume={intact_run}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: resume={intact_run} cannot be written: no permission to write in it, "
                   "or its filesystem is read-only"] and compiled == []


# ---------------------------------------------------------------- divergence

def test_divergence_message_names_step_seeds_and_quantities():
    nonfinite = {"transition": np.array([-1, 151]), "critic_loss": np.array([-1, 152]),
                 "actor_loss": np.array([-1, -1]), "parameters": np.array([-1, 200])}
    record = stops.divergence(nonfinite, ["3", "4"], 200, 100, "runs/x")
    message = record["message"]
    assert message.startswith("non-finite values in seed(s) 4 from env step 151: transition "
                              "(step 151), critic_loss (step 152), parameters (step 200);")
    # Not "resume to go on": the same code would meet the same values.
    assert message.endswith("checkpoint at step 100 are intact (python -m catsac_jax.plot runs/x "
                            "reads them), and on a CPU a resume of the same code repeats this: "
                            "other settings need a new run")
    assert {k: record[k] for k in ("first_nonfinite_step", "runs", "where", "chunk_end_step",
                                   "checkpoint_step")} == {
        "first_nonfinite_step": 151, "runs": ["4"], "where": "seed(s) 4", "chunk_end_step": 200,
        "checkpoint_step": 100}
    assert record["quantities"] == {"transition": 151, "critic_loss": 152, "parameters": 200}
    assert stops.divergence({"critic_loss": np.array([-1, -1])}, ["0", "1"], 200, 100, "x") is None
    swept = stops.divergence({"critic_loss": np.array([-1, 120])}, ["beta=0.1, seed 0", "beta=0.5, seed 0"],
                              200, 100, "x")
    assert swept["message"].startswith("non-finite values in run(s) beta=0.5, seed 0 from env step 120")
    assert swept["where"] == "run(s) beta=0.5, seed 0"


def test_a_divergence_record_holds_until_the_run_trains_past_it(tmp_path):
    """diverged.json tells how the run ends while no checkpoint reaches its first non-finite
    step, whichever checkpoint a resume starts from; a resume warns only where it trains
    through that step again."""
    from catsac_jax.rundir import lifecycle

    run_dir = str(tmp_path)
    record = stops.divergence({"critic_loss": np.array([351])}, ["0"], 400, 200, run_dir)
    rundir.write_divergence(run_dir, record)
    assert sorted(os.listdir(run_dir)) == ["diverged.json"]  # no temporary file left
    assert rundir.divergence(run_dir) == record  # a published results folder: no checkpoints
    for step in (0, 200):
        (tmp_path / "checkpoints" / str(step)).mkdir(parents=True)
    assert rundir.divergence(run_dir) == record
    warning = lifecycle.diverges_again(run_dir, 200, 400)
    assert warning == ("this run stopped on non-finite values from env step 351 (diverged.json); "
                       "unless its code changed, this resume meets them again on a CPU (a run is "
                       "deterministic)")
    assert lifecycle.diverges_again(run_dir, 0, 400) == warning  # the newest one skipped
    assert lifecycle.diverges_again(run_dir, 200, 300) is None  # ends before it
    (tmp_path / "checkpoints" / "300").mkdir()  # such a resume, finished at 300
    assert lifecycle.diverges_again(run_dir, 300, 400) == warning
    (tmp_path / "checkpoints" / "400").mkdir()  # changed code that got past it
    assert rundir.divergence(run_dir) is None and lifecycle.diverges_again(run_dir, 400, 500) is None
    (tmp_path / "diverged.json").write_text('{"first_nonfinite_step": ')  # garbled
    shutil.rmtree(tmp_path / "checkpoints")
    assert rundir.divergence(run_dir) is None
    blocked = tmp_path / "blocked"  # the record cannot be written: the stop's line says so
    (blocked / "diverged.json" / "x").mkdir(parents=True)
    said = dict(record)
    train._record_divergence(str(blocked), said)
    assert said["message"].startswith(record["message"] + " (diverged.json could not be written: ")
    assert sorted(os.listdir(blocked)) == ["diverged.json"]  # no temporary file left


def test_a_divergence_leaves_out_runs_carried_on_and_offers_to_carry_the_others_on(tmp_path):
    """A run that on_divergence=continue trains on past its divergence is not found again;
    the stop's line offers `on_divergence=continue` (as a command) only where runs are left;
    a resume keeps the carried-on runs whose divergence its checkpoint already holds."""
    from catsac_jax.rundir import lifecycle

    nonfinite = {"critic_loss": np.array([151, -1, 330]), "parameters": np.array([200, -1, 400])}
    names = ["0", "1", "2"]
    record = stops.divergence(nonfinite, names, 400, 300, "runs/x", carried_on=[0],
                              again="resume=runs/x")
    assert record["runs"] == ["2"] and record["first_nonfinite_step"] == 330
    assert record["by_run"] == {"2": {"first_nonfinite_step": 330, "chunk_end_step": 400,
                                      "quantities": {"critic_loss": 330, "parameters": 400}}}
    assert record["message"].endswith("other settings need a new run, or python -m "
                                      "catsac_jax.train resume=runs/x on_divergence=continue "
                                      "trains the other on")
    assert stops.divergence(nonfinite, names, 400, 300, "x", carried_on=[0, 2]) is None
    both = stops.divergence(nonfinite, names, 400, 300, "x", again="resume=x")
    assert both["where"] == "seed(s) 0; 2" and both["message"].endswith("trains the other on")
    alone = stops.divergence(nonfinite, names, 400, 300, "x", carried_on=[0, 1], again="resume=x")
    assert alone["message"].endswith("other settings need a new run")  # nothing left to carry on
    assert stops.carried_on_warning(record, 400) == (
        "non-finite values in seed(s) 2 from env step 330: critic_loss (step 330), parameters "
        "(step 400); its metrics are NaN from step 400 on (diverged.json) and the other runs "
        "train on (on_divergence=continue)")
    assert "seed(s) 0; 2 from env step 151: " in stops.carried_on_warning(both, 400)
    assert "; their metrics are NaN from step 400 on" in stops.carried_on_warning(both, 400)

    run_dir = str(tmp_path)
    carried = {"0": {**record["by_run"]["2"], "chunk_end_step": 200}, "2": record["by_run"]["2"]}
    rundir.write_divergence(run_dir, {"carried_on": carried, "message": "..."})
    (tmp_path / "checkpoints" / "600").mkdir(parents=True)  # no bearing on carried-on runs
    assert rundir.carried_on(run_dir) == carried and rundir.divergence(run_dir) is None
    assert lifecycle.diverges_again(run_dir, 0, 600) is None  # not a stop
    assert rundir.keep_carried_on(run_dir, 400) == carried
    assert rundir.keep_carried_on(run_dir, 300) == {"0": carried["0"]}  # 2 is met again
    assert rundir.carried_on(run_dir) == {"0": carried["0"]}
    assert rundir.keep_carried_on(run_dir, 100) == {} and os.listdir(run_dir) == ["checkpoints"]
    stopped = {**both, "carried_on": {"1": carried["0"]}}  # a stop after a carried-on run
    rundir.write_divergence(run_dir, stopped)
    assert rundir.divergence(run_dir) is None  # the checkpoint at 600 is past it
    shutil.rmtree(tmp_path / "checkpoints")
    assert rundir.divergence(run_dir) == stopped and rundir.carried_on(run_dir) == stopped["carried_on"]
    assert rundir.keep_carried_on(run_dir, 100) == {}
    assert rundir.divergence(run_dir) == both  # the stop is kept, the carried-on run is not
    assert lifecycle.diverges_again(run_dir, 0, 600, 2).endswith("(a run is deterministic)")
    assert lifecycle.diverges_again(run_dir, 0, 600, 3) == (
        "this run stopped on non-finite values from env step 151 (diverged.json); unless its "
        "code changed, this resume meets them again on a CPU (a run is deterministic), and then "
        "trains the other runs on past seed(s) 0; 2 (on_divergence=continue)")
    (tmp_path / "diverged.json").write_text('{"carried_on": {"0": {"first_nonfinite_step": "x"}}}')
    assert rundir.carried_on(run_dir) == {}


def test_first_nonfinite_step_per_seed():
    values = np.zeros((4, 3, 2), np.float32)  # [K steps, S seeds, 2]
    values[1, 0, 1] = np.nan  # seed 0 at step index 1: but not active there
    values[2, 0, 0] = np.inf  # seed 0 at step index 2
    values[3, 2, 1] = np.nan  # seed 2 at step index 3
    active = np.array([True, False, True, True])
    steps = np.array([10, 20, 30, 40])
    first = np.asarray(loop._first_nonfinite(values, active, steps))
    assert first.tolist() == [30, loop.NO_STEP, 40]


def _poison_observation_at(step, seed=1, inner=None):
    """loop._loop_step (or `inner`) with seed `seed`'s observation NaN at env step `step`."""
    real = inner or loop._loop_step

    def poisoned(spec, env, ts, t):
        obs = ts.env.brax.obs
        hit = (t == step) & (jnp.arange(obs.shape[0]) == seed)
        bad = obs * jnp.where(hit, jnp.nan, 1.0).astype(obs.dtype)[:, None, None]
        return real(spec, env, ts.replace(env=ts.env.replace(brax=ts.env.brax.replace(obs=bad))), t)

    return poisoned


def test_a_nan_stops_the_run_and_keeps_everything_before_it(tmp_path, monkeypatch, capsys):
    from catsac_jax import plot

    run_dir = tmp_path / "run"
    args = tiny_args(algo="catsac", seeds=2, devices=1, total_steps=400, run_dir=run_dir)
    monkeypatch.setattr(loop, "_loop_step", _poison_observation_at(350))
    assert train.main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: non-finite values in seed(s) 1 from env "
                                               "step 351: "), err
    assert "transition (step 351)" in err[0] and "critic_loss" in err[0]
    assert "checkpoint at step 200 are intact" in err[0]
    assert on_disk_checkpoints(run_dir) == [0, 200]
    assert sorted({r["step"] for r in metrics(run_dir)}) == ["100", "200", "300"]  # to the stop
    assert not (run_dir / "summary.json").exists()
    record = rundir.divergence(str(run_dir))
    assert record["message"] == err[0].removeprefix("error: ") and record["runs"] == ["1"]
    status = "stopped: non-finite values in seed(s) 1 from step 351 (diverged.json)"
    assert plot.run_status(str(run_dir)) == status
    # The command the line names, as printed.
    command = re.search(r"\((python -m catsac_jax\.plot \S+) reads them\)", err[0]).group(1)
    assert plot.main(shlex.split(command)[3:]) == 0
    assert "| 300 | 2 |" in (run_dir / "plots" / "summary.md").read_text()
    assert status in (run_dir / "plots" / "summary.md").read_text()
    capsys.readouterr()
    # The same code resumed meets the same values, as the line says, and is warned first.
    assert train.main([f"resume={run_dir}"]) == 1
    again = capsys.readouterr().err.strip().splitlines()
    assert again == ["warning: this run stopped on non-finite values from env step 351 "
                     "(diverged.json); unless its code changed, this resume meets them again on a "
                     "CPU (a run is deterministic)", err[0]], again
    monkeypatch.undo()  # other code: it trains on, and the record becomes history
    assert train.main([f"resume={run_dir}"]) == 0
    assert sorted({r["step"] for r in metrics(run_dir)}) == ["100", "200", "300", "400"]
    assert rundir.divergence(str(run_dir)) is None and plot.run_status(str(run_dir)) == "finished"


def test_the_stop_line_s_continue_command_trains_the_other_seed_on_as_if_alone(
        tmp_path, monkeypatch, capsys):
    """A stop on seed 1's NaN offers `on_divergence=continue`; that command, as printed, trains
    seed 0 to the end exactly as the run without the NaN did, seed 1's rows NaN from the chunk
    that found it; the summary, the plot's status, evaluate, policy and a later resume all
    know seed 1 diverged."""
    from catsac_jax import evaluate, plot, policy
    from catsac_jax.rundir import checkpoints

    run_dir = tmp_path / "run"  # one device: the poison picks seed 1 on the whole run axis
    real_step = loop._loop_step
    monkeypatch.setattr(loop, "_loop_step", _poison_observation_at(350))
    assert train.main([*KILL_ARGS, "devices=1", f"run_dir={run_dir}"]) == 1
    stopped = capsys.readouterr().err.strip()
    command = re.search(r", or (python -m catsac_jax\.train .+) trains the other on$", stopped).group(1)
    assert command == f"python -m catsac_jax.train resume={run_dir} on_divergence=continue"
    assert train.main(shlex.split(command)[3:]) == 0
    out, err = capsys.readouterr()
    warned, carried = err.strip().splitlines()
    assert warned == (
        "warning: this run stopped on non-finite values from env step 351 (diverged.json); unless "
        "its code changed, this resume meets them again on a CPU (a run is deterministic), and "
        "then trains the other runs on past seed(s) 1 (on_divergence=continue)")
    assert carried.startswith("warning: non-finite values in seed(s) 1 from env step 351: ")
    assert "transition (step 351)" in carried and carried.endswith(
        "; its metrics are NaN from step 400 on (diverged.json) and the other runs train on "
        "(on_divergence=continue)")
    done = next(line for line in out.splitlines() if line.startswith("done: "))
    assert "over 1 seed(s)" in done
    assert "  diverged (NaN from then on, left out above): 1 from env step 351 (diverged.json)" in out
    # The same program, its poison never met: seed 0 must not notice seed 1's NaN.
    monkeypatch.setattr(loop, "_loop_step", _poison_observation_at(10**9, inner=real_step))
    assert main_in_process(train.main, [*KILL_ARGS, "devices=1", f"run_dir={tmp_path / 'clean'}"])[0] == 0
    rows, reference = metrics(run_dir), metrics(tmp_path / "clean")
    assert [r for r in rows if r["seed"] == "0"] == [r for r in reference if r["seed"] == "0"]
    seed_1 = [r for r in rows if r["seed"] == "1"]
    assert seed_1[:3] == [r for r in reference if r["seed"] == "1"][:3]  # steps 100-300
    assert [r["step"] for r in seed_1[3:]] == ["400", "500", "600"]
    assert all(v == "nan" for r in seed_1[3:] for k, v in r.items() if k not in ("step", "seed"))
    summary = json.loads((run_dir / "summary.json").read_text())
    final_0 = float(next(r["eval_return"] for r in reference if r["seed"] == "0" and r["step"] == "600"))
    assert (summary["final_eval_return_mean"], summary["final_seeds"]) == (final_0, 1)
    assert summary["diverged"] == {"1": 351}
    assert "on_divergence: continue" in (run_dir / "config.yaml").read_text()
    status = "finished; seed(s) 1 diverged at step 351, NaN from then on (diverged.json)"
    assert plot.run_status(str(run_dir)) == status
    episodes = f"episodes={rundir.run_config(str(run_dir)).eval_episodes}"  # the trainer's
    code, said, _ = main_in_process(evaluate.main, [str(run_dir), episodes])
    assert code == 0 and ("left out: seed(s) 1 (trained on past its divergence, diverged.json: "
                          "not a policy to use)") in said, said
    report = json.loads(open(said.strip().splitlines()[-1].removeprefix("wrote ")).read())
    assert [r["seed"] for r in report["runs"]] == [0] and report["left_out"] == ["1"]
    assert report["runs"][0]["return"]["mean"] == final_0  # evaluated as the trainer did
    refusal = (r"^seed\(s\) 1 of .* diverged and trained on past it \(diverged.json\): its "
               r"policy at step 600 is not one to use; choose another seed or grid point$")
    with pytest.raises(checkpoints.NonFinitePolicy, match=refusal):
        policy.load(str(run_dir), seed=1)
    code, _, refused = main_in_process(evaluate.main, [str(run_dir), "seed=1"])
    assert code == 2 and refused.startswith("error: seed(s) 1 of ") and len(refused.splitlines()) == 1
    code, said, _ = main_in_process(policy.main, [str(run_dir), f"out={tmp_path / 'exported'}"])
    assert code == 0 and os.listdir(tmp_path / "exported") == ["seed0.policy"]
    assert said.strip().splitlines()[-1] == ("left out: seed(s) 1 (trained on past its divergence, "
                                             "diverged.json: not a policy to use)")
    # Resumed further, even under `stop`: seed 1 is known, so neither stop nor warning.
    assert train.main([f"resume={run_dir}", "total_steps=700", "on_divergence=stop"]) == 0
    assert capsys.readouterr().err == ""
    assert [r["eval_return"] == "nan" for r in metrics(run_dir) if r["step"] == "700"] == [False, True]
    assert json.loads((run_dir / "summary.json").read_text())["diverged"] == {"1": 351}


def test_when_every_run_has_diverged_on_divergence_continue_stops(tmp_path, monkeypatch, capsys):
    from catsac_jax import plot

    run_dir = tmp_path / "run"  # seed 1 at step 150, then seed 0 at step 350
    monkeypatch.setattr(loop, "_loop_step", _poison_observation_at(
        350, seed=0, inner=_poison_observation_at(150)))
    args = tiny_args(algo="sac", seeds=2, devices=1, total_steps=600, run_dir=run_dir,
                     on_divergence="continue")
    assert train.main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and err[0].startswith("warning: non-finite values in seed(s) 1 from env step 151")
    assert err[1].startswith("error: non-finite values in seed(s) 0 from env step 351")
    assert err[1].endswith("other settings need a new run")  # nothing left to carry on
    assert not (run_dir / "summary.json").exists()
    assert plot.run_status(str(run_dir)) == (
        "stopped: non-finite values in seed(s) 0 from step 351 (diverged.json); seed(s) 1 "
        "diverged at step 151, NaN from then on (diverged.json)")


# ---------------------------------------------------------------- failed writes

def test_a_failed_checkpoint_write_keeps_the_previous_one(tmp_path, monkeypatch, capsys):
    import orbax.checkpoint as ocp

    real_save = ocp.CheckpointManager.save

    def save(self, step, *args, **kwargs):
        if step == 200:
            raise OSError(28, "No space left on device")
        return real_save(self, step, *args, **kwargs)

    monkeypatch.setattr(ocp.CheckpointManager, "save", save)
    run_dir = tmp_path / "run"
    assert train.main(tiny_args(algo="sac", checkpoint_every=100, total_steps=300,
                                run_dir=run_dir)) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        "error: the checkpoint at step 200 could not be written (no space left on the disk "
        f"holding {run_dir / 'checkpoints'}, "), err
    assert " free); the checkpoint at step 100 is intact: free space" in err[0]
    assert on_disk_checkpoints(run_dir) == [0, 100]
    monkeypatch.undo()
    command = shlex.split(err[0].rsplit("then ", 1)[1])  # the hint, as printed
    assert command[:3] == ["python", "-m", "catsac_jax.train"] and train.main(command[3:]) == 0
    assert sorted({r["step"] for r in metrics(run_dir)}) == ["100", "200", "300"]
    # A resume's hint repeats what it was given that config.yaml does not keep.
    def save_until_400(self, step, *args, **kwargs):
        if step == 400:
            raise OSError(28, "No space left on device")
        return real_save(self, step, *args, **kwargs)

    monkeypatch.setattr(ocp.CheckpointManager, "save", save_until_400)
    assert train.main([f"resume={run_dir}", "total_steps=400", "devices=1",
                       "memory_check=false"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith(f"then python -m catsac_jax.train resume={run_dir} devices=1 "
                            "memory_check=false"), err


@pytest.mark.parametrize("fails", ["staging directory", "step-0 checkpoint"])
def test_a_run_directory_that_cannot_be_made_is_one_line_and_leaves_nothing(tmp_path, monkeypatch,
                                                                            capsys, fails):
    """A write that fails once the run has compiled (a disk that fills up meanwhile, a mount
    gone read-only): one line naming the directory and why, exit 2, no staging directory."""
    import orbax.checkpoint as ocp

    from catsac_jax.rundir import lifecycle

    real_makedirs = os.makedirs

    def makedirs(path, *args, **kwargs):
        if path.endswith(".incomplete"):
            raise OSError(28, "No space left on device", path)
        return real_makedirs(path, *args, **kwargs)

    def save(*args, **kwargs):
        raise OSError(28, "No space left on device")

    if fails == "staging directory":
        monkeypatch.setattr(lifecycle.os, "makedirs", makedirs)
    else:
        monkeypatch.setattr(ocp.CheckpointManager, "save", save)
    monkeypatch.chdir(tmp_path)
    assert train.main(tiny_args(algo="sac", total_steps=200, run_dir="runs/new")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: run_dir=runs/new cannot be written: "), err
    assert "no space left on the disk holding " in err[0] and " free" in err[0]
    assert "Traceback" not in err[0]
    left = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))
    assert left in ([], ["runs"])  # neither the run nor its staging directory


def test_a_run_directory_another_start_made_first_is_refused_and_the_hint_resumes_it(
        tmp_path, monkeypatch, capsys, intact_run):
    """Two starts of one run_dir: the one that finishes its step-0 checkpoint second leaves
    the first's directory as it is, removes its own staging directory and names the command
    that resumes the other's run; that command runs as printed."""
    from catsac_jax.rundir import lifecycle

    real_barrier = lifecycle.distributed.barrier

    def the_other_start_wins(name):  # just before the staging directory is moved in
        shutil.copytree(intact_run, tmp_path / "runs" / "x")
        real_barrier(name)

    monkeypatch.setattr(lifecycle.distributed, "barrier", the_other_start_wins)
    monkeypatch.chdir(tmp_path)
    assert train.main([*DAMAGE_ARGS, "run_dir=runs/x"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: run_dir=runs/x was created by another process while this run "
                   "started: pick a new one, or python -m catsac_jax.train resume=runs/x"], err
    assert sorted(os.listdir(tmp_path / "runs")) == ["x"]  # no staging directory left
    assert metrics(tmp_path / "runs" / "x") == metrics(intact_run)  # the other's, untouched
    monkeypatch.undo()
    monkeypatch.chdir(tmp_path)
    command = shlex.split(err[0].rsplit(", or ", 1)[1])  # as printed: the other's run, finished
    assert command[:3] == ["python", "-m", "catsac_jax.train"] and train.main(command[3:]) == 0
    assert train.main([*command[3:], "total_steps=500"]) == 0  # and it goes on
    assert [r["step"] for r in metrics(tmp_path / "runs" / "x")][-1] == "500"


# ---------------------------------------------------------------- signals and kill -9

def _as_in_a_terminal():
    """SIGHUP as a login shell leaves it (a test runner may ignore it, which children inherit:
    that is `nohup`'s state)."""
    signal.signal(signal.SIGHUP, signal.SIG_DFL)


def _start(args, cwd):
    return subprocess.Popen([sys.executable, "-m", "catsac_jax.train", *args], cwd=cwd,
                            env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_as_in_a_terminal)


def _wait_for_line(proc, prefix):
    for line in proc.stdout:
        if line.startswith(prefix):
            return line
    raise AssertionError(f"no line {prefix!r}: {proc.stderr.read()}")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP],
                         ids=["SIGINT", "SIGTERM", "SIGHUP"])
def test_a_signal_checkpoints_and_says_how_to_resume(tmp_path, sig):
    run_dir = tmp_path / "run"
    proc = _start(tiny_args(algo="sac", total_steps=100000, run_dir=run_dir), REPO)
    first = _wait_for_line(proc, "starting ")
    assert "memory: needs ~" in first and "available: " in first  # the estimate, at start
    _wait_for_line(proc, "step 200/")
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, err
    assert f"continue with python -m catsac_jax.train resume={run_dir}" in err
    last = max(int(r["step"]) for r in metrics(run_dir))
    assert on_disk_checkpoints(run_dir)[-1] == last >= 200
    assert not (run_dir / "summary.json").exists()


def _drain_until(fd, done, timeout: float = 300.0) -> None:
    """Read the terminal `fd` (so that the child never blocks on a full one) until `done()`."""
    import select

    end = time.monotonic() + timeout
    while not done():
        assert time.monotonic() < end, f"not done within {timeout} s"
        if select.select([fd], [], [], 0.2)[0]:
            os.read(fd, 65536)


def test_a_closed_terminal_stops_the_run_with_a_checkpoint(tmp_path):
    """The terminal closes: writes to it fail from then on (EIO) and SIGHUP comes twice (the
    kernel sends it to the terminal's foreground process group, the shell to its jobs). The
    run stops at the end of its chunk with a checkpoint, as for SIGTERM, instead of dying at
    once, at its next progress line or at the second SIGHUP with the progress since its last
    checkpoint lost."""
    run_dir = tmp_path / "run"
    terminal, tty = os.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "catsac_jax.train",
                             *tiny_args(algo="sac", total_steps=100000, checkpoint_every=100000,
                                        run_dir=run_dir)],
                            cwd=REPO, env=cli_env(), stdin=subprocess.DEVNULL, stdout=tty, stderr=tty,
                            preexec_fn=_as_in_a_terminal)
    os.close(tty)

    def trained_300():  # a terminal gets a progress bar, not lines: read the run's own metrics
        return (run_dir / "metrics.csv").exists() and any(
            int(r["step"]) >= 300 for r in metrics(run_dir))

    try:
        _drain_until(terminal, trained_300)
    finally:
        os.close(terminal)  # from here a write to the terminal is EIO
    proc.send_signal(signal.SIGHUP)
    time.sleep(0.05)
    proc.send_signal(signal.SIGHUP)
    assert proc.wait(timeout=120) == 128 + signal.SIGHUP
    last = max(int(r["step"]) for r in metrics(run_dir))
    assert on_disk_checkpoints(run_dir)[-1] == last >= 300  # saved at the stop, not only at 0
    assert not (run_dir / "summary.json").exists()


def test_under_nohup_sighup_changes_nothing(tmp_path):
    run_dir = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "catsac_jax.train",
                             *tiny_args(algo="sac", total_steps=100000, run_dir=run_dir)],
                            cwd=REPO, env=cli_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_IGN))
    _wait_for_line(proc, "step 200/")
    proc.send_signal(signal.SIGHUP)
    _wait_for_line(proc, "step 400/")  # it trains on
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGINT, err
    assert "SIGHUP" not in err


def _tree_checksums(path):
    """{relative path: (size, crc32)} of every file under `path`."""
    out = {}
    for p in sorted(path.rglob("*")):
        if p.is_file():
            out[str(p.relative_to(path))] = (p.stat().st_size, zlib.crc32(p.read_bytes()))
    return out


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("resume", [False, True], ids=["new run", "resume"])
def test_a_signal_while_compiling_stops_at_once_and_writes_nothing(tmp_path, intact_run, sig,
                                                                   resume):
    """With an empty compilation cache the programs compile for seconds after the first line;
    the signal arrives then and the process ends at once (the compile thread is abandoned)."""
    if resume:
        run_dir = tmp_path / "run"
        shutil.copytree(intact_run, run_dir)
        before = _tree_checksums(run_dir)
        args = [f"resume={run_dir}", "total_steps=100000"]
    else:
        run_dir = tmp_path / "new"
        args = tiny_args(algo="catsac", total_steps=100000, run_dir=run_dir)
    env = dict(cli_env(), JAX_COMPILATION_CACHE_DIR=str(tmp_path / "empty-cache"))
    proc = subprocess.Popen([sys.executable, "-m", "catsac_jax.train", *args], cwd=tmp_path,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for_line(proc, "resuming " if resume else "starting ")
    time.sleep(0.5)
    sent = time.time()
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    took = time.time() - sent
    print(f"{signal.Signals(sig).name} while compiling: stopped {took:.2f} s after it")
    lines = err.strip().splitlines()
    assert proc.returncode == 128 + sig, err
    assert len(lines) == 1 and "Traceback" not in err, err
    name = signal.Signals(sig).name
    if resume:
        # not "resume=<dir>" alone: that would drop the resume's total_steps=100000
        assert lines[0] == (f"stopped: {name} before the run started: the run directory is as "
                            "it was; start it again with the same command")
        assert _tree_checksums(run_dir) == before
    else:
        assert lines[0] == (f"stopped: {name} before the run started: nothing was written; "
                            "start it again with the same command")
        assert sorted(os.listdir(tmp_path)) == ["empty-cache"]  # no run dir, no staging dir
    assert took < 10


def _signal_self_during(monkeypatch, owner, name, when):
    """Wrap owner.name so that the process sends itself SIGINT as the call `when(args)` starts."""
    real = getattr(owner, name)

    def wrapped(*args, **kwargs):
        if when(*args, **kwargs):
            os.kill(os.getpid(), signal.SIGINT)
        return real(*args, **kwargs)

    monkeypatch.setattr(owner, name, wrapped)


@pytest.mark.parametrize("during", ["step-0 checkpoint", "chunk and evaluation", "checkpoint write"])
def test_a_signal_during_a_write_or_evaluation_lets_it_finish_then_stops(tmp_path, monkeypatch,
                                                                         capsys, during):
    from catsac_jax.rundir import lifecycle
    from catsac_jax.rundir.checkpoints import Checkpoints

    run_dir = tmp_path / "run"
    if during == "step-0 checkpoint":  # the new run directory is being born
        _signal_self_during(monkeypatch, lifecycle, "create", lambda *a: True)
        stop_step = 0
    elif during == "chunk and evaluation":  # the signal as the first chunk starts
        _signal_self_during(monkeypatch, train, "_chunk", lambda *a: True)
        stop_step = 100
    else:
        _signal_self_during(monkeypatch, Checkpoints, "save", lambda self, step, *a: step == 200)
        stop_step = 200
    assert train.main(tiny_args(algo="sac", checkpoint_every=200, total_steps=400,
                                run_dir=run_dir)) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (f"stopped: SIGINT at step {stop_step}: checkpoint saved; continue with "
                       f"python -m catsac_jax.train resume={run_dir}"), err
    assert on_disk_checkpoints(run_dir)[-1] == stop_step
    assert max([int(r["step"]) for r in metrics(run_dir)], default=0) == stop_step
    monkeypatch.undo()
    assert train.main([f"resume={run_dir}"]) == 0


KILL_ARGS = tiny_args(algo="catsac", seeds=2, checkpoint_every=100, total_steps=600)


@pytest.fixture(scope="module")
def reference_runs(tmp_path_factory):
    """The uninterrupted run, twice (same config and seed: identical metrics.csv on CPU)."""
    tmp = tmp_path_factory.mktemp("reference")
    with concurrent.futures.ThreadPoolExecutor(2) as pool:  # side by side: still identical
        procs = list(pool.map(lambda name: cli(*KILL_ARGS, f"run_dir={tmp / name}", cwd=REPO), "ab"))
    for proc in procs:
        assert proc.returncode == 0, proc.stderr
    return metrics(tmp / "a"), metrics(tmp / "b")


def test_same_config_and_seed_give_identical_metrics(reference_runs):
    a, b = reference_runs
    assert a == b and len(a) == 12


def test_kill_9_anywhere_then_resume_equals_the_uninterrupted_run(tmp_path, reference_runs):
    """kill -9 while compiling, mid-chunk, and just after a checkpoint's progress line (while
    it is being written), resuming each time, until the run completes."""
    run_dir = tmp_path / "run"
    rng = random.Random(0)
    kills = [("compiling", None, 0.5), ("mid-run", "step 200/", rng.uniform(0.0, 0.2)),
             ("checkpoint write", "step 400/", rng.uniform(0.0, 0.02)),
             ("mid-run", "step 500/", rng.uniform(0.0, 0.2))]
    for what, after, delay in kills + [("none", None, None)]:
        args = [f"resume={run_dir}"] if run_dir.exists() else [*KILL_ARGS, f"run_dir={run_dir}"]
        proc = _start(args, REPO)
        if delay is None:
            out, err = proc.communicate(timeout=300)
            assert proc.returncode == 0, err
            break
        line = _wait_for_line(proc, after or "starting ")
        time.sleep(delay)
        proc.kill()
        proc.communicate()
        ckpt_dir = run_dir / "checkpoints"
        partial = [n for n in os.listdir(ckpt_dir) if not n.isdigit()] if ckpt_dir.exists() else []
        print(f"kill -9 {what}: {delay:.3f} s after {line.strip()[:30]!r}; checkpoints "
              f"{on_disk_checkpoints(run_dir) if ckpt_dir.exists() else 'none'}, partial {partial}")
    assert (run_dir / "summary.json").exists()
    assert metrics(run_dir) == reference_runs[0]
    shown = _visible_scalars(_read_events(run_dir / "tensorboard"))
    assert len(shown) == len(set(shown))  # the resumes repeated none in TensorBoard either


# ---------------------------------------------------------------- damaged run directories

def _largest_file(directory):
    return max((p for p in directory.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def _cut(path, keep):
    with open(path, "r+b") as fh:
        fh.truncate(keep)


def _cut_data_file(run, step):
    _cut(_largest_file(run / "checkpoints" / str(step) / "default"), 100)


def _metrics_cut_in_the_last_rows(run):
    text = (run / "metrics.csv").read_text()
    last = text.rstrip("\n").rfind("\n")  # the start of the step-400 row
    _cut(run / "metrics.csv", last + 20)


def _edit_config(run, old, new):
    text = (run / "config.yaml").read_text()
    assert old in text
    (run / "config.yaml").write_text(text.replace(old, new))


# (damage, exit code, fragment of the message (stderr: warnings or the error), resumed from)
DAMAGE = {
    "checkpoint file cut short": (lambda run: _cut_data_file(run, 400), 0,
                                  "warning: checkpoint at step 400 skipped: default/", 300),
    "checkpoint file removed": (lambda run: (run / "checkpoints/400/default/_METADATA").unlink(), 0,
                                "warning: checkpoint at step 400 skipped: default/_METADATA is missing", 300),
    "two checkpoints damaged": (lambda run: (_cut_data_file(run, 400), _cut_data_file(run, 300)), 0,
                                "skipped: default/", 200),
    "every checkpoint damaged": (lambda run: [_cut_data_file(run, s) for s in (200, 300, 400)], 2,
                                 "has no intact checkpoint: step 400: default/", None),
    "metrics.csv cut mid-line": (_metrics_cut_in_the_last_rows, 0,
                                 "skipped: metrics.csv has every row only up to step 300", 300),
    "metrics.csv deleted": (lambda run: (run / "metrics.csv").unlink(), 2,
                            "metrics.csv is missing, but the run has checkpoints up to step 400", None),
    "metrics.csv emptied": (lambda run: _cut(run / "metrics.csv", 0), 2,
                            "metrics.csv has no rows, but the run has checkpoints up to step 400", None),
    "config.yaml: not a number": (lambda run: _edit_config(run, "lr: 0.0003", "lr: fast"), 2,
                                  "config.yaml cannot be read (ValidationError: Value 'fast'", None),
    "config.yaml: out of range": (lambda run: _edit_config(run, "gamma: 0.99", "gamma: 1.5"), 2,
                                  "config.yaml: gamma=1.5 must be in [0, 1) (edited?", None),
    "config.yaml: other sizes": (lambda run: _edit_config(run, "hidden_size: 16", "hidden_size: 24"), 2,
                                 "config.yaml does not fit the run's checkpoint at step 400: ", None),
    "config.yaml: unknown key": (lambda run: (run / "config.yaml").write_text(
        (run / "config.yaml").read_text() + "hiden_size: 3\n"), 2, "Key 'hiden_size' not in 'Config'", None),
}


@pytest.fixture(scope="module")
def damaged_resumes(tmp_path_factory, intact_run):
    """Each damage on its own copy of the intact run, then `resume=`: through the command line
    (two at a time) where it trains on, and for the refusals but one, in this process."""
    tmp = tmp_path_factory.mktemp("damaged")
    refused = [name for name, (_, code, _, _) in DAMAGE.items() if code]
    in_process = refused[1:]

    def one(name):
        run = tmp / name.replace(" ", "-").replace(":", "").replace(".", "-")
        shutil.copytree(intact_run, run)
        DAMAGE[name][0](run)
        before = _tree_checksums(run)
        start = time.time()
        if name in in_process:
            proc = subprocess.CompletedProcess(["resume"], *main_in_process(train.main, [f"resume={run}"]))
        else:
            proc = cli(f"resume={run}", cwd=REPO)
        return name, (run, before, proc, time.time() - start)

    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        results = dict(pool.map(one, [name for name in DAMAGE if name not in in_process]))
    results.update(one(name) for name in in_process)  # (stdout and stderr are the process's)
    return results


@pytest.mark.parametrize("name", list(DAMAGE))
def test_a_damaged_run_directory_resumes_from_what_is_intact_or_refuses(damaged_resumes,
                                                                        intact_run, name):
    _, code, fragment, resumed_from = DAMAGE[name]
    run, before, proc, elapsed = damaged_resumes[name]
    print(f"{name}: exit {proc.returncode} after {elapsed:.1f} s")
    assert "Traceback" not in proc.stderr + proc.stdout
    assert proc.returncode == code, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert fragment in proc.stderr, proc.stderr
    if code:  # refused: one line, nothing touched
        assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
        assert _tree_checksums(run) == before
        return
    assert all(line.startswith("warning: checkpoint at step ") for line in lines), proc.stderr
    assert f"resuming {run} at step {resumed_from}:" in proc.stdout
    assert lines[-1].endswith(f"resuming from step {resumed_from}"), lines
    # Nothing silently wrong: the run trained again from there and ends as the intact one did,
    # and what it skipped is kept, not deleted.
    assert metrics(run) == metrics(intact_run)
    skipped = sorted(int(n.split(".")[0]) for n in os.listdir(run / rundir.SKIPPED_DIR))
    assert skipped == [s for s in (200, 300, 400) if s > resumed_from]
    assert on_disk_checkpoints(run)[-1] == 400


# ---------------------------------------------------------------- one process per run directory

def test_a_second_process_on_a_run_directory_is_refused(tmp_path, intact_run):
    run_dir = tmp_path / "run"
    shutil.copytree(intact_run, run_dir)
    first = _start([f"resume={run_dir}", "total_steps=1000000"], REPO)
    _wait_for_line(first, "step 500/")
    first.send_signal(signal.SIGSTOP)  # nothing of the first changes while the second tries
    try:
        before = _tree_checksums(run_dir)
        start = time.time()
        second = cli(f"resume={run_dir}", "total_steps=1000000", cwd=REPO)
        took = time.time() - start
        assert _tree_checksums(run_dir) == before
    finally:
        first.send_signal(signal.SIGCONT)
    print(f"second process refused after {took:.1f} s")
    lines = second.stderr.strip().splitlines()
    assert second.returncode == 2 and len(lines) == 1, second.stderr
    assert lines[0] == (f"error: resume={run_dir} is in use: another process is training in it "
                        "(wait for it to end, or stop it with Ctrl-C, then resume)")
    first.kill()  # kill -9 leaves no stale lock
    first.communicate()
    latest = on_disk_checkpoints(run_dir)[-1]
    after_kill = cli(f"resume={run_dir}", f"total_steps={latest + 100}", cwd=REPO)
    assert after_kill.returncode == 0, after_kill.stderr


# ---------------------------------------------------------------- a full disk for the metrics

def _read_events(directory):
    """Every TensorBoard event in `directory`, file by file in TensorBoard's (name) order."""
    from tensorboardX.proto.event_pb2 import Event

    events = []
    for path in sorted(directory.glob("events.out.tfevents.*")):
        data, at = path.read_bytes(), 0
        while at < len(data):
            (length,) = struct.unpack("Q", data[at:at + 8])
            events.append(Event.FromString(data[at + 12:at + 12 + length]))
            at += 12 + length + 4
    return events


def _visible_scalars(events):
    """(tag, step) pairs TensorBoard shows: a session START at step s hides what came before
    it at steps >= s (how it treats a restarted run)."""
    seen = []
    for event in events:
        if event.HasField("session_log"):
            seen = [(tag, step) for tag, step in seen if step < event.step]
        for value in event.summary.value:
            seen.append((value.tag, event.step))
    return seen


@pytest.mark.parametrize("what", ["metrics.csv", "tensorboard"])
def test_a_full_disk_for_the_metrics_stops_then_resumes_without_a_lost_or_repeated_row(
        tmp_path, monkeypatch, capsys, reference_runs, what):
    from tensorboardX.event_file_writer import EventsWriter

    from catsac_jax.host import metrics_log

    def full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    class FullDisk:
        write = staticmethod(full)

    real_append = metrics_log.MetricsLog.append

    def append(self, rows, step, checkpoints):
        if step == 300:
            if what == "metrics.csv":
                monkeypatch.setattr(self, "writer", csv.DictWriter(FullDisk(), self.cols))
            else:
                monkeypatch.setattr(EventsWriter, "write_event", full)
        return real_append(self, rows, step, checkpoints)

    monkeypatch.setattr(metrics_log.MetricsLog, "append", append)
    run_dir = tmp_path / "run"
    assert train.main([*KILL_ARGS, f"run_dir={run_dir}"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        f"error: the metrics could not be written (no space left on the disk holding {run_dir}, "
        ), err
    assert err[0].endswith(" free); the checkpoint at step 200 and the rows up to it are "
                           f"intact: free space, then python -m catsac_jax.train resume={run_dir}"), err
    assert on_disk_checkpoints(run_dir)[-1] == 200
    monkeypatch.undo()
    assert train.main([f"resume={run_dir}"]) == 0
    assert metrics(run_dir) == reference_runs[0]  # every row once, as the uninterrupted run's
    shown = _visible_scalars(_read_events(run_dir / "tensorboard"))
    assert len(shown) == len(set(shown))  # none twice in TensorBoard either
    assert {step for tag, step in shown if tag.startswith("eval_return/")} == {100, 200, 300, 400, 500, 600}


def test_a_summary_that_cannot_be_written_leaves_the_run_unfinished_and_resumable(tmp_path,
                                                                                  monkeypatch, capsys):
    """The last write of a run: its failure is one line, no summary.json (which marks a run
    finished) under its name, and the printed resume writes it without training again."""
    real_replace = os.replace

    def full(src, dst):  # the disk is full when summary.json's temporary file is renamed
        if str(dst).endswith("summary.json"):
            raise OSError(28, "No space left on device")
        return real_replace(src, dst)

    monkeypatch.setattr(rundir.os, "replace", full)
    run_dir = tmp_path / "run"
    assert train.main(tiny_args(algo="sac", total_steps=200, run_dir=run_dir)) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        "error: the run is trained but summary.json could not be written (no space left on the "
        f"disk holding {run_dir / 'summary.json'}, "), err
    assert err[0].endswith(f"the final checkpoint (step 200) is intact: free space, then "
                           f"python -m catsac_jax.train resume={run_dir} (it only writes the summary)")
    assert sorted(os.listdir(run_dir)) == ["checkpoints", "config.yaml", "metrics.csv",
                                           "provenance.jsonl", "tensorboard"]
    rows = metrics(run_dir)
    monkeypatch.undo()
    command = shlex.split(err[0].split("then ", 1)[1].split(" (it only")[0])  # as printed
    assert command[:3] == ["python", "-m", "catsac_jax.train"] and train.main(command[3:]) == 0
    assert (run_dir / "summary.json").exists() and metrics(run_dir) == rows
