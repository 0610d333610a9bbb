"""A run directory's life: the checked config and the steps a run may start from (`prepare`),
claimed by one process at a time, born atomically (config.yaml and a step-0 checkpoint, or
nothing), resumed under the resume rules (which keys may change) from its newest intact
checkpoint, and each start's and resume's code (`provenance`) and a resume that changes the
run's extent recorded in it. The files themselves: `rundir`."""

from __future__ import annotations

import collections
import dataclasses
import datetime
import fcntl
import os
import shutil
import sys

import jax

from catsac_jax import envs, provenance, rundir
from catsac_jax.config import (
    OPERATIONAL,
    Config,
    ConfigError,
    check_loop_sizes,
    default_of,
    resolve,
    runs,
)
from catsac_jax.host import distributed, metrics_log, programs
from catsac_jax.host.stops import RunStopped, first_line, resume_arg
from catsac_jax.rundir import (
    CHECKPOINT_DIR,
    CONFIG_FILE,
    METRICS_FILE,
    SKIPPED_DIR,
    SUMMARY_FILE,
    cannot_create,
    checkpoint_steps,
    checkpoints,
    config_yaml,
    load_config,
    read_metrics,
)
from catsac_jax.rundir.checkpoints import Checkpoints

# Keys a resume may change: the operational ones but the run directory itself (in the order
# the refusal message names them).
RESUME_OVERRIDABLE = ("total_steps", "checkpoint_every", "devices", "memory_check",
                      "on_divergence", "wandb_project", "resume")
assert set(RESUME_OVERRIDABLE) == set(OPERATIONAL) - {"run_dir"}
# Of those, the ones a resume's config.yaml does not record: where it runs, not what the run is
# (a new run's config.yaml holds the values it started with); a resume records the others.
NOT_RECORDED = ("devices", "memory_check")
RECORDED = tuple(k for k in RESUME_OVERRIDABLE if k not in NOT_RECORDED + ("resume",))


def given_keys(cfg: Config, given: set[str] | None) -> set[str]:
    """The keys set explicitly: `given`, or where it is not known (a Config from Python), the
    ones whose value is not the default."""
    if given is not None:
        return given
    return {f.name for f in dataclasses.fields(Config) if getattr(cfg, f.name) != default_of(f)}


def resume_words(cfg: Config, given: set[str] | None) -> str:
    """`resume=<run_dir>` as the run's hints print it: for a resume, with the keys of
    NOT_RECORDED it was given (`given`: the keys set explicitly), so that a hint's command
    runs as this one did."""
    words = [resume_arg(cfg.run_dir)]
    if cfg.resume:  # devices an int, memory_check a bool: as the command line writes them
        words += [f"{key}={str(getattr(cfg, key)).lower()}" for key in NOT_RECORDED
                  if key in given_keys(cfg, given)]
    return " ".join(words)


class RunLock:
    """One process at a time trains in a run directory: an exclusive OS lock (flock) on the
    directory itself, held while the run lasts. The kernel drops it when the process ends,
    however it ends, so a `kill -9` leaves no stale lock; it moves with the directory when a
    new run's staging directory is renamed. Where the filesystem has no flock, no lock."""

    def __init__(self):
        self._fds: list[int] = []
        self._closed = False

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        self._closed = True  # a worker thread abandoned by a signal must not claim after this
        for fd in self._fds:
            os.close(fd)
        self._fds.clear()

    def claim(self, path: str, what: str) -> None:
        if self._closed:
            return
        try:
            fd = os.open(path, os.O_RDONLY)
        except OSError as err:
            raise ConfigError(f"{what} cannot be opened ({first_line(err)})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise ConfigError(f"{what} is in use: another process is training in it (wait for it "
                              "to end, or stop it with Ctrl-C, then resume)") from None
        except OSError:  # e.g. a filesystem without flock
            os.close(fd)
            return
        self._fds.append(fd)


def create(run_dir: str, cfg: Config, state, lock: RunLock,
           running: dict | None = None) -> Checkpoints:
    """The run directory appears resumable or not at all: config.yaml and the step-0
    checkpoint (and provenance.jsonl's first line, of the `running` code) are written into
    `<run_dir>.incomplete`, which is then renamed. A staging
    directory left by a start that was killed holds nothing else and is replaced (one that
    another start of the same run_dir still holds is not). A write that fails (permissions, a
    read-only filesystem, a full disk) is one line (ConfigError) and leaves no staging
    directory."""
    staging = run_dir.rstrip(os.sep) + ".incomplete"
    what = f"run_dir={run_dir}"

    def make_staging():
        if os.path.isdir(staging):
            with RunLock() as probe:
                probe.claim(staging, f"{staging} (another start of {what})")
            shutil.rmtree(staging)
        try:
            os.makedirs(staging)
            lock.claim(staging, what)
            with open(os.path.join(staging, CONFIG_FILE), "w") as fh:
                fh.write(config_yaml(cfg))
            provenance.append(staging, provenance.line("start", 0, running or provenance.code()))
        except OSError as err:
            shutil.rmtree(staging, ignore_errors=True)
            raise cannot_create(what, err) from None

    def write_step0():
        ckpts = Checkpoints(os.path.join(staging, CHECKPOINT_DIR))
        try:
            ckpts.save(0, state, resume_arg(staging))  # every process writes its shards
        except RunStopped as err:
            if distributed.is_lead():
                shutil.rmtree(staging, ignore_errors=True)
            cause = err.__cause__
            if cause is None:  # refused before writing: no room for it
                why = str(err).split(";")[0]
            elif rundir.disk_is_full(cause):
                why = rundir.write_failure(os.path.join(staging, CHECKPOINT_DIR), cause)
            else:
                why = first_line(cause)
            raise ConfigError(f"{what} cannot be written: its step-0 checkpoint failed "
                              f"({why})") from None
        finally:
            ckpts.close()

    def move_in():
        if os.path.exists(run_dir):
            shutil.rmtree(staging)
            raise ConfigError(f"{what} was created by another process while this run started: "
                              f"pick a new one, or python -m catsac_jax.train {resume_arg(run_dir)}")
        os.rename(staging, run_dir)

    distributed.on_every_process(make_staging, lead_only=True)  # also the barrier before the shards
    distributed.on_every_process(write_step0)
    distributed.barrier("step-0 checkpoint written")
    distributed.on_every_process(move_in, lead_only=True)
    return Checkpoints(os.path.join(run_dir, CHECKPOINT_DIR))


def resume_config(cfg: Config, given: set[str]) -> Config:
    run_dir = cfg.resume
    path = os.path.join(run_dir, CONFIG_FILE)
    if not os.path.isfile(path):
        raise ConfigError(f"resume={rundir.no_config(run_dir)}")
    try:
        saved = load_config(path)
    except Exception as err:  # OmegaConf and YAML errors: an edited or damaged file
        raise ConfigError(f"{path} cannot be read ({first_line(err)}): restore it to the "
                          "values the run was started with") from None
    try:
        check_saved(saved)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err} (edited? a run resumes with the values it was "
                          "started with)") from None
    for key in sorted(given):
        if key not in RESUME_OVERRIDABLE and key != "run_dir" and getattr(cfg, key) != getattr(saved, key):
            allowed = ", ".join(k for k in RESUME_OVERRIDABLE if k != "resume")
            raise ConfigError(f"{key}={getattr(cfg, key)} differs from the resumed run's "
                              f"{key}={getattr(saved, key)}; only {allowed} may change on resume")
    if "run_dir" in given and os.path.abspath(cfg.run_dir) != os.path.abspath(run_dir):
        raise ConfigError("run_dir and resume name different directories: a run resumes in place")
    overrides = {k: getattr(cfg, k) for k in given if k in RESUME_OVERRIDABLE and k != "resume"}
    return dataclasses.replace(saved, **overrides, resume=run_dir, run_dir=run_dir)


def check_saved(saved: Config) -> None:
    """What a resumed run's own config.yaml must satisfy before any override applies."""
    cfg = resolve(saved)
    check_loop_sizes(cfg)  # before the env, as `check_config` does
    envs.check(cfg.env, cfg.backend, cfg.reward)


def metrics_coverage(rows: list[dict], runs: int, eval_every: int) -> int:
    """The last step up to which every evaluation has its row for every run."""
    per_step = collections.Counter(r["step"] for r in rows)
    covered = 0
    while per_step[covered + eval_every] >= runs:
        covered += eval_every
    return covered


def resume_candidates(run_dir: str, runs: int, eval_every: int) -> tuple[list[int], list]:
    """The checkpoints a resume may continue from, newest first (intact by their file lists,
    and with every metrics row up to them in metrics.csv), and (step, why) of the others.
    ConfigError naming the file when there is none."""
    steps = checkpoint_steps(run_dir)
    if not steps:
        raise ConfigError(f"resume={run_dir} has no complete checkpoint to continue from")
    metrics = os.path.join(run_dir, METRICS_FILE)
    if steps[0] > 0 and not os.path.isfile(metrics):
        raise ConfigError(f"{metrics} is missing, but the run has checkpoints up to step "
                          f"{steps[0]}: put it back (a resume keeps the rows up to its checkpoint)")
    rows = read_metrics(run_dir)
    if steps[0] > 0 and not rows:
        raise ConfigError(f"{metrics} has no rows, but the run has checkpoints up to step "
                          f"{steps[0]}: put the original back")
    covered = metrics_coverage(rows, runs, eval_every)
    usable, skipped = [], []
    for step in steps:
        why = (f"{METRICS_FILE} has every row only up to step {covered} (cut short?)"
               if step > covered else checkpoints.damage(checkpoint_dir(run_dir, step)))
        if why:
            skipped.append((step, why))
        else:
            usable.append(step)
    if not usable:
        raise _none_intact(run_dir, skipped)
    return usable, skipped


def _none_intact(run_dir: str, skipped: list) -> ConfigError:
    return ConfigError(f"resume={run_dir} has no intact checkpoint: "
                       + "; ".join(f"step {step}: {why}" for step, why in skipped))


def checkpoint_dir(run_dir: str, step: int) -> str:
    return os.path.join(run_dir, CHECKPOINT_DIR, str(step))


def fitting(run_dir: str, usable: list[int], skipped: list, abstract_state) -> list[int]:
    """The usable checkpoints whose arrays are those `abstract_state` (from config.yaml)
    describes; one whose metadata cannot be read joins `skipped`. ConfigError, naming
    config.yaml, if a readable checkpoint has other arrays (the file was edited)."""
    fit = []
    for step in usable:
        try:
            stored = checkpoints.stored_arrays(checkpoint_dir(run_dir, step))
        except ValueError as err:
            skipped.append((step, str(err)))
            continue
        why = checkpoints.mismatch(stored, abstract_state)
        if why:
            raise ConfigError(f"{os.path.join(run_dir, CONFIG_FILE)} does not fit the run's "
                              f"checkpoint at step {step}: {why} (edited? a run resumes with "
                              "the values it was started with)")
        fit.append(step)
    if not fit:
        raise _none_intact(run_dir, skipped)
    return fit


def restore_newest(run_dir: str, fit: list[int], skipped: list, abstract_state):
    """(state, step) from the newest checkpoint in `fit` that reads back. One without a file
    list (older versions) that does not read back joins `skipped`; one whose files are as
    listed but that does not read back (out of memory, a passing I/O error) is not damage:
    ConfigError. ConfigError too if none reads back."""
    ckpts = Checkpoints(os.path.join(run_dir, CHECKPOINT_DIR))
    try:
        for step in fit:
            try:
                return ckpts.restore(step, abstract_state), step
            except Exception as err:  # orbax and tensorstore wrap the OSError in their own types
                if os.path.exists(os.path.join(checkpoint_dir(run_dir, step), checkpoints.FILES)):
                    # its files are as written: not damage, so nothing is set aside
                    raise ConfigError(f"the checkpoint at step {step} is intact but could not be "
                                      f"read ({first_line(err)}); run the same command again "
                                      "once that is fixed") from None
                skipped.append((step, f"it cannot be read ({first_line(err)})"))
    finally:
        ckpts.close()
    raise _none_intact(run_dir, skipped)


def kept_metrics(run_dir: str, step: int, cols: list[str]) -> list[dict]:
    """A resume's metrics.csv rows up to its checkpoint in the run's columns (rows past it are
    trained again, so they are dropped; a column the file lacks is written empty)."""
    rows = read_metrics(run_dir, step)
    if rows and set(rows[0]) - set(cols):
        raise ConfigError(f"{os.path.join(run_dir, METRICS_FILE)} has columns this run does "
                          "not write (edited?): put the original back")
    return [{c: r.get(c, "") for c in cols} for r in rows]


def set_aside(run_dir: str, skipped: list, step: int) -> None:
    """Move the checkpoints a resume skipped into skipped-checkpoints/ (kept, not deleted; the
    steps past the one resumed from are written again), saying which and why on stderr."""
    for skipped_step, why in sorted(skipped, reverse=True):
        source = checkpoint_dir(run_dir, skipped_step)
        target = os.path.join(run_dir, SKIPPED_DIR, str(skipped_step))
        n = 1
        while os.path.exists(target):
            target = os.path.join(run_dir, SKIPPED_DIR, f"{skipped_step}.{n}")
            n += 1
        os.makedirs(os.path.dirname(target), exist_ok=True)
        os.rename(source, target)
        print(f"warning: checkpoint at step {skipped_step} skipped: {why}; moved to {target}, "
              f"resuming from step {step}", file=sys.stderr, flush=True)


def record_resume(run_dir: str, cfg: Config, step: int, running: dict | None = None) -> None:
    """The resume's (`running`) code appended to provenance.jsonl. A resume that changes the
    run's length, checkpoint cadence, divergence handling or W&B project (RECORDED) rewrites
    config.yaml (atomically), so that the file describes the run as it now is; a summary.json
    left by the shorter run is removed, because the run is not finished until it reaches the
    new length; diverged.json forgets the runs carried on past a divergence after `step`
    (`rundir.keep_carried_on`). A write that fails stops the run in one line before it trains
    (RunStopped, exit 1); the checkpoint it resumes from is intact."""
    path = os.path.join(run_dir, CONFIG_FILE)
    try:
        provenance.append(run_dir, provenance.line("resume", step, running or provenance.code()))
        rundir.keep_carried_on(run_dir, step)
        saved = load_config(path)
        now = dataclasses.replace(saved, **{key: getattr(cfg, key) for key in RECORDED})
        if now != saved:
            rundir.write_atomically(path, config_yaml(now))
        summary = os.path.join(run_dir, SUMMARY_FILE)
        if step < cfg.total_steps and os.path.exists(summary):
            os.remove(summary)
    except OSError as err:
        fix = "free space" if rundir.disk_is_full(err) else "fix that"
        raise RunStopped(f"the resume could not be recorded in {run_dir} "
                         f"({rundir.write_failure(getattr(err, 'filename', None) or run_dir, err)}); "
                         f"nothing was trained and the checkpoint at step {step} is intact: "
                         f"{fix}, then run the same command again", 1) from err


# ---------------------------------------------------------------- before a run writes anything

def check_config(cfg: Config) -> Config:
    """Resolve and check everything that can be checked before allocating or writing."""
    cfg = resolve(cfg)
    check_loop_sizes(cfg)  # before the env: `cli.answer_at_once` checks these in this order
    envs.check(cfg.env, cfg.backend, cfg.reward)
    programs.device_count(cfg)
    metrics_log.check_wandb(cfg)
    return cfg


def prepare(cfg: Config, given: set[str] | None, lock: RunLock | None = None,
            running: dict | None = None) -> tuple[Config, list[int], list]:
    """The run's checked config (its run_dir filled in; a resume's from its config.yaml), the
    steps it may start from, newest first ([0] for a new run), and (step, why) of the
    checkpoints a resume cannot use. A resume then claims its directory (`lock`) and, given
    the `running` code, warns if it is not the code that trained its newest checkpoint.
    ConfigError before anything is allocated or written."""
    given = given_keys(cfg, given)
    cfg = dataclasses.replace(cfg, resume=rundir.user_path(cfg.resume),
                              run_dir=rundir.user_path(cfg.run_dir))
    if cfg.resume:
        cfg = resume_config(cfg, given)
    cfg = check_config(cfg)
    if jax.process_count() > 1 and not cfg.run_dir:
        raise ConfigError("a multi-process run needs run_dir= (one every host sees): the default "
                          "name holds each host's own clock")
    run_dir = cfg.run_dir or default_run_dir(cfg)
    if not cfg.resume and os.path.lexists(run_dir):
        if not os.path.isfile(os.path.join(run_dir, rundir.CONFIG_FILE)):
            raise ConfigError(f"run_dir={run_dir} already exists and is not a run directory "
                              "(no config.yaml): pick a new one")
        raise ConfigError(f"run_dir={run_dir} already exists: pick a new one, or "
                          f"python -m catsac_jax.train {resume_arg(run_dir)}")
    # Before minutes of compiling: a place the run could not write in is refused now.
    distributed.on_every_process(rundir.check_writable, run_dir,
                                 f"{'resume' if cfg.resume else 'run_dir'}={run_dir}", lead_only=True)
    usable, skipped = [0], []
    if cfg.resume:
        usable, skipped = resume_candidates(run_dir, runs(cfg), cfg.eval_every)
        if cfg.total_steps < usable[0]:
            raise ConfigError(f"total_steps={cfg.total_steps} is below the step of the run's "
                              f"latest checkpoint ({usable[0]}): a resume can only go on")
        if lock is not None:  # before anything is written; reading it was harmless
            distributed.on_every_process(lock.claim, run_dir, resume_arg(run_dir), lead_only=True)
        if running is not None:  # before compiling, so that the user can stop it
            warning = provenance.other_code(provenance.read(run_dir), usable[0], running)
            if warning:
                print(f"warning: {warning}", file=sys.stderr, flush=True)
            again = diverges_again(run_dir, usable[0], cfg.total_steps,
                                   runs(cfg) if cfg.on_divergence == "continue" else 0)
            if again:
                print(f"warning: {again}", file=sys.stderr, flush=True)
    return dataclasses.replace(cfg, run_dir=run_dir), usable, skipped


def diverges_again(run_dir: str, step: int, total_steps: int, carry_on: int = 0) -> str | None:
    """The warning for a resume from the checkpoint at `step` to `total_steps` that trains
    again through the step where the run met non-finite values (its diverged.json), or None.
    `carry_on`: with on_divergence=continue, the run count (the warning says the others go
    on where any is left)."""
    record = rundir.divergence(run_dir)
    if record is None or not step < record["first_nonfinite_step"] <= total_steps:
        return None
    stopped = set(record.get("runs", []))
    carried = {n for n, info in rundir.carried_on(run_dir).items() if info["chunk_end_step"] <= step}
    then = (f", and then trains the other runs on past {record.get('where', 'them')} "
            "(on_divergence=continue)" if carry_on - len(stopped | carried) > 0 else "")
    return (f"this run stopped on non-finite values from env step {record['first_nonfinite_step']} "
            f"({rundir.DIVERGED_FILE}); unless its code changed, this resume meets them again on a "
            f"CPU (a run is deterministic){then}")


def default_run_dir(cfg: Config) -> str:
    """runs/<env>-<algo>-<local time>, the env name as one path component (`dmc/CheetahRun`,
    `my.module:make`)."""
    env = cfg.env.replace("/", "-").replace(":", "-")
    return os.path.join("runs", f"{env}-{cfg.algo}-{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}")
