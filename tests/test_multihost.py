"""Two processes as one run (`jax.distributed.initialize` from JAX_COORDINATOR_ADDRESS,
JAX_NUM_PROCESSES, JAX_PROCESS_ID), one CPU device each: the same metrics as one process
with two devices, and a checkpoint that one process can resume."""

import csv
import os
import re
import socket
import subprocess
import sys

import pytest

from catsac_jax import train
from tests.helpers import REPO, cli_env, main_in_process, tiny_args

pytestmark = pytest.mark.slow  # trains or launches processes (make test-fast skips)

# The suite's XLA flags (conftest.py), with one CPU device a process.
ONE_DEVICE = re.sub(r"--xla_force_host_platform_device_count=\d+",
                    "--xla_force_host_platform_device_count=1", os.environ["XLA_FLAGS"])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _train(args, **env):
    return subprocess.Popen([sys.executable, "-m", "catsac_jax.train", *args], cwd=REPO,
                            env={**cli_env(), **env}, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _two_processes(args):
    """Run the CLI as processes 0 and 1 of one launch (one CPU device each); returns
    [(returncode, stdout, stderr)] per process."""
    launch = {"JAX_COORDINATOR_ADDRESS": f"127.0.0.1:{_free_port()}", "JAX_NUM_PROCESSES": "2",
              "XLA_FLAGS": ONE_DEVICE}
    procs = [_train(args, **launch, JAX_PROCESS_ID=str(i)) for i in range(2)]
    try:
        outputs = [p.communicate(timeout=600) for p in procs]
    finally:  # one process dying early must not leave the other waiting for it
        for p in procs:
            p.kill()
    return [(p.returncode, *out) for p, out in zip(procs, outputs, strict=True)]


def _rows(run_dir):
    with open(os.path.join(run_dir, "metrics.csv"), newline="") as fh:
        return [{k: v for k, v in r.items() if k != "env_steps_per_s"} for r in csv.DictReader(fh)]


@pytest.fixture(scope="module")
def two_process_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("multihost")
    args = tiny_args(algo="catsac", seeds=2, total_steps=300, checkpoint_every=100)
    # two devices in one process, started first: it compiles while the two processes do (the
    # three are mostly single-threaded compilers on the two cores)
    single = _train([*args, f"run_dir={tmp / 'single'}"])
    try:
        processes = _two_processes([*args, f"run_dir={tmp / 'multi'}"])
        single_out = single.communicate(timeout=600)
    finally:
        single.kill()
    return tmp, processes, single, single_out


def test_two_processes_equal_one_process_with_two_devices(two_process_run):
    tmp, processes, single, single_out = two_process_run
    for returncode, _, err in processes:
        assert returncode == 0, err
    assert single.returncode == 0, single_out[1]
    assert "2 seed(s) on 2 cpu device(s)" in processes[0][1]
    assert "done: step 300" in processes[0][1]
    # process 0 reports; process 1 prints only gloo's connection notice
    assert [line for line in processes[1][1].splitlines() if not line.startswith("[Gloo]")] == []
    # Each process runs the per-device program of the one-process run on its own seed.
    assert _rows(tmp / "multi") == _rows(tmp / "single")
    assert sorted(os.listdir(tmp / "multi" / "checkpoints"), key=int) == ["100", "200", "300"]


def test_one_process_resumes_the_two_process_checkpoint(two_process_run):
    tmp, *_ = two_process_run
    proc = _train([f"resume={tmp / 'multi'}", "total_steps=400"])
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    rows = _rows(tmp / "multi")
    assert [int(r["step"]) for r in rows] == [100, 100, 200, 200, 300, 300, 400, 400]
    assert rows[:6] == _rows(tmp / "single")


def test_runs_that_leave_a_process_idle_are_refused(tmp_path):
    for returncode, _, err in _two_processes(tiny_args(seeds=3, run_dir=tmp_path / "run")):
        assert returncode == 2, err
        assert err.strip().splitlines()[-1] == ("error: a run over 2 processes uses all 2 devices: "
                                                "seeds=3 must be a multiple of 2")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("variables,args,answer", [
    ({"JAX_COORDINATOR_ADDRESS": "127.0.0.1:1"}, [],
     "JAX_COORDINATOR_ADDRESS is set but JAX_NUM_PROCESSES and JAX_PROCESS_ID are not: set all "
     "three (or none, to train in one process)"),
    # the launch is checked first, as in train.main, even with a bad argument too
    ({"JAX_COORDINATOR_ADDRESS": "127.0.0.1:1", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "one"},
     ["lerning_starts=10"], "JAX_NUM_PROCESSES and JAX_PROCESS_ID must be integers"),
])
def test_bad_launch_variables_are_one_line_before_importing_jax(variables, args, answer, tmp_path,
                                                                monkeypatch):
    run_args = tiny_args(run_dir=tmp_path / "run") + args
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "catsac_jax.train", *run_args],
                          capture_output=True, text=True, cwd=REPO, env={**cli_env(), **variables},
                          timeout=120)
    errors = [line for line in proc.stderr.splitlines() if not line.startswith("import time:")]
    assert proc.returncode == 2 and errors == [f"error: {answer}"]
    imported = {line.rsplit("|", 1)[1].strip() for line in proc.stderr.splitlines()
                if line.startswith("import time:")}
    assert "catsac_jax.host.launch" in imported and not {"jax", "numpy"} & imported
    for name, value in variables.items():  # and train.main says the same, in this process
        monkeypatch.setenv(name, value)
    assert main_in_process(train.main, run_args)[::2] == (2, f"error: {answer}\n")
    assert not (tmp_path / "run").exists()
