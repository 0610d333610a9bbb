"""`python -m catsac_jax.train key=value ...`: the thin host loop around the compiled chunks.

Everything per env step runs on the device inside `loop.train_chunk` (built and compiled by
`programs`); this module prepares the config and the step to start from, runs the chunks,
evaluations, reports (`metrics_log`) and checkpoints (`checkpoints`), and finishes the run
directory. `run(cfg)` is the same from Python. How a run stops early: `stops`.
"""

from __future__ import annotations

import sys

if __name__ == "__main__":  # before the imports below: --help and bad arguments answered at once
    from catsac_jax.cli import answer_at_once

    answer_at_once(sys.argv[1:])

import dataclasses
import datetime
import json
import os
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from catsac_jax import (
    distributed,
    enable_compilation_cache,
    envs,
    launch,
    lifecycle,
    loop,
    metrics_log,
    precision,
    programs,
    resources,
    rundir,
    sharding,
    stops,
)
from catsac_jax.checkpoints import Checkpoints
from catsac_jax.cli import parse_args, usage, wants_help
from catsac_jax.config import (
    Config,
    ConfigError,
    check_loop_sizes,
    default_of,
    grid_points,
    resolve,
    run_names,
    runs,
    value_text,
)
from catsac_jax.rundir import CHECKPOINT_DIR, SUMMARY_FILE
from catsac_jax.stops import RunStopped


@dataclass
class RunResult:
    state: loop.TrainState  # batched over runs (grid points x seeds)
    step: int  # env steps per seed
    rows: list[dict]  # metrics.csv rows, as written
    run_dir: str
    devices: int  # the run axis was split over this many devices
    compile_s: float  # compilation time of the chunk and evaluation programs
    wall_s: float
    config: Config  # as resolved and recorded in config.yaml


def run(cfg: Config, given: set[str] | None = None, progress: bool = True) -> RunResult:
    """Train (or resume) the run `cfg` describes; returns the final state and metrics rows.

    `given` lists the keys set explicitly (resume refuses changes to most keys); by default,
    the keys whose value differs from the Config default. Raises ConfigError before anything
    is allocated or written, and RunStopped when the run stops early (divergence, a failed
    write, SIGINT / SIGTERM) with its last checkpoint and the metrics up to it intact. A
    signal before the run has started raises RunStopped(before_start=True) at once, leaving
    the compilation under way to finish in a background thread.
    """
    sharding.one_cpu_device_per_core()  # no effect once JAX's backends have started
    # Several processes stop together at a chunk boundary (a process that left at once would
    # leave the others waiting in a collective).
    at_once = jax.process_count() == 1
    with stops.StopSignals(cfg.resume, at_once) as stop, lifecycle.RunLock() as lock:
        return _run(cfg, given, progress, stop, lock)


@dataclass
class _Prepared:
    """What a run has before it writes anything."""

    cfg: Config
    step: int
    progs: programs.Programs
    chunk: object
    evaluate: object
    cols: list[str]
    state: loop.TrainState
    rows: list[dict]  # a resume's metrics rows up to its checkpoint
    skipped: list  # (step, why) of the checkpoints a resume could not use
    compile_s: float


def _run(cfg: Config, given: set[str] | None, progress: bool, stop: stops.StopSignals,
         lock: lifecycle.RunLock) -> RunResult:
    wall_start = time.time()
    progress = progress and distributed.is_lead()  # only the lead process reports
    # Nothing is written before stop.start(), so until then a signal stops the run at once
    # (the work runs in a worker thread, leaving the main thread free to take the signal).
    p = stops.interruptible(_prepare_run, cfg, given, progress, lock)
    stop.start()
    cfg, step, state, rows = p.cfg, p.step, p.state, p.rows
    if cfg.resume:
        distributed.on_every_process(lifecycle.set_aside, cfg.run_dir, p.skipped, step,
                                     lead_only=True)
        checkpoints = Checkpoints(os.path.join(cfg.run_dir, CHECKPOINT_DIR))
    else:
        checkpoints = lifecycle.create(cfg.run_dir, cfg, p.progs.real_runs(state), lock)
    t = jax.device_put(jnp.asarray(step, jnp.int32), p.progs.shared)
    bar, last_saved, log = metrics_log.Progress(cfg.total_steps, step, progress), step, None
    try:
        log = _open_log(cfg, step, p.cols, rows)
        while step < cfg.total_steps:
            signum = distributed.max_over_processes(stop.received or 0)  # all stop at one chunk
            if signum:
                if last_saved != step:
                    checkpoints.save(step, p.progs.real_runs(state), cfg.run_dir)
                raise stops.interrupted(signum, step, cfg.run_dir)
            state, t, new_rows, sps = _chunk(cfg, p.chunk, p.evaluate, state, t, p.cols,
                                             checkpoints, p.progs.runs)
            step = int(t)
            distributed.on_every_process(  # only the lead process has a log
                lambda rows=new_rows, at=step: log.append(rows, at, checkpoints), lead_only=True)
            rows.extend(new_rows)
            bar.update(step, cfg.eval_every, sps, metrics_log.eval_text(cfg, new_rows))
            if step % cfg.checkpoint_every == 0 or step >= cfg.total_steps:
                checkpoints.save(step, p.progs.real_runs(state), cfg.run_dir)
                last_saved = step
    except BaseException:
        if log is not None:
            log.failed = True  # W&B shows the run as failed, not finished
        raise
    finally:
        bar.close()
        if log is not None:
            log.close()
        checkpoints.close()
    return _finish(cfg, p.progs.real_runs(state), step, rows, p.progs.devices, p.compile_s,
                   time.time() - wall_start)


def _prepare_run(cfg: Config, given: set[str] | None, progress: bool,
                 lock: lifecycle.RunLock) -> _Prepared:
    """Config, memory check, programs, compilation and the initial state (restored from the
    newest intact checkpoint for a resume): everything before the run writes anything."""
    cfg, usable, skipped = prepare(cfg, given, lock)
    env = envs.from_config(cfg)
    # Before anything that grows with the run count or a size is built: first from the sizes
    # alone (at once), then from one run's traced shapes.
    devices, phrase = programs.device_count(cfg), programs.runs_phrase(cfg)
    peak_runs = sharding.memory_runs(runs(cfg), devices)
    if cfg.memory_check:
        sized = resources.from_sizes(cfg, programs.transition_bytes(env), env.observation_size,
                                     env.action_size)
        distributed.on_every_process(resources.check_fits,
                                     resources.estimate(sized, peak_runs, devices), phrase)
    memory = resources.estimate(programs.footprint(cfg, env), peak_runs, devices)
    if cfg.memory_check:
        distributed.on_every_process(resources.check_fits, memory, phrase)
    progs = programs.build(cfg, env)
    inputs = programs.run_inputs(cfg, progs)
    shapes = programs.abstract_state(progs, inputs)
    stored = programs.stored_state(progs, shapes)  # checkpoints hold the real runs only
    if cfg.resume:  # a config.yaml edited to other sizes is refused before compiling
        usable = lifecycle.fitting(cfg.run_dir, usable, skipped, stored)
    if progress:
        print(f"{'resuming' if cfg.resume else 'starting'} {cfg.run_dir} at step {usable[0]}: "
              f"{cfg.env} {cfg.algo}, {_runs_description(cfg)} on {progs.devices} "
              f"{jax.default_backend()} device(s){_padding_description(progs)}; memory: "
              f"{memory.line()}", flush=True)
        flags = set(resources.cpu_info().get("flags", "").split())
        notice = precision.slow_bf16_notice(cfg.precision, jax.default_backend(), flags)
        if notice:
            print(notice, flush=True)
    # Compiled ahead of time, once each, before the state exists: compilation is the run's
    # memory peak, which then does not stack on the replay buffer; a later call with other
    # shapes fails instead of silently recompiling.
    with metrics_log.Phase("compiling the training and evaluation programs", "compiled",
                           progress) as compiling:
        chunk, evaluate = programs.compile_all(progs, shapes)
    compile_s = compiling.seconds
    cols = metrics_log.columns([n for n in chunk.out_info[2] if n != loop.NONFINITE],
                               shapes.learner.temperature.params.shape[1],
                               shapes.learner.spec.num_levels, cfg.sweep)
    rows = []
    if cfg.resume:
        state, step = lifecycle.restore_newest(cfg.run_dir, usable, skipped, stored)
        state = progs.pad(state)
        # Rows past the checkpoint are trained again, so they are dropped.
        rows = rundir.read_metrics(cfg.run_dir, step)
        if rows and set(rows[0]) - set(cols):  # missing ones are written empty
            raise ConfigError(f"{os.path.join(cfg.run_dir, rundir.METRICS_FILE)} has columns "
                              "this run does not write (edited?): put the original back")
        rows = [{c: r.get(c, "") for c in cols} for r in rows]
    else:
        state, step = jax.jit(progs.init, out_shardings=progs.per_seed)(*inputs), 0
        jax.block_until_ready(state)
        resources.release_freed_memory()
    return _Prepared(cfg, step, progs, chunk, evaluate, cols, state, rows, skipped, compile_s)


def _chunk(cfg: Config, chunk, evaluate, state, t, cols: list[str], checkpoints: Checkpoints,
           real_runs: int):
    """One compiled chunk and its evaluation; (state, t, metrics rows, env-steps/s) of the
    first `real_runs` runs (the rest are padding). Stops the run (nothing of the chunk saved)
    if any value was not finite."""
    chunk_start = time.time()
    state, t, summary = chunk(state, t)
    jax.block_until_ready(t)
    sps = cfg.eval_every / (time.time() - chunk_start)
    returns = evaluate(state, t)
    stats = None
    if state.learner.curiosity is not None:
        stats = (state.learner.curiosity.stats.mu, state.learner.curiosity.stats.sigma)
    summary, returns, table, stats = jax.tree.map(lambda x: x[:real_runs], distributed.fetch(
        (summary, returns, state.learner.temperature.params, stats)))
    diverged = stops.divergence(summary.pop(loop.NONFINITE), run_names(cfg), int(t),
                                checkpoints.latest(), cfg.run_dir)
    if diverged:
        raise RunStopped(diverged, 1)
    rows = metrics_log.rows(cfg, cols, state.learner.spec.num_levels, int(t), summary, returns,
                            table, stats, sps)
    return state, t, rows, sps


# ---------------------------------------------------------------- before and after the loop

def check_config(cfg: Config) -> Config:
    """Resolve and check everything that can be checked before allocating or writing."""
    cfg = resolve(cfg)
    check_loop_sizes(cfg)  # before the env: `cli.answer_at_once` checks these in this order
    envs.check(cfg.env, cfg.backend, cfg.reward)
    programs.device_count(cfg)
    metrics_log.check_wandb(cfg)
    return cfg


def prepare(cfg: Config, given: set[str] | None,
            lock: lifecycle.RunLock | None = None) -> tuple[Config, list[int], list]:
    """The run's checked config (its run_dir filled in; a resume's from its config.yaml), the
    steps it may start from, newest first ([0] for a new run), and (step, why) of the
    checkpoints a resume cannot use. A resume then claims its directory (`lock`).
    ConfigError before anything is allocated or written."""
    if given is None:
        given = {f.name for f in dataclasses.fields(Config) if getattr(cfg, f.name) != default_of(f)}
    cfg = dataclasses.replace(cfg, resume=rundir.user_path(cfg.resume),
                              run_dir=rundir.user_path(cfg.run_dir))
    if cfg.resume:
        cfg = lifecycle.resume_config(cfg, given)
    cfg = check_config(cfg)
    if jax.process_count() > 1 and not cfg.run_dir:
        raise ConfigError("a multi-process run needs run_dir= (one every host sees): the default "
                          "name holds each host's own clock")
    run_dir = cfg.run_dir or os.path.join(
        "runs", f"{_path_safe(cfg.env)}-{cfg.algo}-{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}")
    if not cfg.resume and os.path.lexists(run_dir):
        raise ConfigError(f"run_dir={run_dir} already exists: pick a new one, or "
                          f"{stops.resume_arg(run_dir)}")
    # Before minutes of compiling: a place the run could not write in is refused now.
    distributed.on_every_process(rundir.check_writable, run_dir,
                                 f"{'resume' if cfg.resume else 'run_dir'}={run_dir}", lead_only=True)
    usable, skipped = [0], []
    if cfg.resume:
        usable, skipped = lifecycle.resume_candidates(run_dir, runs(cfg), cfg.eval_every)
        if cfg.total_steps < usable[0]:
            raise ConfigError(f"total_steps={cfg.total_steps} is below the step of the run's "
                              f"latest checkpoint ({usable[0]}): a resume can only go on")
        if lock is not None:  # before anything is written; reading it was harmless
            distributed.on_every_process(lock.claim, run_dir, stops.resume_arg(run_dir),
                                         lead_only=True)
    return dataclasses.replace(cfg, run_dir=run_dir), usable, skipped


def _path_safe(env: str) -> str:
    """An env name as one path component (`dmc/CheetahRun`, `my.module:make`)."""
    return env.replace("/", "-").replace(":", "-")


def _padding_description(progs: programs.Programs) -> str:
    if progs.padded == progs.runs:
        return ""
    copies = progs.padded - progs.runs
    return (f" ({copies} cop{'y' if copies == 1 else 'ies'} of the last run added so that every "
            "device holds as many; their results are dropped)")


def _runs_description(cfg: Config) -> str:
    points = grid_points(cfg)
    return f"{cfg.seeds} seed(s)" if points == 1 else f"{points} grid points x {cfg.seeds} seed(s)"


def _open_log(cfg: Config, step: int, cols: list[str], kept: list[dict]):
    """The lead process's MetricsLog (None on the others), after recording a resume."""
    opened = []

    def open_log():
        if cfg.resume:
            lifecycle.record_resume(cfg.run_dir, cfg, step)
        opened.append(metrics_log.MetricsLog(cfg.run_dir, cfg, cols, kept, step, bool(cfg.resume)))

    distributed.on_every_process(open_log, lead_only=True)
    return opened[0] if opened else None


def _finish(cfg: Config, state, step: int, rows: list[dict], devices: int, compile_s: float,
            wall_s: float) -> RunResult:
    """summary.json (its presence marks a finished run) and the result."""
    summary = {"step": step, "seeds": cfg.seeds, "devices": devices}
    if cfg.sweep:  # per grid point: a mean over different hyperparameters would mean nothing
        summary["points"] = metrics_log.final_by_point(cfg, rows, step)
    else:
        final = [float(r["eval_return"]) for r in rows if int(r["step"]) == step]
        summary.update(final_eval_return_mean=float(np.mean(final)),
                       final_eval_return_std=float(np.std(final)))
    summary.update(compile_s=compile_s, wall_s=wall_s)
    if distributed.is_lead():
        with open(os.path.join(cfg.run_dir, SUMMARY_FILE), "w") as fh:
            json.dump(summary, fh, indent=2)
    return RunResult(state, step, rows, cfg.run_dir, devices, compile_s, wall_s, cfg)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if wants_help(argv):
        print(usage())
        return 0
    try:
        sharding.one_cpu_device_per_core()
        distributed.initialize_if_launched()  # before anything starts JAX's backends
        cfg, given = parse_args(argv)
        enable_compilation_cache()
        result = run(cfg, given)
    except (ConfigError, launch.LaunchError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except RunStopped as err:
        print(f"{'error' if err.exit_code == 1 else 'stopped'}: {err}", file=sys.stderr)
        if err.before_start:  # a compilation may still run in a worker thread: leave at once
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(err.exit_code)
        return err.exit_code
    except KeyboardInterrupt:  # Ctrl-C before the run's own handler was installed
        print("stopped: SIGINT before the run started: nothing was written; start it again "
              "with the same command", file=sys.stderr)
        return 130
    if not distributed.is_lead():
        return 0  # the lead process reports
    cfg = result.config
    if cfg.sweep:  # each grid point's return on a line of its own, below
        outcome = _runs_description(cfg)
    else:
        final = [float(r["eval_return"]) for r in result.rows if int(r["step"]) == result.step]
        outcome = f"eval_return {np.mean(final):.2f} +- {np.std(final):.2f} over {len(final)} seed(s)"
    print(f"done: step {result.step}, {outcome}, compile {result.compile_s:.1f} s, "
          f"wall {result.wall_s:.1f} s, run_dir {result.run_dir}")
    if cfg.sweep:
        for point in metrics_log.final_by_point(cfg, result.rows, result.step):
            values = ", ".join(f"{k}={value_text(point[k])}" for k in cfg.sweep)
            print(f"  {values}: eval_return {point['final_eval_return_mean']:.2f} +- "
                  f"{point['final_eval_return_std']:.2f} over {cfg.seeds} seed(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
