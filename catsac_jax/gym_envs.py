"""Gymnasium's MuJoCo tasks (`env=gym/Hopper-v5`) as envs of the compiled loop.

Gymnasium steps MuJoCo's C library on the host, so the env's reset and step are host
functions called through `jax.pure_callback`, and the env state in the scan carry is MuJoCo's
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

import contextlib
import os
import queue
import sys
import tempfile

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import State

from catsac_jax import gym_tasks
from catsac_jax.config import ConfigError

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


class _Pool:
    """Gymnasium envs made up front (made lazily inside a callback thread, one crashed the
    process), one per device that may run a callback at the same time; a call takes one
    for its whole batch. Any env can take any state (`_Sim.set`), so which one does not matter."""

    def __init__(self, gym_id: str, size: int):
        self.sims = [_Sim(gym_id) for _ in range(size)]
        self._free: queue.SimpleQueue = queue.SimpleQueue()
        for sim in self.sims:
            self._free.put(sim)

    @contextlib.contextmanager
    def sim(self):
        sim = self._free.get()
        try:
            yield sim
        finally:
            self._free.put(sim)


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
        self.backend = "mujoco"

    # Host side: every array has the same leading batch dims (vmap_method="broadcast_all").

    def _words(self, batch) -> np.ndarray:
        return np.empty(tuple(batch) + (2 * self.state_size,), np.uint32)

    def _host_reset(self, words):
        words = np.asarray(words)
        batch = words.shape[:-1]
        state = self._words(batch)
        obs = np.empty(tuple(batch) + (self.observation_size,), np.float32)
        flat_state = state.reshape(-1, state.shape[-1]).view(np.float64)
        flat_obs = obs.reshape(-1, self.observation_size)
        with self._pool.sim() as sim:
            for i, w in enumerate(words.reshape(-1, 2)):
                flat_obs[i] = sim.reset(seed_of(w), flat_state[i])
        return state, obs

    def _host_step(self, state, action):
        state, action = np.asarray(state), np.asarray(action, np.float64)
        batch = action.shape[:-1]
        nxt = self._words(batch)
        obs = np.empty(tuple(batch) + (self.observation_size,), np.float32)
        reward, terminated = np.empty(batch, np.float32), np.empty(batch, np.float32)
        s_in = np.ascontiguousarray(state).reshape(-1, state.shape[-1]).view(np.float64)
        s_out = nxt.reshape(-1, nxt.shape[-1]).view(np.float64)
        a, o = action.reshape(-1, action.shape[-1]), obs.reshape(-1, self.observation_size)
        r, d = reward.reshape(-1), terminated.reshape(-1)
        with self._pool.sim() as sim:
            for i in range(a.shape[0]):
                o[i], r[i], d[i] = sim.step(s_in[i], a[i], s_out[i])
        return nxt, obs, reward, terminated

    def _host_step_and_reset(self, state, action, truncating, words):
        nxt, obs, reward, terminated = self._host_step(state, action)
        truncating, words = np.asarray(truncating), np.asarray(words)
        next_obs = obs.copy()
        flat_next = nxt.reshape(-1, nxt.shape[-1]).view(np.float64)
        flat_obs = next_obs.reshape(-1, self.observation_size)
        ends = np.flatnonzero((terminated.reshape(-1) > 0.5) | truncating.reshape(-1))
        if ends.size:
            flat_words = words.reshape(-1, 2)
            with self._pool.sim() as sim:
                for i in ends:
                    flat_obs[i] = sim.reset(seed_of(flat_words[i]), flat_next[i])
        return obs, reward, terminated, nxt, next_obs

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
        physics, obs = jax.pure_callback(self._host_reset, self._shapes("state", "obs"),
                                         self._key_words(key), vmap_method="broadcast_all")
        return self._state(physics, obs)

    def step(self, state: State, action: jax.Array) -> State:
        physics, obs, reward, done = jax.pure_callback(
            self._host_step, self._shapes("state", "obs", "scalar", "scalar"),
            state.pipeline_state, action.astype(jnp.float32), vmap_method="broadcast_all")
        return self._state(physics, obs, reward, done)

    def step_and_reset(self, state: State, action: jax.Array, reset_keys: jax.Array,
                       truncating: jax.Array):
        """Step a batch [N], then reset (from `reset_keys`) every env that terminated or is
        `truncating`, in one host call. Returns the step's (obs, reward, terminated) and the
        next states (the reset ones where an episode ended)."""
        def one(physics, action, keys, truncating):
            return jax.pure_callback(
                self._host_step_and_reset, self._shapes("obs", "scalar", "scalar", "state", "obs"),
                physics, action, truncating, self._key_words(keys), vmap_method="broadcast_all")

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
