"""A run's compiled programs: its init, chunk and evaluation over the run axis (grid points x
seeds, split over devices by `sharding`), the inputs they build the runs from, the state's
shapes, and their ahead-of-time compilation. The trainer and experiments/memory.py use these."""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from catsac_jax import learner, loop, resources, sharding
from catsac_jax.config import Config, at_point, grid, grid_points, members, runs
from catsac_jax.transition import example_transition


@dataclass(frozen=True)
class Programs:
    """A run's three programs, each device running its block of runs (`sharding`)."""

    devices: int
    per_seed: jax.sharding.NamedSharding  # of every state leaf and summary entry
    shared: jax.sharding.NamedSharding  # of the env-step counter
    init: object  # (keys [runs, 2], Hyper [runs]) -> TrainState (vmapped, not jitted: eval_shape uses it)
    chunk: object  # jitted (state, t) -> (state, t, summary); donates the state
    evaluate: object  # jitted (state, t) -> returns [runs, eval_episodes]


def runs_phrase(cfg: Config) -> str:
    """How a device-count error names the runs: `seeds=4`, or the grid's runs."""
    points = grid_points(cfg)
    if points == 1:
        return f"seeds={cfg.seeds}"
    return f"the {runs(cfg)} runs ({points} grid points x {cfg.seeds} seeds)"


def device_count(cfg: Config) -> int:
    """The devices the run axis is split over; ConfigError if `devices=` cannot be met."""
    return sharding.device_count(cfg.devices, runs(cfg), runs_phrase(cfg))


def transition_bytes(env) -> int:
    """One replay-buffer slot."""
    return resources.nbytes(example_transition(env.observation_size, env.action_size))


def footprint(cfg: Config, env) -> resources.Footprint:
    """One run's memory (seed `seed` of the first grid point) from shapes alone: what grows with
    the run count is never built here, so a run too large to fit is refused in seconds."""
    one = dataclasses.replace(at_point(cfg, {k: v[0] for k, v in cfg.sweep.items()}), seeds=1)
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)
    return resources.footprint(cfg, jax.eval_shape(lambda k: loop.init(one, env, k), key))


def build(cfg: Config, env) -> Programs:
    spec = loop.LoopSpec.from_config(cfg)
    devices = device_count(cfg)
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
    hyperparameters [runs], in `config.members` order. Seed s of every grid point gets the key
    of seed s of a run without the sweep, so a grid point trains as that run would."""
    points = grid(cfg)
    keys = jnp.tile(loop.seed_keys(cfg.seed, cfg.seeds), (len(points), 1))
    per_run = [learner.Hyper.from_config(at_point(cfg, point)) for point, _ in members(cfg)]
    hp = jax.tree.map(lambda *values: jnp.stack(values), *per_run)
    return jax.device_put((keys, hp), progs.per_seed)


def abstract_state(progs: Programs, inputs):
    """Shapes, dtypes and placement of the TrainState `progs.init(*inputs)` would build."""
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=progs.per_seed),
                        jax.eval_shape(progs.init, *inputs))


def compile_all(progs: Programs, state_shapes):
    """The chunk and evaluation compiled for `state_shapes`, one after the other: compiling
    them in parallel threads saved ~1 s of ~29 s here but added ~560 MiB to the run's peak
    memory (experiments/memory.py). The heap compilation freed then goes back to the OS."""
    t_shape = jax.ShapeDtypeStruct((), jnp.int32, sharding=progs.shared)
    evaluate = progs.evaluate.lower(state_shapes, t_shape).compile()
    resources.release_freed_memory()
    chunk = progs.chunk.lower(state_shapes, t_shape).compile()
    resources.release_freed_memory()
    return chunk, evaluate
