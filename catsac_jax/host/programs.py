"""A run's compiled programs: its init, chunk and evaluation over the run axis (grid points x
seeds, split over devices by `sharding`, padded with copies of the last run where the runs do
not fill every device evenly), the inputs they build the runs from, the state's shapes, and
their ahead-of-time compilation. The trainer and experiments/benchmarks/memory.py use these.

Padding stays inside the programs: checkpoints and results hold the real runs only
(`real_runs`), so a run resumes on any device count (`pad` rebuilds the copies)."""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from catsac_jax import loop
from catsac_jax.algo import learner
from catsac_jax.algo.transition import example_transition
from catsac_jax.config import Config, at_point, grid, grid_points, members, runs
from catsac_jax.host import distributed, resources
from catsac_jax.loop import sharding


@dataclass(frozen=True)
class Programs:
    """A run's three programs, each device running its block of runs (`sharding`)."""

    devices: int
    runs: int  # real runs (grid points x seeds)
    padded: int  # the programs' run axis: the real runs, then copies of the last one
    per_seed: jax.sharding.NamedSharding  # of every state leaf and summary entry
    shared: jax.sharding.NamedSharding  # of the env-step counter
    init: object  # (keys [runs, 2], Hyper [runs]) -> TrainState (vmapped, not jitted: eval_shape uses it)
    chunk: object  # jitted (state, t) -> (state, t, summary); donates the state
    evaluate: object  # jitted (state, t) -> returns [padded, eval_episodes]
    stored: jax.sharding.Sharding  # of the real runs' state (checkpoints, results)
    real_runs: object  # state -> the state without the copies (the same arrays if none)
    pad: object  # the real runs' state (`stored_state`) -> with the copies, on the run's devices

    def padding_description(self) -> str:
        """What the trainer's start line says of the copies ("" when there are none)."""
        if self.padded == self.runs:
            return ""
        copies = self.padded - self.runs
        return (f" ({copies} cop{'y' if copies == 1 else 'ies'} of the last run added so that "
                "every device holds as many; their results are dropped)")


def runs_phrase(cfg: Config) -> str:
    """How a device-count error names the runs: `seeds=4`, or the grid's runs."""
    points = grid_points(cfg)
    if points == 1:
        return f"seeds={cfg.seeds}"
    return f"the {runs(cfg)} runs ({points} grid points x {cfg.seeds} seeds)"


def runs_description(cfg: Config) -> str:
    """How the trainer's messages name the runs: `2 seed(s)`, `3 grid points x 2 seed(s)`."""
    points = grid_points(cfg)
    return f"{cfg.seeds} seed(s)" if points == 1 else f"{points} grid points x {cfg.seeds} seed(s)"


def device_count(cfg: Config) -> int:
    """The devices the run axis is split over; ConfigError if `devices=` cannot be met."""
    return sharding.device_count(cfg.devices, runs(cfg), runs_phrase(cfg))


def transition_bytes(env) -> int:
    """One replay-buffer slot."""
    return resources.nbytes(example_transition(env.observation_size, env.action_size))


def check_memory(cfg: Config, env) -> resources.Estimate:
    """The run's memory estimate; with `memory_check`, ConfigError where it does not fit: first
    from the sizes alone (at once), then from one run's traced shapes, both before anything
    that grows with the run count or a size is built."""
    devices = device_count(cfg)
    peak_runs = sharding.memory_runs(runs(cfg), devices)
    if cfg.memory_check:
        sized = resources.from_sizes(cfg, transition_bytes(env), env.observation_size,
                                     env.action_size)
        distributed.on_every_process(resources.check_fits,
                                     resources.estimate(sized, peak_runs, devices), runs_phrase(cfg),
                                     bool(cfg.resume))
    memory = resources.estimate(footprint(cfg, env), peak_runs, devices)
    if cfg.memory_check:
        distributed.on_every_process(resources.check_fits, memory, runs_phrase(cfg),
                                     bool(cfg.resume))
    return memory


def footprint(cfg: Config, env) -> resources.Footprint:
    """One run's memory (seed `seed` of the first grid point) from shapes alone: what grows with
    the run count is never built here, so a run too large to fit is refused in seconds."""
    one = dataclasses.replace(at_point(cfg, {k: v[0] for k, v in cfg.sweep.items()}), seeds=1)
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)
    return resources.footprint(cfg, jax.eval_shape(lambda k: loop.init(one, env, k), key))


def build(cfg: Config, env) -> Programs:
    spec = loop.LoopSpec.from_config(cfg)
    devices, n = device_count(cfg), runs(cfg)
    padded = sharding.padded_runs(n, devices)
    mesh = sharding.seed_mesh(devices)
    per_seed, shared = sharding.per_seed(mesh), sharding.shared(mesh)
    # Real runs that do not divide over the devices are kept whole on the first one.
    stored = per_seed if padded == n else jax.sharding.SingleDeviceSharding(mesh.devices[0])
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
    real, pad = (lambda s: s), (lambda s: s)
    if padded != n:
        index = _padding_index(n, padded)
        # Leaf by leaf, so that only one leaf's copies exist at a time (the buffer is large).
        real = functools.partial(jax.tree.map, lambda x: jax.device_put(x, stored)[:n])
        pad = functools.partial(jax.tree.map, lambda x: jax.device_put(x[index], per_seed))
    return Programs(devices, n, padded, per_seed, shared, init, chunk, evaluate, stored,
                    real, pad)


def _padding_index(runs: int, padded: int) -> jax.Array:
    """Run-axis index of every padded run: itself, or the last real run for a copy."""
    return jnp.minimum(jnp.arange(padded), runs - 1)


def run_inputs(cfg: Config, progs: Programs) -> tuple[jax.Array, learner.Hyper]:
    """What `progs.init` builds the runs from, placed on their devices: keys [padded, 2] and
    hyperparameters [padded], in `config.members` order (then the copies). Seed s of every grid
    point gets the key of seed s of a run without the sweep, so a grid point trains as that
    run would."""
    points = grid(cfg)
    keys = jnp.tile(loop.seed_keys(cfg.seed, cfg.seeds), (len(points), 1))
    per_run = [learner.Hyper.from_config(at_point(cfg, point)) for point, _ in members(cfg)]
    hp = jax.tree.map(lambda *values: jnp.stack(values), *per_run)
    index = _padding_index(progs.runs, progs.padded)
    return jax.device_put(jax.tree.map(lambda x: x[index], (keys, hp)), progs.per_seed)


def abstract_state(progs: Programs, inputs):
    """Shapes, dtypes and placement of the TrainState `progs.init(*inputs)` would build."""
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=progs.per_seed),
                        jax.eval_shape(progs.init, *inputs))


def stored_state(progs: Programs, state_shapes):
    """The shapes and placement of the real runs' state (what checkpoints hold)."""
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct((progs.runs, *s.shape[1:]), s.dtype,
                                                       sharding=progs.stored), state_shapes)


def compile_all(progs: Programs, state_shapes):
    """The chunk and evaluation compiled for `state_shapes`, one after the other: compiling
    them in parallel threads saved ~1 s of ~29 s here but added ~560 MiB to the run's peak
    memory (experiments/benchmarks/memory.py). The heap compilation freed then goes back to the OS."""
    t_shape = jax.ShapeDtypeStruct((), jnp.int32, sharding=progs.shared)
    evaluate = progs.evaluate.lower(state_shapes, t_shape).compile()
    resources.release_freed_memory()
    chunk = progs.chunk.lower(state_shapes, t_shape).compile()
    resources.release_freed_memory()
    return chunk, evaluate
