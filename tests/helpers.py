"""What several test modules share: tiny configs and batches, the tiny run's command-line keys,
the environment for launching the command line, and metrics rows without timing columns.
(Fixtures live in conftest.py; test modules import helpers from here, never from each other.)"""

import contextlib
import csv
import io
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp

from catsac_jax import rundir
from catsac_jax.algo.transition import Transition
from catsac_jax.config import Config
from catsac_jax.envs import brax_envs  # brax as the trainer imports it (without MJX's warp)
from catsac_jax.host import metrics_log
from experiments.campaigns import campaign

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OBS_DIM, ACT_DIM, BATCH = 5, 3, 32
# The end-to-end tests' tiny run on Brax's `fast` env (with TINY_ARGS' tiny networks).
TINY = dict(env="fast", buffer_size=1000, episode_length=50, learning_starts=100,
            eval_every=100, checkpoint_every=200, curiosity_update_every=50,
            curiosity_batches=3, eval_episodes=2)
TINY_ARGS = [f"{k}={v}" for k, v in {**TINY, "hidden_size": 16, "curiosity_hidden_size": 16,
                                     "curiosity_layers": 2, "curiosity_features": 8,
                                     "batch_size": 32}.items()]
SWEPT_BETAS = [0.1, 0.5]


def tiny_config(**overrides) -> Config:
    """Table 2 structure with tiny sizes so that tests compile and run in seconds."""
    sizes = dict(hidden_size=16, hidden_layers=2, curiosity_hidden_size=16, curiosity_layers=2,
                 curiosity_features=8, batch_size=BATCH)
    sizes.update(overrides)
    return Config(**sizes)


def tiny_args(**overrides) -> list[str]:
    """The tests' tiny run as key=value arguments, with overrides."""
    keys = dict(a.split("=", 1) for a in TINY_ARGS)
    return [f"{k}={v}" for k, v in {**keys, **overrides}.items()]


def random_batch(key, batch=BATCH, obs_dim=OBS_DIM, act_dim=ACT_DIM) -> Transition:
    k = jax.random.split(key, 5)
    return Transition(
        obs=jax.random.normal(k[0], (batch, obs_dim)),
        action=jnp.tanh(jax.random.normal(k[1], (batch, act_dim))),
        reward=jax.random.normal(k[2], (batch,)),
        next_obs=jax.random.normal(k[3], (batch, obs_dim)),
        terminated=jax.random.bernoulli(k[4], 0.2, (batch,)),
        truncated=jnp.zeros((batch,), jnp.bool_),
    )


class FallingPoint(brax_envs.Env):
    """A 1-D point that an action pushes and its own position pulls away from 0: reward 1 per
    step alive, terminated once |x| > 1, the start drawn from the reset key. Pure JAX, so it
    compiles in a fraction of a second: for tests of episode bookkeeping that need episodes
    to end at their own, state-dependent steps (an MJX env takes ~20 s per program)."""

    def reset(self, rng):
        x = jax.random.uniform(rng, (), jnp.float32, -0.5, 0.5)
        zero = jnp.zeros((), jnp.float32)
        return brax_envs.State(pipeline_state=None, obs=jnp.stack([x, zero]), reward=zero,
                               done=zero)

    def step(self, state, action):
        x, v = state.obs
        v = v + 0.1 * (x + action[0])
        x = x + 0.1 * v
        return state.replace(obs=jnp.stack([x, v]), reward=jnp.ones((), jnp.float32),
                             done=(jnp.abs(x) > 1.0).astype(jnp.float32))

    @property
    def observation_size(self):
        return 2

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "jax"


def cli_env():
    """This checkout's package even from another working directory (the tests' compilation
    cache comes with os.environ: conftest.py)."""
    path = os.pathsep.join(p for p in (REPO, os.environ.get("PYTHONPATH")) if p)
    return dict(os.environ, PYTHONPATH=path)


def cli(*args, cwd=REPO):
    """`python -m catsac_jax.train *args` as a user runs it; the finished process."""
    return subprocess.run([sys.executable, "-m", "catsac_jax.train", *args], capture_output=True,
                          text=True, cwd=cwd, env=cli_env(), timeout=600)


def main_in_process(main, args):
    """(exit code, stdout, stderr) of a command line's `main(args)` run in this process: the
    command's checks without its ~4 s of imports, for the many inputs that are refused (the
    command itself answers the argument-only ones before its imports, `cli.answer_at_once`,
    with the same message: test_reliability checks each); a few of each kind still go through
    the real command line."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(args))
    return code, out.getvalue(), err.getvalue()


def run_and_resumed_copy(cfg, tmp, cut_at: int):
    """(the run of `cfg` in tmp/whole, a copy cut back to its `cut_at` checkpoint and resumed
    to the end in tmp/cut): what a resume-equals-uninterrupted test compares."""
    import dataclasses
    import shutil

    from catsac_jax import rundir, train

    whole = train.run(dataclasses.replace(cfg, run_dir=str(tmp / "whole")), progress=False)
    shutil.copytree(tmp / "whole", tmp / "cut")
    for step in rundir.checkpoint_steps(str(tmp / "cut")):
        if step > cut_at:
            shutil.rmtree(tmp / "cut" / rundir.CHECKPOINT_DIR / str(step))
    resumed = train.run(dataclasses.replace(cfg, run_dir=None, resume=str(tmp / "cut")),
                        given={"resume"}, progress=False)
    return whole, resumed


def comparable(rows):
    """metrics rows without the columns that vary between identical runs (timings)."""
    return [{k: v for k, v in r.items() if k not in metrics_log.TIMING_COLUMNS} for r in rows]


def metrics(run_dir):
    """A run's metrics.csv rows (strings), without the timing columns."""
    with open(os.path.join(run_dir, "metrics.csv"), newline="") as fh:
        return comparable(csv.DictReader(fh))


# ---------------------------------------------------------------- synthetic campaign results

def campaign_value(algo_offset, seed, step):
    """A synthetic campaign run's evaluation return, known at every seed and step."""
    return algo_offset + 10.0 * seed + step / 1000.0


CAMPAIGN_LEVELS = ("level_-2", "level_-1", "level_0", "level_1", "level_2")


def _campaign_diagnostics(algo, second_half):
    """CAT-SAC's levels, temperature, target and episodes differ from SAC's in the second half
    only; the first half's values would show if the diagnostics table read them."""
    if algo != "catsac":
        return {"alpha_mean": "0.1" if second_half else "9.9", "target_entropy": "-6.0",
                "episodes": "2.0" if second_half else "1.0", **dict.fromkeys(CAMPAIGN_LEVELS, "")}
    shares = ("0.1", "0.2", "0.4", "0.2", "0.1") if second_half else ("0", "0", "1", "0", "0")
    return {"alpha_mean": "0.2" if second_half else "9.9",
            "target_entropy": "-5.8" if second_half else "-6.0",
            "episodes": "4.0" if second_half else "1.0", **dict(zip(CAMPAIGN_LEVELS, shares, strict=True))}


def write_campaign_run(results, run, offset, seeds, steps, algo="sac", wall_s=3600.0, sps=20.0,
                       cpus=("Xeon",)):
    """A campaign's copied results of `run` (metrics.csv of campaign_value, config.yaml,
    summary.json, campaign.json) as the reports read them."""
    out = campaign.results_dir(results, run)
    os.makedirs(out)
    columns = ["step", "seed", "eval_return", "env_steps_per_s", "alpha_mean", "entropy",
               "target_entropy", "episodes", *CAMPAIGN_LEVELS, "alpha_level_0"]
    with open(os.path.join(out, "metrics.csv"), "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        for step in steps:
            for seed in seeds:
                writer.writerow({"step": step, "seed": seed,
                                 "eval_return": repr(campaign_value(offset, seed, step)),
                                 "env_steps_per_s": "5.0" if step <= 5000 else repr(sps),
                                 "alpha_level_0": "0.5", "entropy": "-3.0",
                                 **_campaign_diagnostics(algo, second_half=step > 100_000)})
    with open(os.path.join(out, "config.yaml"), "w") as fh:
        fh.write(rundir.config_yaml(Config(env="hopper", algo=algo, buffer_size=200_000)))
    with open(os.path.join(out, "summary.json"), "w") as fh:
        json.dump({"step": max(steps)}, fh)
    with open(os.path.join(out, "campaign.json"), "w") as fh:
        json.dump({"wall_s": wall_s, "commits": ["abcdef0123"],
                   "segments": [{"machine": {"cpu": cpu}} for cpu in cpus]}, fh)


# A trainer in miniature (`python -c STOPPING_TRAINER [FILL] [HEARD]`): it stops as a real one
# does on SIGINT and SIGTERM (catsac_jax.host.stops: a word at once, its chunk's end, exit
# 128 + n; the signal's name written to HEARD if given) and, as the code the campaigns'
# programs are pinned to, dies of SIGHUP. Given FILL, a folder, it first fills that disk.
STOPPING_TRAINER = """
import contextlib, signal, sys, time
fill, heard = (sys.argv[1:] + ["", ""])[:2]
def handle(signum, frame):
    name = signal.Signals(signum).name
    if heard:
        open(heard, "w").write(name)
    print(f"{name}: stopping after the current chunk with a checkpoint", flush=True)
    time.sleep(0.5)
    print(f"stopped: {name} at step 1: checkpoint saved", flush=True)
    sys.exit(128 + signum)
for sig in (signal.SIGINT, signal.SIGTERM):
    signal.signal(sig, handle)
if fill:
    with open(fill + "/filler", "wb", buffering=0) as fh, contextlib.suppress(OSError):
        while True:
            fh.write(b"\\0" * 4096)
for step in range(300):
    print(f"step {step}/300", flush=True)
    time.sleep(0.1)
sys.exit(1)
"""
# A campaign in miniature (experiments/campaigns/campaign.py), as its own process: one
# program, whose `_ours` runs STOPPING_TRAINER with the trainer arguments and relays it; with
# WRITE, it reads 20 of its lines and then writes 64 KiB to WRITE (as a Brax run's second
# seed opens its log). Its log is LOG; results and runs beside it.
MINIATURE_CAMPAIGN = """
import sys
sys.path.insert(0, sys.argv[1])
from experiments.campaigns import campaign as c
log_path, write, trainer, args = sys.argv[2], sys.argv[3], sys.argv[4], sys.argv[5:]
class Miniature(c.Campaign):
    def _ours(self, task):
        proc = self._child([sys.executable, "-c", trainer, *args])
        if not write:
            code = self._relay(proc)
            self._say(f"trainer exit {code}")
            return code
        for _ in range(20):
            self._say(proc.stdout.readline().strip())
        with open(write, "w") as fh:
            fh.write("x" * 65536)
        return 0
with open(log_path, "a") as log:
    run = c.Run("miniature", (), 200)
    sys.exit(Miniature([c.Task(run, 200)], log_path + ".results", log_path + ".runs", log).run())
"""


def miniature_campaign(log, *trainer_args, write="", **popen) -> subprocess.Popen:
    """MINIATURE_CAMPAIGN started with its log at `log` (see there)."""
    return subprocess.Popen([sys.executable, "-c", MINIATURE_CAMPAIGN, REPO, str(log), str(write),
                             STOPPING_TRAINER, *map(str, trainer_args)], **popen)
