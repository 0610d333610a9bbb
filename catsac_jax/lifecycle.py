"""A run directory's life: born atomically (config.yaml and a step-0 checkpoint, or nothing),
resumed under the resume rules (which keys may change), and a resume that changes the run's
extent recorded in it. The files themselves: `rundir`."""

from __future__ import annotations

import dataclasses
import os
import shutil

from catsac_jax import distributed
from catsac_jax.checkpoints import Checkpoints
from catsac_jax.config import OPERATIONAL, Config, ConfigError
from catsac_jax.rundir import CHECKPOINT_DIR, CONFIG_FILE, SUMMARY_FILE, config_yaml, load_config

# Keys a resume may change: the operational ones but the run directory itself (in the order
# the refusal message names them).
RESUME_OVERRIDABLE = ("total_steps", "checkpoint_every", "devices", "memory_check", "resume")
assert set(RESUME_OVERRIDABLE) == set(OPERATIONAL) - {"run_dir"}


def create(run_dir: str, cfg: Config, state) -> Checkpoints:
    """The run directory appears resumable or not at all: config.yaml and the step-0
    checkpoint are written into `<run_dir>.incomplete`, which is then renamed. A staging
    directory left by a start that was killed holds nothing else and is replaced."""
    staging = run_dir.rstrip(os.sep) + ".incomplete"

    def make_staging():
        shutil.rmtree(staging, ignore_errors=True)
        os.makedirs(staging)
        with open(os.path.join(staging, CONFIG_FILE), "w") as fh:
            fh.write(config_yaml(cfg))

    distributed.on_every_process(make_staging, lead_only=True)  # also the barrier before the shards
    checkpoints = Checkpoints(os.path.join(staging, CHECKPOINT_DIR))
    checkpoints.save(0, state, staging)  # every process writes its shards
    checkpoints.close()
    distributed.barrier("step-0 checkpoint written")
    distributed.on_every_process(os.rename, staging, run_dir, lead_only=True)
    return Checkpoints(os.path.join(run_dir, CHECKPOINT_DIR))


def resume_config(cfg: Config, given: set[str]) -> Config:
    run_dir = cfg.resume
    path = os.path.join(run_dir, CONFIG_FILE)
    if not os.path.isfile(path):
        raise ConfigError(f"resume={run_dir} has no {CONFIG_FILE}: not a catsac_jax run directory")
    saved = load_config(path)
    for key in sorted(given):
        if key not in RESUME_OVERRIDABLE and key != "run_dir" and getattr(cfg, key) != getattr(saved, key):
            allowed = ", ".join(k for k in RESUME_OVERRIDABLE if k != "resume")
            raise ConfigError(f"{key}={getattr(cfg, key)} differs from the resumed run's "
                              f"{key}={getattr(saved, key)}; only {allowed} may change on resume")
    if "run_dir" in given and os.path.abspath(cfg.run_dir) != os.path.abspath(run_dir):
        raise ConfigError("run_dir and resume name different directories: a run resumes in place")
    overrides = {k: getattr(cfg, k) for k in given if k in RESUME_OVERRIDABLE and k != "resume"}
    return dataclasses.replace(saved, **overrides, resume=run_dir, run_dir=run_dir)


def record_resume(run_dir: str, cfg: Config, step: int) -> None:
    """A resume that changes the run's length or checkpoint cadence rewrites config.yaml
    (atomically), so that the file describes the run as it now is; a summary.json left by the
    shorter run is removed, because the run is not finished until it reaches the new length."""
    path = os.path.join(run_dir, CONFIG_FILE)
    saved = load_config(path)
    now = dataclasses.replace(saved, total_steps=cfg.total_steps,
                              checkpoint_every=cfg.checkpoint_every)
    if now != saved:
        with open(path + ".tmp", "w") as fh:
            fh.write(config_yaml(now))
        os.replace(path + ".tmp", path)
    summary = os.path.join(run_dir, SUMMARY_FILE)
    if step < cfg.total_steps and os.path.exists(summary):
        os.remove(summary)
