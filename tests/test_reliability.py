"""Nothing a user has is lost: bad input, divergence, signals, kill -9, failed writes, memory."""

import concurrent.futures
import os
import random
import signal
import subprocess
import sys
import time

import jax.numpy as jnp
import numpy as np
import pytest

from catsac_jax import loop, rundir, stops, train
from catsac_jax.config import Config
from tests.helpers import REPO, cli, cli_env, metrics, tiny_args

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
    (["seeds=3", "devices=2"], "seeds=3 must be a multiple of devices=2"),
    (["seeds=4", "devices=64"], "devices=64 but only"),
    (["buffer_size=5e8"], "the run does not fit: it needs ~"),  # ant: over 100 GiB
    (["sweep.hidden_size=16,32"], "sweep.hidden_size is not sweepable: hidden_size sets a shape"),
    (["sweep.bta=0.1,0.2"], "unknown key 'sweep.bta' (did you mean sweep.beta?)"),
    (["sweep.beta=0.1,x"], "sweep.beta=0.1,x is not a comma-separated list of numbers"),
    (["sweep.lr=0.001,-1"], "sweep.lr: lr=-1.0 must be > 0"),
    (["sweep.lr=0.001,0.001"], "sweep.lr=0.001,0.001 repeats a value"),
    (["beta=0.2", "sweep.beta=0.1,0.5"], "beta is both set and swept"),
    (["algo=sac", "sweep.beta=0.1,0.5"], "sweep.beta has no effect in this run: only X-RND"),
    (["seeds=3", "devices=2", "sweep.lr=0.001,0.0003,0.0001"],
     "the 9 runs (3 grid points x 3 seeds) must be a multiple of devices=2"),
    (["run_dir={run}"], "already exists: pick a new one, or resume="),
    (["resume={tmp}/nowhere"], "has no config.yaml: not a catsac_jax run directory"),
    (["resume={bare}"], "has no complete checkpoint to continue from"),
    (["resume={run}", "hidden_size=32"], "hidden_size=32 differs from the resumed run's hidden_size=16"),
    (["resume={run}", "run_dir={tmp}/elsewhere"], "run_dir and resume name different directories"),
    (["resume={run}", "total_steps=100"], "total_steps=100 is below the step of the run's latest"),
]


@pytest.fixture(scope="module")
def complete_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("complete") / "run"
    proc = cli(*tiny_args(algo="sac", total_steps=200, run_dir=run_dir), cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    return run_dir


@pytest.fixture(scope="module")
def bad_input_results(tmp_path_factory, complete_run):
    """Every bad input through the real command line, four processes at a time."""
    tmp = tmp_path_factory.mktemp("bad")
    bare = tmp / "bare"
    bare.mkdir()
    (bare / "config.yaml").write_text(rundir.config_yaml(Config(env="fast")))
    snapshot = {p: os.path.getmtime(p) for p in complete_run.rglob("*")}

    def one(i_args):
        i, args = i_args
        cwd = tmp / f"cwd{i}"
        cwd.mkdir()
        args = [a.format(run=complete_run, bare=bare, tmp=tmp) for a in args]
        if not any(a.startswith(("run_dir=", "resume=")) for a in args):
            args.append(f"run_dir={cwd / 'run'}")
        return cwd, cli(*args, cwd=cwd)

    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        results = list(pool.map(one, enumerate(args for args, _ in BAD_INPUTS)))
    return results, snapshot, complete_run, bare


@pytest.mark.parametrize("index", range(len(BAD_INPUTS)),
                         ids=[" ".join(args) for args, _ in BAD_INPUTS])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(bad_input_results, index):
    results, _, _, _ = bad_input_results
    cwd, proc = results[index]
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert BAD_INPUTS[index][1] in lines[0]
    assert "Traceback" not in proc.stderr + proc.stdout
    assert os.listdir(cwd) == []  # no run directory, no runs/


def test_bad_inputs_leave_existing_runs_untouched(bad_input_results):
    _, snapshot, complete_run, bare = bad_input_results
    assert {p: os.path.getmtime(p) for p in complete_run.rglob("*")} == snapshot
    assert sorted(os.listdir(bare)) == ["config.yaml"]


# ---------------------------------------------------------------- divergence

def test_divergence_message_names_step_seeds_and_quantities():
    nonfinite = {"transition": np.array([-1, 151]), "critic_loss": np.array([-1, 152]),
                 "actor_loss": np.array([-1, -1]), "parameters": np.array([-1, 200])}
    message = stops.divergence(nonfinite, ["3", "4"], 200, 100, "runs/x")
    assert message.startswith("non-finite values in seed(s) 4 from env step 151: transition "
                              "(step 151), critic_loss (step 152), parameters (step 200);")
    assert "checkpoint at step 100 are intact (resume=runs/x" in message
    assert stops.divergence({"critic_loss": np.array([-1, -1])}, ["0", "1"], 200, 100, "x") is None
    swept = stops.divergence({"critic_loss": np.array([-1, 120])}, ["beta=0.1, seed 0", "beta=0.5, seed 0"],
                              200, 100, "x")
    assert swept.startswith("non-finite values in run(s) beta=0.5, seed 0 from env step 120")


def test_first_nonfinite_step_per_seed():
    values = np.zeros((4, 3, 2), np.float32)  # [K steps, S seeds, 2]
    values[1, 0, 1] = np.nan  # seed 0 at step index 1: but not active there
    values[2, 0, 0] = np.inf  # seed 0 at step index 2
    values[3, 2, 1] = np.nan  # seed 2 at step index 3
    active = np.array([True, False, True, True])
    steps = np.array([10, 20, 30, 40])
    first = np.asarray(loop._first_nonfinite(values, active, steps))
    assert first.tolist() == [30, loop.NO_STEP, 40]


def _poison_observation_of_seed_1_at(step):
    real = loop._loop_step

    def poisoned(spec, env, ts, t):
        obs = ts.env.brax.obs
        hit = (t == step) & (jnp.arange(obs.shape[0]) == 1)
        bad = obs * jnp.where(hit, jnp.nan, 1.0).astype(obs.dtype)[:, None, None]
        return real(spec, env, ts.replace(env=ts.env.replace(brax=ts.env.brax.replace(obs=bad))), t)

    return poisoned


def test_a_nan_stops_the_run_and_keeps_everything_before_it(tmp_path, monkeypatch, capsys):
    run_dir = tmp_path / "run"
    args = tiny_args(algo="catsac", seeds=2, devices=1, checkpoint_every=100, total_steps=400,
                     run_dir=run_dir)
    monkeypatch.setattr(loop, "_loop_step", _poison_observation_of_seed_1_at(150))
    assert train.main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: non-finite values in seed(s) 1 from env step 151: "
                                               "transition (step 151)"), err
    assert "critic_loss" in err[0] and "checkpoint at step 100 are intact" in err[0]
    assert on_disk_checkpoints(run_dir) == [0, 100]
    assert sorted({r["step"] for r in metrics(run_dir)}) == ["100"]
    assert not (run_dir / "summary.json").exists()
    monkeypatch.undo()
    assert train.main([f"resume={run_dir}", "total_steps=200"]) == 0  # resumable
    assert sorted({r["step"] for r in metrics(run_dir)}) == ["100", "200"]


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
    assert len(err) == 1 and err[0].startswith("error: the checkpoint at step 200 could not be written "
                                               "(OSError: [Errno 28] No space left on device); the "
                                               "previous one (step 100) is intact"), err
    assert on_disk_checkpoints(run_dir) == [0, 100]
    monkeypatch.undo()
    assert train.main([f"resume={run_dir}"]) == 0
    assert sorted({r["step"] for r in metrics(run_dir)}) == ["100", "200", "300"]


# ---------------------------------------------------------------- signals and kill -9

def _start(args, cwd):
    return subprocess.Popen([sys.executable, "-m", "catsac_jax.train", *args], cwd=cwd,
                            env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_line(proc, prefix):
    for line in proc.stdout:
        if line.startswith(prefix):
            return line
    raise AssertionError(f"no line {prefix!r}: {proc.stderr.read()}")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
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


KILL_ARGS = tiny_args(algo="catsac", seeds=2, checkpoint_every=100, total_steps=600)


@pytest.fixture(scope="module")
def reference_runs(tmp_path_factory):
    """The uninterrupted run, twice (same config and seed: identical metrics.csv on CPU)."""
    tmp = tmp_path_factory.mktemp("reference")
    for name in ("a", "b"):
        proc = cli(*KILL_ARGS, f"run_dir={tmp / name}", cwd=REPO)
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
