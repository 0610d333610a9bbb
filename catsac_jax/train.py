"""`python -m catsac_jax.train key=value ...`: the thin host loop around the compiled chunks.

Everything per env step runs on the device inside `loop.train_chunk` (built and compiled by
`programs`); this module prepares the config and the step to start from, runs the chunks,
evaluations, reports (`metrics_log`) and checkpoints (`checkpoints`), and finishes the run
directory. `run(cfg)` is the same from Python. How a run stops early: `stops`.
"""

from __future__ import annotations

import sys

if __name__ == "__main__":  # before the imports below: --help and bad arguments answered at once
    from catsac_jax.host.cli import answer_at_once

    answer_at_once(sys.argv[1:])

import dataclasses
import os
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from catsac_jax import enable_compilation_cache, envs, loop, provenance, rundir
from catsac_jax.config import Config, ConfigError, run_names
from catsac_jax.host import distributed, launch, metrics_log, precision_probe, programs, resources, stops
from catsac_jax.host.cli import parse_args, usage, wants_help
from catsac_jax.host.stops import RunStopped
from catsac_jax.loop import sharding
from catsac_jax.rundir import CHECKPOINT_DIR, lifecycle
from catsac_jax.rundir.checkpoints import Checkpoints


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
    drawable: bool = False  # whether render can draw its env (the done line offers it then)
    diverged: dict = dataclasses.field(default_factory=dict)  # runs trained on past NaN/Inf, by name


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
    running: dict | None  # the code that runs (provenance.code), on the lead process
    drawable: bool  # whether render can draw the env


def _run(cfg: Config, given: set[str] | None, progress: bool, stop: stops.StopSignals,
         lock: lifecycle.RunLock) -> RunResult:
    wall_start = time.time()
    given = lifecycle.given_keys(cfg, given)  # one set for the checks and the hints
    progress = progress and distributed.is_lead()  # only the lead process reports
    # Nothing is written before stop.start(), so until then a signal stops the run at once
    # (the work runs in a worker thread, leaving the main thread free to take the signal).
    p = stops.interruptible(_prepare_run, cfg, given, progress, lock)
    stop.start()
    cfg, step, state, rows = p.cfg, p.step, p.state, p.rows
    again = lifecycle.resume_words(cfg, given)  # what every hint's command resumes it with
    if cfg.resume:
        distributed.on_every_process(lifecycle.set_aside, cfg.run_dir, p.skipped, step,
                                     lead_only=True)
        checkpoints = Checkpoints(os.path.join(cfg.run_dir, CHECKPOINT_DIR))
    else:
        checkpoints = lifecycle.create(cfg.run_dir, cfg, p.progs.real_runs(state), lock, p.running)
    t = jax.device_put(jnp.asarray(step, jnp.int32), p.progs.shared)
    bar, last_saved, log = metrics_log.Progress(cfg.total_steps, step, progress), step, None
    # The runs on_divergence=continue trained on past non-finite values that the checkpoint
    # resumed from already holds (a resume from an older one meets the others again).
    carried = {name: info for name, info in rundir.carried_on(cfg.run_dir).items()
               if info["chunk_end_step"] <= step} if cfg.resume else {}
    try:
        log = _open_log(cfg, step, p.cols, rows, p.running, again)
        while step < cfg.total_steps:
            signum = distributed.max_over_processes(stop.received or 0)  # all stop at one chunk
            if signum:
                if last_saved != step:
                    checkpoints.save(step, p.progs.real_runs(state), again)
                raise stops.interrupted(signum, step, again)
            state, t, new_rows, sps = _chunk(cfg, p.chunk, p.evaluate, state, t, p.cols,
                                             checkpoints, p.progs.runs, carried, again, bar)
            step = int(t)
            distributed.on_every_process(  # only the lead process has a log
                lambda rows=new_rows, at=step: log.append(rows, at, checkpoints), lead_only=True)
            rows.extend(new_rows)
            bar.update(step, cfg.eval_every, sps, metrics_log.eval_text(cfg, new_rows))
            if step % cfg.checkpoint_every == 0 or step >= cfg.total_steps:
                checkpoints.save(step, p.progs.real_runs(state), again)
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
    wall_s = time.time() - wall_start
    if distributed.is_lead():
        metrics_log.write_summary(cfg, rows, step, p.progs.devices, p.compile_s, wall_s, again,
                                  carried)
    return RunResult(p.progs.real_runs(state), step, rows, cfg.run_dir, p.progs.devices,
                     p.compile_s, wall_s, cfg, p.drawable, carried)


def _prepare_run(cfg: Config, given: set[str] | None, progress: bool,
                 lock: lifecycle.RunLock) -> _Prepared:
    """Config, memory check, programs, compilation and the initial state (restored from the
    newest intact checkpoint for a resume): everything before the run writes anything."""
    running = provenance.code() if distributed.is_lead() else None  # before a user's edit
    cfg, usable, skipped = lifecycle.prepare(cfg, given, lock, running)
    env = envs.from_config(cfg)
    ratio = None  # bfloat16's speed as a share of float32's, probed on a CPU where it matters
    if cfg.precision in ("bfloat16", "auto") and jax.default_backend() == "cpu" and (
            progress or cfg.precision == "auto") and jax.process_count() == 1:
        timed = precision_probe.Shapes.of_run(cfg.batch_size, (cfg.hidden_size,) * cfg.hidden_layers,
                                              env.observation_size, env.action_size)
        ratio = precision_probe.bf16_speed(timed, precision_probe.cpu_kind(resources.cpu_info()))
    chosen_line = None
    if cfg.precision == "auto":  # a new run's choice; config.yaml records it, a resume keeps it
        chosen, chosen_line = precision_probe.auto(ratio)
        cfg = dataclasses.replace(cfg, precision=chosen)
    memory = programs.check_memory(cfg, env)
    progs = programs.build(cfg, env)
    inputs = programs.run_inputs(cfg, progs)
    shapes = programs.abstract_state(progs, inputs)
    stored = programs.stored_state(progs, shapes)  # checkpoints hold the real runs only
    if cfg.resume:  # a config.yaml edited to other sizes is refused before compiling
        usable = lifecycle.fitting(cfg.run_dir, usable, skipped, stored)
    if progress:
        print(f"{'resuming' if cfg.resume else 'starting'} {cfg.run_dir} at step {usable[0]}: "
              f"{cfg.env} {cfg.algo}, {programs.runs_description(cfg)} on {progs.devices} "
              f"{jax.default_backend()} device(s){progs.padding_description()}; memory: "
              f"{memory.line()}", flush=True)
        notice = chosen_line or (precision_probe.notice(ratio) if ratio is not None else None)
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
        rows = lifecycle.kept_metrics(cfg.run_dir, step, cols)
    else:
        state, step = jax.jit(progs.init, out_shardings=progs.per_seed)(*inputs), 0
        jax.block_until_ready(state)
        resources.release_freed_memory()
    return _Prepared(cfg, step, progs, chunk, evaluate, cols, state, rows, skipped, compile_s,
                     running, envs.drawable(env))


def _chunk(cfg: Config, chunk, evaluate, state, t, cols: list[str], checkpoints: Checkpoints,
           real_runs: int, carried: dict, again: str, bar: metrics_log.Progress):
    """One compiled chunk and its evaluation; (state, t, metrics rows, env-steps/s) of the
    first `real_runs` runs (the rest are padding). A non-finite value stops the run (nothing
    of the chunk saved), or with on_divergence=continue, while other runs are left, adds its
    runs to `carried` (by name; updated in place, recorded in diverged.json): their rows are
    NaN from this chunk on."""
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
    names = run_names(cfg)
    index = {name: i for i, name in enumerate(names)}
    diverged = stops.divergence(summary.pop(loop.NONFINITE), names, int(t), checkpoints.latest(),
                                cfg.run_dir, [index[n] for n in carried if n in index],
                                again if cfg.on_divergence == "stop" else None)
    if diverged:
        if cfg.on_divergence == "stop" or len(carried) + len(diverged["runs"]) >= real_runs:
            record = {**diverged, "carried_on": dict(carried)} if carried else diverged
            distributed.on_every_process(_record_divergence, cfg.run_dir, record, lead_only=True)
            raise RunStopped(record["message"], 1)
        carried.update(diverged["by_run"])
        warning = stops.carried_on_warning(diverged, int(t))
        record = {"carried_on": dict(carried), "message": warning}
        distributed.on_every_process(_record_divergence, cfg.run_dir, record, lead_only=True)
        if distributed.is_lead():
            bar.warn(record["message"])
    rows = metrics_log.rows(cfg, cols, state.learner.spec.num_levels, int(t), summary, returns,
                            table, stats, sps, {index[n] for n in carried if n in index})
    return state, t, rows, sps


def _record_divergence(run_dir: str, record: dict) -> None:
    """diverged.json, for `plot` and a later resume; a failed write of it is named in the
    stop's line (the results are intact either way)."""
    try:
        rundir.write_divergence(run_dir, record)
    except OSError as err:
        record["message"] += (f" ({rundir.DIVERGED_FILE} could not be written: "
                              f"{rundir.write_failure(getattr(err, 'filename', None) or run_dir, err)})")


def _open_log(cfg: Config, step: int, cols: list[str], kept: list[dict], running: dict | None,
              again: str):
    """The lead process's MetricsLog (None on the others), after recording a resume."""
    opened = []

    def open_log():
        if cfg.resume:
            lifecycle.record_resume(cfg.run_dir, cfg, step, running)
        opened.append(metrics_log.MetricsLog(cfg.run_dir, cfg, cols, kept, step, bool(cfg.resume),
                                             again))

    distributed.on_every_process(open_log, lead_only=True)
    return opened[0] if opened else None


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
    print("\n".join(metrics_log.done_lines(result.config, result.rows, result.step,
                                           result.compile_s, result.wall_s,
                                           programs.runs_description(result.config),
                                           result.drawable, result.diverged)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
