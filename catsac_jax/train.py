"""`python -m catsac_jax.train key=value ...`: the thin host loop around the compiled chunks.

Everything per env step runs on the device inside `loop.train_chunk`; this module only parses
the config, owns the run directory (config.yaml, metrics.csv, TensorBoard events,
checkpoints, summary.json), shows progress, and resumes. `run(cfg)` is the same from Python.
"""

from __future__ import annotations

import csv
import ctypes
import dataclasses
import datetime
import difflib
import functools
import json
import math
import os
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from catsac_jax import distributed, enable_compilation_cache, envs, learner, loop, resources, rundir, sharding
from catsac_jax.config import (
    SWEEPABLE,
    Config,
    ConfigError,
    at_point,
    default_of,
    field_help,
    grid,
    resolve,
    runs,
    value_text,
)
from catsac_jax.rundir import (
    CHECKPOINT_DIR,
    CONFIG_FILE,
    METRICS_FILE,
    SUMMARY_FILE,
    config_yaml,
    load_config,
)

CHECKPOINTS_KEPT = 3
# Keys that may change when resuming: none of them changes a shape or the past.
RESUME_OVERRIDABLE = ("total_steps", "checkpoint_every", "devices", "memory_check", "resume")
# Columns every metrics.csv starts with, in this order (the public part of the format).
BASE_COLUMNS = (
    "step", "seed", "eval_return", "eval_return_std", "env_steps_per_s", "critic_loss",
    "actor_loss", "alpha_loss", "alpha_mean", "alpha_min", "alpha_max", "entropy",
    "target_entropy", "q_mean", "curiosity_mean", "curiosity_std", "curiosity_mu",
    "curiosity_sigma", "reward_mean", "train_return", "episodes",
)
TIMING_COLUMNS = ("env_steps_per_s",)  # the only columns that differ between identical runs


# ---------------------------------------------------------------- command line

def usage() -> str:
    lines = ["usage: python -m catsac_jax.train [key=value ...]", "",
             "Trains CAT-SAC or SAC on a Brax environment. Keys (default: doc):"]
    for name, (default, doc) in field_help().items():
        shown = "" if default is None else str(default).lower() if isinstance(default, bool) else default
        if name == "sweep":
            lines.append("  sweep.<key>=v1,v2,...".ljust(34) + f" {doc}")
            continue
        lines.append(f"  {name}={shown}".ljust(34) + f" {doc}")
    return "\n".join(lines)


def parse_args(argv: list[str]) -> tuple[Config, set[str]]:
    """`key=value` arguments -> (config, keys given). Raises ConfigError with one line."""
    names = [f.name for f in dataclasses.fields(Config)]
    int_fields = {f.name for f in dataclasses.fields(Config) if f.type in ("int", int)}
    merged = OmegaConf.structured(Config)
    given = set()
    sweep: dict[str, list[float]] = {}
    for arg in argv:
        key, sep, value = arg.partition("=")
        if not sep or not key:
            raise ConfigError(f"expected key=value, got {arg!r} (see --help)")
        if key.startswith("sweep."):
            _parse_sweep(key.removeprefix("sweep."), value, names, sweep)
            given.add("sweep")
            continue
        if key not in names:
            close = difflib.get_close_matches(key, names, n=1)
            hint = f" (did you mean {close[0]}?)" if close else " (see --help)"
            raise ConfigError(f"unknown key {key!r}{hint}")
        if key in given:
            raise ConfigError(f"key {key!r} given twice")
        if key in int_fields:  # accept 1e6 and 200_000 for integer keys
            try:
                as_float = float(value)
                if as_float.is_integer():
                    value = str(int(as_float))
            except ValueError:
                pass
        given.add(key)
        try:
            merged = OmegaConf.merge(merged, OmegaConf.from_dotlist([f"{key}={value}"]))
        except OmegaConfBaseException:
            kind = {"int": "an integer", "float": "a number", "bool": "true or false",
                    "str": "a string"}
            ftype = next(f.type for f in dataclasses.fields(Config) if f.name == key)
            wanted = kind.get(str(ftype).replace(" | None", ""), "a valid value")
            raise ConfigError(f"{key}={value} is not {wanted}") from None
    both = sorted(set(sweep) & given)
    if both:
        raise ConfigError(f"{both[0]} is both set and swept: give {both[0]}=... or sweep.{both[0]}=...")
    cfg = OmegaConf.to_object(merged)
    return (dataclasses.replace(cfg, sweep=sweep) if sweep else cfg), given


def _parse_sweep(key: str, values: str, names: list[str], sweep: dict) -> None:
    """One `sweep.<key>=v1,v2,...` argument into `sweep`; the grid itself is checked by
    `config.resolve` (sweepable key, ranges, that the run uses the key)."""
    if key not in names:
        close = difflib.get_close_matches(key, SWEEPABLE, n=1)
        hint = f" (did you mean sweep.{close[0]}?)" if close else f" (sweepable: {', '.join(SWEEPABLE)})"
        raise ConfigError(f"unknown key 'sweep.{key}'{hint}")
    if key in sweep:
        raise ConfigError(f"key 'sweep.{key}' given twice")
    try:
        sweep[key] = [float(v) for v in values.split(",")]
    except ValueError:
        raise ConfigError(f"sweep.{key}={values} is not a comma-separated list of numbers") from None


# ---------------------------------------------------------------- run directory

def _default_run_dir(cfg: Config) -> str:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return os.path.join("runs", f"{cfg.env}-{cfg.algo}-{stamp}")


def check_config(cfg: Config) -> Config:
    """Resolve and check everything that can be checked before allocating or writing."""
    cfg = resolve(cfg)
    if cfg.env not in envs.names():
        raise ConfigError(f"env={cfg.env} is not a Brax environment; choose one of: "
                          f"{', '.join(envs.names())}")
    if cfg.backend not in envs.BACKENDS:
        raise ConfigError(f"backend={cfg.backend} is not one of: {', '.join(envs.BACKENDS)}")
    if cfg.eval_every % cfg.num_envs:
        raise ConfigError(f"eval_every={cfg.eval_every} must be a multiple of num_envs={cfg.num_envs}")
    if cfg.total_steps % cfg.eval_every:
        raise ConfigError(f"total_steps={cfg.total_steps} must be a multiple of eval_every={cfg.eval_every}")
    if cfg.checkpoint_every % cfg.eval_every:
        raise ConfigError(f"checkpoint_every={cfg.checkpoint_every} must be a multiple of "
                          f"eval_every={cfg.eval_every}")
    if cfg.learning_starts < cfg.batch_size:
        raise ConfigError(f"learning_starts={cfg.learning_starts} must be >= batch_size={cfg.batch_size}")
    if cfg.batch_size > cfg.buffer_size:
        raise ConfigError(f"batch_size={cfg.batch_size} exceeds buffer_size={cfg.buffer_size}")
    if cfg.num_envs > cfg.buffer_size:
        raise ConfigError(f"num_envs={cfg.num_envs} exceeds buffer_size={cfg.buffer_size}")
    sharding.device_count(cfg.devices, runs(cfg), _runs_phrase(cfg))
    return cfg


def _runs_phrase(cfg: Config) -> str:
    """How a device-count error names the runs: `seeds=4`, or the grid's runs."""
    points = len(grid(cfg))
    if points == 1:
        return f"seeds={cfg.seeds}"
    return f"the {runs(cfg)} runs ({points} grid points x {cfg.seeds} seeds)"


def _runs_description(cfg: Config) -> str:
    points = len(grid(cfg))
    return f"{cfg.seeds} seed(s)" if points == 1 else f"{points} grid points x {cfg.seeds} seed(s)"


def run_names(cfg: Config) -> list[str]:
    """One name per run of the program, in order: the seed, after the grid point if swept."""
    return [", ".join([*(f"{k}={value_text(v)}" for k, v in point.items()), f"seed {cfg.seed + s}"])
            if point else str(cfg.seed + s) for point in grid(cfg) for s in range(cfg.seeds)]


def _resume_config(cfg: Config, given: set[str]) -> Config:
    run_dir = cfg.resume
    path = os.path.join(run_dir, CONFIG_FILE)
    if not os.path.isfile(path):
        raise ConfigError(f"resume={run_dir} has no {CONFIG_FILE}: not a catsac_jax run directory")
    saved = load_config(path)
    for key in sorted(given):
        if key not in RESUME_OVERRIDABLE and key != "run_dir" and getattr(cfg, key) != getattr(saved, key):
            raise ConfigError(f"{key}={getattr(cfg, key)} differs from the resumed run's "
                              f"{key}={getattr(saved, key)}; only {', '.join(RESUME_OVERRIDABLE[:-1])} "
                              "may change on resume")
    if "run_dir" in given and os.path.abspath(cfg.run_dir) != os.path.abspath(run_dir):
        raise ConfigError("run_dir and resume name different directories: a run resumes in place")
    overrides = {k: getattr(cfg, k) for k in given if k in RESUME_OVERRIDABLE and k != "resume"}
    return dataclasses.replace(saved, **overrides, resume=run_dir, run_dir=run_dir)


# ---------------------------------------------------------------- the run

@dataclass
class RunResult:
    state: loop.TrainState  # batched over runs (grid points x seeds)
    step: int  # env steps per seed
    rows: list[dict]  # metrics.csv rows, as written
    run_dir: str
    devices: int  # the seed axis was split over this many devices
    compile_s: float  # compilation time of the chunk and evaluation programs
    wall_s: float
    config: Config  # as resolved and recorded in config.yaml


class _Checkpoints:
    """Orbax checkpoints of the whole TrainState; each write is atomic (orbax commits a
    finished temporary directory by renaming it).

    Orbax refuses zero-size arrays (MJX keeps some, e.g. `act` of models without
    activations), so leaves are stored by path name and empty ones rebuilt from the shapes.
    """

    def __init__(self, directory: str):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self.directory = os.path.abspath(directory)
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=CHECKPOINTS_KEPT,
                                                 enable_async_checkpointing=False),
        )

    @staticmethod
    def _named_leaves(tree) -> dict:
        leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
        named = {}
        for path, leaf in leaves:
            if math.prod(leaf.shape) > 0:
                name = rundir.leaf_name(path)
                named[name] = leaf
        return named

    def latest(self) -> int | None:
        """Read from disk, so it stays right after a failed write."""
        return rundir.latest_checkpoint(os.path.dirname(self.directory))

    def save(self, step: int, state: loop.TrainState) -> None:
        self.manager.save(step, args=self._ocp.args.StandardSave(self._named_leaves(state)),
                          force=True)
        self.manager.wait_until_finished()

    def restore(self, step: int, abstract_state) -> loop.TrainState:
        """The checkpoint at `step`, each leaf placed as its abstract leaf's sharding says (the
        run's devices, which may differ from those of the run that wrote it)."""
        restored = self.manager.restore(
            step, args=self._ocp.args.StandardRestore(self._named_leaves(abstract_state)))
        leaves, treedef = jax.tree_util.tree_flatten_with_path(abstract_state)
        out = []
        for path, leaf in leaves:
            name = rundir.leaf_name(path)
            out.append(restored[name] if name in restored
                       else jax.device_put(jnp.zeros(leaf.shape, leaf.dtype), leaf.sharding))
        return jax.tree_util.tree_unflatten(treedef, out)

    def close(self) -> None:
        self.manager.close()


def _rows_for_chunk(step, summary, returns, table, stats, sps, columns, cfg, num_levels):
    rows = []
    members = [(point, cfg.seed + s) for point in grid(cfg) for s in range(cfg.seeds)]
    for i, (point, seed) in enumerate(members):
        row = {"step": step, "seed": seed, **point, "eval_return": float(np.mean(returns[i])),
               "eval_return_std": float(np.std(returns[i])), "env_steps_per_s": sps}
        for name, value in summary.items():
            if name == "level_fraction":
                for j, frac in enumerate(value[i]):
                    row[f"level_{j - num_levels}"] = float(frac)
            elif name in columns:
                row[name] = float(value[i])
        for j, la in enumerate(table[i]):
            level = 0 if table.shape[1] == 1 else j - num_levels
            row[f"alpha_level_{level}"] = float(np.exp(la))
        if stats is not None:
            row["curiosity_mu"], row["curiosity_sigma"] = float(stats[0][i]), float(stats[1][i])
        rows.append({c: row.get(c, "") for c in columns})
    return rows


def _columns(summary_names, table_size: int, num_levels: int, swept=()) -> list[str]:
    """BASE_COLUMNS (a sweep's keys right after `seed`), the other summary entries, the level
    fractions and the table's temperatures."""
    extra = sorted(n for n in summary_names
                   if n not in BASE_COLUMNS and n not in ("level_fraction", loop.NONFINITE))
    levels = [f"level_{k}" for k in range(-num_levels, num_levels + 1)]
    alphas = (["alpha_level_0"] if table_size == 1
              else [f"alpha_level_{k}" for k in range(-num_levels, num_levels + 1)])
    return list(BASE_COLUMNS[:2]) + list(swept) + list(BASE_COLUMNS[2:]) + extra + levels + alphas


class _Progress:
    """A tqdm bar on a terminal; one plain line per chunk otherwise (logs, CI)."""

    def __init__(self, total: int, initial: int, enabled: bool):
        self.enabled = enabled
        self.bar = None
        self.start = time.time()
        self.initial = initial
        self.total = total
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True)

    def update(self, step: int, steps: int, sps: float, eval_mean: float) -> None:
        if self.bar is not None:
            self.bar.update(steps)
            self.bar.set_postfix(sps=f"{sps:.0f}", eval=f"{eval_mean:.1f}")
        elif self.enabled:
            done = step - self.initial
            eta = (self.total - step) * (time.time() - self.start) / max(done, 1)
            print(f"step {step}/{self.total}  eval_return {eval_mean:.2f}  env-steps/s {sps:.0f}  "
                  f"ETA {datetime.timedelta(seconds=int(eta))}", flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


@dataclass(frozen=True)
class Programs:
    """A run's three programs, each device running its block of seeds (`sharding`)."""

    devices: int
    per_seed: jax.sharding.NamedSharding  # of every state leaf and summary entry
    shared: jax.sharding.NamedSharding  # of the env-step counter
    init: object  # (keys [runs, 2], Hyper [runs]) -> TrainState (vmapped, not jitted: eval_shape uses it)
    chunk: object  # jitted (state, t) -> (state, t, summary); donates the state
    evaluate: object  # jitted (state, t) -> returns [runs, eval_episodes]


def programs(cfg: Config, env) -> Programs:
    spec = loop.LoopSpec.from_config(cfg)
    devices = sharding.device_count(cfg.devices, runs(cfg), _runs_phrase(cfg))
    mesh = sharding.seed_mesh(devices)
    per_seed, shared = sharding.per_seed(mesh), sharding.shared(mesh)
    seed_fn = functools.partial(sharding.over_seeds, mesh=mesh)
    state_and_t = (sharding.PER_SEED, sharding.SHARED)
    init = seed_fn(jax.vmap(lambda k, hp: loop.init(cfg, env, k, hp)),
                   in_specs=(sharding.PER_SEED, sharding.PER_SEED), out_specs=sharding.PER_SEED)
    chunk = jax.jit(
        seed_fn(functools.partial(loop.train_chunk, spec, env), in_specs=state_and_t,
                out_specs=(sharding.PER_SEED, sharding.SHARED, sharding.PER_SEED)),
        in_shardings=(per_seed, shared), out_shardings=(per_seed, shared, per_seed),
        donate_argnums=0)
    evaluate = jax.jit(
        seed_fn(functools.partial(loop.evaluate, spec, env), in_specs=state_and_t,
                out_specs=sharding.PER_SEED),
        in_shardings=(per_seed, shared), out_shardings=per_seed)
    return Programs(devices, per_seed, shared, init, chunk, evaluate)


def run_inputs(cfg: Config, progs: Programs) -> tuple[jax.Array, learner.Hyper]:
    """What `progs.init` builds the runs from, placed on their devices: keys [runs, 2] and
    hyperparameters [runs]. Run g * seeds + s is seed s of grid point g and gets the key of
    seed s of a run without the sweep, so a grid point trains as that run would."""
    points = grid(cfg)
    keys = jnp.tile(loop.seed_keys(cfg.seed, cfg.seeds), (len(points), 1))
    per_run = [learner.Hyper.from_config(at_point(cfg, p)) for p in points for _ in range(cfg.seeds)]
    hp = jax.tree.map(lambda *values: jnp.stack(values), *per_run)
    return jax.device_put((keys, hp), progs.per_seed)


def abstract_state(progs: Programs, inputs):
    """Shapes, dtypes and placement of the TrainState `progs.init(*inputs)` would build."""
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=progs.per_seed),
                        jax.eval_shape(progs.init, *inputs))


def compile_programs(progs: Programs, state_shapes):
    """The chunk and evaluation compiled for `state_shapes`, one after the other: compiling
    them in parallel threads saved ~1 s of ~29 s here but added ~560 MiB to the run's peak
    memory (experiments/memory.py). The heap compilation freed then goes back to the OS."""
    t_shape = jax.ShapeDtypeStruct((), jnp.int32, sharding=progs.shared)
    evaluate = progs.evaluate.lower(state_shapes, t_shape).compile()
    _release_freed_memory()
    chunk = progs.chunk.lower(state_shapes, t_shape).compile()
    _release_freed_memory()
    return chunk, evaluate


class RunStopped(Exception):
    """The run stopped before `total_steps` with everything up to its last checkpoint kept.
    `exit_code` is the command line's: 1 for divergence or a failed write, 128 + the signal
    number for an interrupt."""

    def __init__(self, message: str, exit_code: int):
        super().__init__(message)
        self.exit_code = exit_code


class _StopSignals:
    """While active, SIGINT and SIGTERM ask the host loop to stop after the current chunk
    (then it checkpoints); a second one of the same signal acts as usual, i.e. kills."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.received: int | None = None
        self._previous = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():  # only it may set handlers
            self._previous = {sig: signal.signal(sig, self._handle) for sig in self.SIGNALS}
        return self

    def _handle(self, signum, frame):
        self.received = signum
        signal.signal(signum, signal.SIG_DFL)
        print(f"{signal.Signals(signum).name}: stopping after the current chunk with a checkpoint "
              "(send it again to kill at once)", file=sys.stderr, flush=True)

    def __exit__(self, *exc_info):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}"


def _save(checkpoints: _Checkpoints, step: int, state, run_dir: str) -> None:
    try:
        checkpoints.save(step, state)
    except Exception as err:  # orbax and tensorstore wrap the OSError in their own types
        raise RunStopped(
            f"the checkpoint at step {step} could not be written ({_first_line(err)}); the "
            f"previous one (step {checkpoints.latest()}) is intact: free space or fix "
            f"permissions, then resume={run_dir}", 1) from err


def _create_run_dir(run_dir: str, cfg: Config, state) -> _Checkpoints:
    """The run directory appears resumable or not at all: config.yaml and the step-0
    checkpoint are written into `<run_dir>.incomplete`, which is then renamed. A staging
    directory left by a start that was killed holds nothing else and is replaced."""
    staging = run_dir.rstrip(os.sep) + ".incomplete"

    def make_staging():
        shutil.rmtree(staging, ignore_errors=True)
        os.makedirs(staging)
        with open(os.path.join(staging, CONFIG_FILE), "w") as fh:
            fh.write(config_yaml(cfg))

    _on_every_process(make_staging, lead_only=True)  # also the barrier before the shards
    checkpoints = _Checkpoints(os.path.join(staging, CHECKPOINT_DIR))
    _save(checkpoints, 0, state, staging)  # every process writes its shards
    checkpoints.close()
    distributed.barrier("step-0 checkpoint written")
    _on_every_process(os.rename, staging, run_dir, lead_only=True)
    return _Checkpoints(os.path.join(run_dir, CHECKPOINT_DIR))


def _record_resume(run_dir: str, cfg: Config, step: int) -> None:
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


def _divergence(nonfinite: dict, names: list[str], step: int, last_checkpoint,
                run_dir: str) -> str | None:
    """The message for the non-finite quantities of a chunk, or None if all were finite;
    `names` are the runs' names (`run_names`)."""
    first = {name: int(steps[steps >= 0].min()) for name, steps in nonfinite.items() if np.any(steps >= 0)}
    if not first:
        return None
    bad = sorted({int(i) for steps in nonfinite.values() for i in np.flatnonzero(steps >= 0)})
    what = ", ".join(f"{name} (step {s})" for name, s in sorted(first.items(), key=lambda kv: kv[1]))
    kind = "seed(s)" if all(names[i].isdigit() for i in bad) else "run(s)"
    return (f"non-finite values in {kind} {'; '.join(names[i] for i in bad)} from env step "
            f"{min(first.values())}: {what}; the chunk ending at step {step} was not saved; "
            f"metrics.csv and the checkpoint at step {last_checkpoint} are intact (resume={run_dir} "
            "continues from there)")


def run(cfg: Config, given: set[str] | None = None, progress: bool = True) -> RunResult:
    """Train (or resume) the run `cfg` describes; returns the final state and metrics rows.

    `given` lists the keys set explicitly (resume refuses changes to most keys); by default,
    the keys whose value differs from the Config default. Raises ConfigError before anything
    is allocated or written, and RunStopped when the run stops early (divergence, a failed
    write, SIGINT / SIGTERM) with its last checkpoint and the metrics up to it intact.
    """
    with _StopSignals() as stop:
        return _run(cfg, given, progress, stop)


def _run(cfg: Config, given: set[str] | None, progress: bool, stop: _StopSignals) -> RunResult:
    wall_start = time.time()
    if given is None:
        given = {f.name for f in dataclasses.fields(Config) if getattr(cfg, f.name) != default_of(f)}
    if cfg.resume:
        cfg = _resume_config(cfg, given)
    cfg = check_config(cfg)
    if jax.process_count() > 1 and not cfg.run_dir:
        raise ConfigError("a multi-process run needs run_dir= (one every host sees): the default "
                          "name holds each host's own clock")
    run_dir = cfg.run_dir or _default_run_dir(cfg)
    if not cfg.resume and os.path.exists(run_dir):
        raise ConfigError(f"run_dir={run_dir} already exists: pick a new one, or resume={run_dir}")
    cfg = dataclasses.replace(cfg, run_dir=run_dir)
    checkpoints, step = None, 0
    if cfg.resume:
        step = rundir.latest_checkpoint(run_dir)
        if step is None:
            raise ConfigError(f"resume={run_dir} has no complete checkpoint to continue from")

    lead = distributed.is_lead()  # the one process (of a multi-host run) that writes files
    progress = progress and lead
    env = envs.make(cfg.env, cfg.backend)
    progs = programs(cfg, env)
    inputs = run_inputs(cfg, progs)
    state_shapes = abstract_state(progs, inputs)
    memory = resources.estimate(state_shapes, progs.devices)
    if cfg.memory_check:
        _on_every_process(resources.check_fits, memory)
    if progress:
        print(f"{'resuming' if cfg.resume else 'starting'} {run_dir} at step {step}: {cfg.env} "
              f"{cfg.algo}, {_runs_description(cfg)} on {progs.devices} {jax.default_backend()} "
              f"device(s); memory: {memory.line()}", flush=True)

    # Compiled ahead of time, once each: a later call with other shapes fails instead of
    # silently recompiling. Compiled before the state exists: compilation is the run's memory
    # peak, which then does not stack on the replay buffer.
    compile_start = time.time()
    chunk, evaluate = compile_programs(progs, state_shapes)
    compile_s = time.time() - compile_start

    metrics_path = os.path.join(run_dir, METRICS_FILE)
    if cfg.resume:
        checkpoints = _Checkpoints(os.path.join(run_dir, CHECKPOINT_DIR))
        state = checkpoints.restore(step, state_shapes)
        rows = rundir.read_metrics(run_dir, step)  # rows past the checkpoint are trained again
    else:
        state = jax.jit(progs.init, out_shardings=progs.per_seed)(*inputs)
        _release_freed_memory()
        checkpoints = _create_run_dir(run_dir, cfg, state)
        rows = []
    t = jax.device_put(jnp.asarray(step, jnp.int32), progs.shared)

    num_levels = state.learner.spec.num_levels
    summary_names = chunk.out_info[2].keys()
    columns = _columns(summary_names, state.learner.temperature.params.shape[1], num_levels,
                       cfg.sweep)
    names = run_names(cfg)
    tags = ["".join(f"{k}={value_text(v)}," for k, v in point.items()) + f"seed{cfg.seed + s}"
            for point in grid(cfg) for s in range(cfg.seeds)]  # TensorBoard: <column>/<tag>
    outputs = {}  # process 0's open files

    def open_outputs():
        if cfg.resume:
            _record_resume(run_dir, cfg, step)
        tmp_path = metrics_path + ".tmp"
        with open(tmp_path, "w", newline="") as fh:  # rows past the checkpoint are dropped
            rewrite = csv.DictWriter(fh, fieldnames=columns)
            rewrite.writeheader()
            rewrite.writerows(rows)
        os.replace(tmp_path, metrics_path)

        from tensorboardX import SummaryWriter

        outputs["tb"] = SummaryWriter(os.path.join(run_dir, "tensorboard"))
        outputs["csv"] = open(metrics_path, "a", newline="")

    _on_every_process(open_outputs, lead_only=True)
    tb, csv_file = outputs.get("tb"), outputs.get("csv")
    writer = csv.DictWriter(csv_file, fieldnames=columns) if lead else None
    last_saved = step  # the same on every process (a directory listing may lag on NFS)
    bar = _Progress(cfg.total_steps, step, progress)
    stop_signal = 0
    try:
        while step < cfg.total_steps:
            stop_signal = distributed.max_over_processes(stop.received or 0)
            if stop_signal:
                break
            chunk_start = time.time()
            state, t, summary = chunk(state, t)
            jax.block_until_ready(t)
            sps = cfg.eval_every / (time.time() - chunk_start)
            returns = evaluate(state, t)
            stats = None
            if state.learner.curiosity is not None:
                stats = (state.learner.curiosity.stats.mu, state.learner.curiosity.stats.sigma)
            summary, returns, table, stats = distributed.fetch(
                (summary, returns, state.learner.temperature.params, stats))
            diverged = _divergence(summary.pop(loop.NONFINITE), names, int(t),
                                   checkpoints.latest(), run_dir)
            if diverged:
                raise RunStopped(diverged, 1)
            step = int(t)
            new_rows = _rows_for_chunk(step, summary, returns, table, stats, sps, columns,
                                       cfg, num_levels)
            _on_every_process(_append_rows, writer, csv_file, new_rows, checkpoints, run_dir,
                              lead_only=True)
            if lead:
                for row, tag in zip(new_rows, tags, strict=True):
                    for name in columns[2 + len(cfg.sweep):]:
                        if row[name] != "" and math.isfinite(row[name]):
                            tb.add_scalar(f"{name}/{tag}", row[name], step)
                tb.flush()
            rows.extend(new_rows)
            bar.update(step, cfg.eval_every, sps, float(np.mean(returns)))
            if step % cfg.checkpoint_every == 0 or step >= cfg.total_steps:
                _save(checkpoints, step, state, run_dir)
                last_saved = step
        if step < cfg.total_steps:  # stopped by a signal
            if last_saved != step:
                _save(checkpoints, step, state, run_dir)
            name = signal.Signals(stop_signal).name
            raise RunStopped(f"{name} at step {step}: checkpoint saved; continue with "
                             f"python -m catsac_jax.train resume={run_dir}", 128 + stop_signal)
    finally:
        bar.close()
        for output in outputs.values():
            output.close()
        checkpoints.close()

    final = [float(r["eval_return"]) for r in rows if int(r["step"]) == step]
    wall_s = time.time() - wall_start
    summary = {"step": step, "seeds": cfg.seeds, "devices": progs.devices,
               "final_eval_return_mean": float(np.mean(final)),
               "final_eval_return_std": float(np.std(final)), "compile_s": compile_s,
               "wall_s": wall_s}
    if cfg.sweep:
        summary["points"] = final_by_point(cfg, rows, step)
    if lead:
        with open(os.path.join(run_dir, SUMMARY_FILE), "w") as fh:
            json.dump(summary, fh, indent=2)
    return RunResult(state, step, rows, run_dir, progs.devices, compile_s, wall_s, cfg)


def _on_every_process(action, *args, lead_only: bool = False) -> None:
    """Run `action(*args)` (on process 0 only if `lead_only`); if it raises on any process, every
    process stops, so that none waits forever at the next collective. One process: just run."""
    error = None
    if not lead_only or distributed.is_lead():
        try:
            action(*args)
        except Exception as err:
            error = err
    if distributed.max_over_processes(int(error is not None)):
        if error is not None:
            raise error
        raise RunStopped("another process of this multi-process run stopped with an error (see "
                         "its output)", 1)


def _append_rows(writer, csv_file, rows, checkpoints, run_dir) -> None:
    """A chunk's rows on disk (fsynced) before anything depends on them."""
    try:
        writer.writerows(rows)
        csv_file.flush()
        os.fsync(csv_file.fileno())
    except OSError as err:
        raise RunStopped(f"metrics.csv could not be written ({_first_line(err)}); the "
                         f"checkpoint at step {checkpoints.latest()} and the rows up to it "
                         f"are intact: free space, then resume={run_dir}", 1) from err


def final_by_point(cfg: Config, rows: list[dict], step: int) -> list[dict]:
    """Each grid point's values with the mean and std over its seeds of the return at `step`."""
    out = []
    for point in grid(cfg):
        final = [r["eval_return"] for r in rows
                 if r["step"] == step and all(r[k] == v for k, v in point.items())]
        out.append({**point, "final_eval_return_mean": float(np.mean(final)),
                    "final_eval_return_std": float(np.std(final))})
    return out


def _release_freed_memory() -> None:
    """Hand the heap that compilation freed back to the OS (glibc keeps it otherwise, and the
    resident size stays at the compile peak for the whole run); a no-op without glibc."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help", "help") for a in argv):
        print(usage())
        return 0
    try:
        distributed.initialize_if_launched()  # first: before anything touches JAX's backends
        cfg, given = parse_args(argv)
        enable_compilation_cache()
        result = run(cfg, given)
    except (ConfigError, distributed.LaunchError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except RunStopped as err:
        print(f"{'error' if err.exit_code == 1 else 'stopped'}: {err}", file=sys.stderr)
        return err.exit_code
    if not distributed.is_lead():
        return 0  # the lead process reports
    cfg = result.config
    final = [float(r["eval_return"]) for r in result.rows if int(r["step"]) == result.step]
    print(f"done: step {result.step}, eval_return {np.mean(final):.2f} +- {np.std(final):.2f} "
          f"over {len(final)} {'run(s)' if cfg.sweep else 'seed(s)'}, compile {result.compile_s:.1f} s, "
          f"wall {result.wall_s:.1f} s, run_dir {result.run_dir}")
    if cfg.sweep:
        for point in final_by_point(cfg, result.rows, result.step):
            values = ", ".join(f"{k}={value_text(point[k])}" for k in cfg.sweep)
            print(f"  {values}: eval_return {point['final_eval_return_mean']:.2f} +- "
                  f"{point['final_eval_return_std']:.2f} over {cfg.seeds} seed(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
