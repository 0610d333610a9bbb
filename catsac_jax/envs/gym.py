"""Gymnasium's MuJoCo tasks (`env=gym/Hopper-v5`) as envs of the compiled loop.

Gymnasium steps MuJoCo's C library on the host, so the env's reset and step are host
functions called from the compiled program (`_host_call`: `buffer_callback` on a CPU,
`pure_callback` elsewhere), and the env state in the scan carry is MuJoCo's
own integration state (`mj_getState`, `mjSTATE_INTEGRATION`: time, qpos, qvel, act, warm
start, ctrl, ...), float64 carried bit for bit as uint32 words. A call sets the state into
one of a few Gymnasium env objects, runs that env's own `step` (its reward, observation and
termination) and reads the state back; nothing else survives between calls. The callbacks are
therefore pure: vmap over seeds, re-execution, checkpoints and exact resume work as for Brax.

Exactness needs one more state. Gymnasium's tasks read quantities derived from the state
before stepping (Ant's torso `xpos`, Humanoid's centre of mass), and after `mj_step` those
are what its last substep computed (with RK4, at the last Runge-Kutta stage), not a function
of the final state. So the carry also holds the integration state at the start of the last
substep, and setting a state back runs that substep again: the MjData is then what Gymnasium
itself had (tests/test_gym_envs.py checks it against Gymnasium's own trajectories).

Actions in [-1, 1] are scaled to the task's action bounds (as Stable-Baselines3 does), and
observations and rewards are rounded to float32 for the replay buffer. Finished episodes are
reset inside the same host call as the step (`step_and_reset`): a reset behind a vmapped
`lax.cond` would run on every step.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import os
import queue
import sys
import tempfile

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import State
from jax.experimental.buffer_callback import buffer_callback

from catsac_jax import gym_tasks
from catsac_jax.config import GYM_BACKEND, ConfigError

SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


# MuJoCo 4 deprecates an attribute HalfCheetah's XML uses, and says so on stderr, from C.
_KNOWN_COMPILER_NOTICE = "compiler attribute 'settotalmass' is deprecated"


@contextlib.contextmanager
def _without_compiler_notice():
    """MuJoCo's C-level stderr while a model loads, less the known deprecation notice."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            text = captured.read().decode(errors="replace")
            rest = [line for line in text.splitlines()
                    if line.strip() and _KNOWN_COMPILER_NOTICE not in line]
            if rest:
                print("\n".join(rest), file=sys.stderr)


def _make_gymnasium(gym_id: str):
    """The bare Gymnasium env (no TimeLimit, order or checker wrappers: the loop truncates)."""
    import gymnasium

    with _without_compiler_notice():
        return gymnasium.make(gym_id).unwrapped


class _Sim:
    """One Gymnasium env whose MuJoCo state is set from, and read into, a carried state:
    [final integration state, integration state at the start of the last substep], float64."""

    def __init__(self, gym_id: str):
        self.env = _make_gymnasium(gym_id)
        self.model, self.data = self.env.model, self.env.data
        self.size = mujoco.mj_stateSize(self.model, SPEC)
        self._last_substep = np.zeros(self.size)
        space = self.env.action_space
        self._low, self._half_range = space.low.astype(np.float64), (space.high - space.low) / 2.0
        # Gymnasium's stepping, with the state before the last substep kept (mj_step with
        # nstep=n is n single steps, so nothing else changes).
        self.env._step_mujoco_simulation = self._simulate

    def _simulate(self, ctrl, n_frames: int) -> None:
        self.data.ctrl[:] = ctrl
        if n_frames > 1:
            mujoco.mj_step(self.model, self.data, nstep=n_frames - 1)
        mujoco.mj_getState(self.model, self.data, self._last_substep, SPEC)
        mujoco.mj_step(self.model, self.data)
        mujoco.mj_rnePostConstraint(self.model, self.data)

    def _read(self, out: np.ndarray) -> None:
        mujoco.mj_getState(self.model, self.data, out[:self.size], SPEC)
        out[self.size:] = self._last_substep

    def set(self, state: np.ndarray) -> None:
        """Make the env's MjData what it was when `state` was read from it: the last substep
        run again (with RK4, what a task reads is the last Runge-Kutta stage's kinematics), or
        after a reset (both halves equal: a substep always advances the time) a forward pass."""
        final, before = state[:self.size], state[self.size:]
        if np.array_equal(final, before):
            mujoco.mj_setState(self.model, self.data, final, SPEC)
            mujoco.mj_forward(self.model, self.data)
        else:
            mujoco.mj_setState(self.model, self.data, before, SPEC)
            mujoco.mj_step(self.model, self.data)

    def reset(self, seed: int, out: np.ndarray) -> np.ndarray:
        obs, _ = self.env.reset(seed=seed)
        mujoco.mj_getState(self.model, self.data, self._last_substep, SPEC)
        self._read(out)
        return obs

    def step(self, state: np.ndarray, action: np.ndarray, out: np.ndarray):
        """(obs, reward, terminated) of `action` in [-1, 1] from `state`; the next state into out."""
        self.set(state)
        scaled = self._low + (np.clip(action, -1.0, 1.0) + 1.0) * self._half_range
        obs, reward, terminated, _, _ = self.env.step(scaled)
        self._read(out)
        return obs, reward, terminated


def seed_of(words: np.ndarray) -> int:
    """Gymnasium's reset seed from a key's two uint32 words: the 64-bit number they spell."""
    return (int(words[0]) << 32) | int(words[1])


MAX_THREADS = 8  # host threads one call splits its envs over (MuJoCo releases the GIL)


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


class _Pool:
    """Gymnasium envs made up front (made lazily inside a callback thread, one crashed the
    process), and threads to step them. A host call takes a free env, and more while there
    are free ones, up to one per core, and splits its batch over them: MuJoCo releases the
    GIL while it steps (2 threads: 1.9x the env steps/s of one on 2 cores), which matters
    for evaluation's 10 episodes per seed. Several devices' calls may run at once, so there
    are envs for each. Any env takes any state (`_Sim.set`): which one steps a row, and how
    a batch is split, changes no result."""

    def __init__(self, gym_id: str, devices: int):
        self.threads = max(1, min(_cores(), MAX_THREADS))
        self.sims = [_Sim(gym_id) for _ in range(devices * self.threads)]
        self._free: queue.SimpleQueue = queue.SimpleQueue()
        for sim in self.sims:
            self._free.put(sim)
        self._executor = concurrent.futures.ThreadPoolExecutor(len(self.sims)) if len(self.sims) > 1 else None

    def map_rows(self, rows, work) -> None:
        """`work(sim, row)` for every row index in `rows`, split over the free envs."""
        rows = np.asarray(rows)
        if rows.size == 0:
            return
        sims = [self._free.get()]
        while len(sims) < min(self.threads, rows.size):
            try:
                sims.append(self._free.get_nowait())
            except queue.Empty:
                break
        try:
            chunks = np.array_split(rows, len(sims))
            if len(sims) == 1:
                _work_through(work, sims[0], chunks[0])
            else:  # list(): the first exception of a thread is raised here
                list(self._executor.map(functools.partial(_work_through, work), sims, chunks))
        finally:
            for sim in sims:
                self._free.put(sim)


def _work_through(work, sim, rows) -> None:
    for i in rows:
        work(sim, i)


def _vectors(x) -> np.ndarray:
    """Per-env vectors [..., n] (an array, or an XLA buffer without a copy) as rows [B, n]."""
    x = np.asarray(x)
    return x.reshape(-1, x.shape[-1])


def _scalars(x) -> np.ndarray:
    """Per-env scalars [...] as a vector [B] (a view: writes reach x)."""
    return np.asarray(x).reshape(-1)


def _host_call(fill, shapes, *args):
    """`fill(outs, *args)` on the host, writing outputs shaped `shapes` (plus the batch dims
    of vmap, "broadcast_all"). On a CPU through `buffer_callback`, on XLA's own buffers
    (~13 microseconds a call here, against ~250-600 for `pure_callback`, which copies every
    argument into a new JAX array); elsewhere (a GPU) through `pure_callback`, which brings
    the arguments to the host and the outputs back."""
    ranks = [a.ndim for a in args]  # unbatched: vmap traces one element

    def on_cpu(*args):
        return buffer_callback(lambda _, outs, *ins: fill(outs, *ins), shapes,
                               vmap_method="broadcast_all")(*args)

    def filled(*ins):
        ins = [np.asarray(x) for x in ins]
        batch = ins[0].shape[:ins[0].ndim - ranks[0]]
        outs = tuple(np.empty(batch + s.shape, s.dtype) for s in shapes)
        fill(outs, *ins)
        return outs

    def elsewhere(*args):
        return jax.pure_callback(filled, shapes, *args, vmap_method="broadcast_all")

    return jax.lax.platform_dependent(*args, cpu=on_cpu, default=elsewhere)


class GymEnv:
    """A Gymnasium MuJoCo task with the interface `envs` gives every family (Brax's `State`,
    whose `pipeline_state` is the carried MuJoCo state as uint32 words)."""

    def __init__(self, name: str):
        gym_id = gym_tasks.task_id(name)
        self.name = name
        self.time_limit = gym_tasks.time_limit(name)
        self._pool = _Pool(gym_id, max(1, jax.local_device_count()))
        sim = self._pool.sims[0]
        space, obs_space = sim.env.action_space, sim.env.observation_space
        if obs_space.shape is None or len(obs_space.shape) != 1:
            raise ConfigError(f"env={name}: its observation is {obs_space}, not one flat vector "
                              "(dict and image observations are not supported)")
        self.action_size = int(space.shape[0])
        self.observation_size = int(obs_space.shape[0])
        self.mj_model = sim.model
        self.dt = float(sim.env.dt)
        self.state_size = 2 * sim.size  # float64 values of a carried state
        self.backend = GYM_BACKEND

    # Host side: each fills its output arrays; every array has the same leading batch dims
    # (vmap_method="broadcast_all"), flattened here to rows.

    def _host_reset(self, outs, words) -> None:
        state, obs, words = _vectors(outs[0]), _vectors(outs[1]), _vectors(words)

        def one(sim, i):
            obs[i] = sim.reset(seed_of(words[i]), state[i].view(np.float64))

        self._pool.map_rows(np.arange(words.shape[0]), one)

    def _host_step(self, outs, state, action, active=None) -> None:
        nxt, obs = _vectors(outs[0]), _vectors(outs[1])
        reward, terminated = _scalars(outs[2]), _scalars(outs[3])
        state, action = _vectors(state).view(np.float64), _vectors(action).astype(np.float64)

        def one(sim, i):
            obs[i], reward[i], terminated[i] = sim.step(state[i], action[i], nxt[i].view(np.float64))

        rows = np.arange(action.shape[0])
        if active is not None:  # the others are not stepped: same state, no reward, ended
            idle = ~_scalars(active)
            nxt[idle] = state.view(np.uint32)[idle]
            obs[idle], reward[idle], terminated[idle] = 0.0, 0.0, 1.0
            rows = rows[~idle]
        self._pool.map_rows(rows, one)

    def _host_step_and_reset(self, outs, state, action, truncating, words) -> None:
        obs, reward, terminated, nxt, next_obs = outs
        self._host_step((nxt, obs, reward, terminated), state, action)
        flat_next, flat_obs, words = _vectors(nxt).view(np.float64), _vectors(next_obs), _vectors(words)
        flat_obs[:] = _vectors(obs)

        def one(sim, i):
            flat_obs[i] = sim.reset(seed_of(words[i]), flat_next[i])

        self._pool.map_rows(np.flatnonzero((_scalars(terminated) > 0.5) | _scalars(truncating)), one)

    # Device side.

    def _shapes(self, *fields):
        shapes = {"state": ((2 * self.state_size,), jnp.uint32),
                  "obs": ((self.observation_size,), jnp.float32),
                  "scalar": ((), jnp.float32)}
        return tuple(jax.ShapeDtypeStruct(*shapes[f]) for f in fields)

    @staticmethod
    def _key_words(key: jax.Array) -> jax.Array:
        if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
            key = jax.random.key_data(key)
        return key.astype(jnp.uint32)

    def _state(self, physics, obs, reward=None, done=None) -> State:
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state=physics, obs=obs,
                     reward=zero if reward is None else reward,
                     done=zero if done is None else done, metrics={}, info={})

    def reset(self, key: jax.Array) -> State:
        """A fresh episode: Gymnasium's `reset(seed)` with the seed the key's words spell."""
        physics, obs = _host_call(self._host_reset, self._shapes("state", "obs"),
                                  self._key_words(key))
        return self._state(physics, obs)

    def step(self, state: State, action: jax.Array) -> State:
        physics, obs, reward, done = _host_call(
            self._host_step, self._shapes("state", "obs", "scalar", "scalar"),
            state.pipeline_state, action.astype(jnp.float32))
        return self._state(physics, obs, reward, done)

    def step_active(self, state: State, action: jax.Array, active: jax.Array) -> State:
        """`step` where `active`; elsewhere the env is not stepped (host time is spent per
        env): its state stays, with reward 0, done 1 and a zero observation. Evaluation
        uses it for episodes that have ended."""
        physics, obs, reward, done = _host_call(
            self._host_step, self._shapes("state", "obs", "scalar", "scalar"),
            state.pipeline_state, action.astype(jnp.float32), active)
        return self._state(physics, obs, reward, done)

    def step_and_reset(self, state: State, action: jax.Array, reset_keys: jax.Array,
                       truncating: jax.Array):
        """Step a batch [N], then reset (from `reset_keys`) every env that terminated or is
        `truncating`, in one host call. Returns the step's (obs, reward, terminated) and the
        next states (the reset ones where an episode ended)."""
        def one(physics, action, keys, truncating):
            return _host_call(self._host_step_and_reset,
                              self._shapes("obs", "scalar", "scalar", "state", "obs"),
                              physics, action, truncating, self._key_words(keys))

        obs, reward, done, physics, next_obs = jax.vmap(one)(
            state.pipeline_state, action.astype(jnp.float32), reset_keys, truncating)
        zeros = jnp.zeros_like(reward)
        return obs, reward, done, self._state(physics, next_obs, zeros, zeros)

    def set_data(self, physics: np.ndarray, data) -> None:
        """A carried state (uint32 words, on the host) set into `data` and forward-computed:
        what a renderer draws."""
        state = np.ascontiguousarray(physics).view(np.float64)
        mujoco.mj_setState(self.mj_model, data, state[:self.state_size // 2], SPEC)
        mujoco.mj_forward(self.mj_model, data)
